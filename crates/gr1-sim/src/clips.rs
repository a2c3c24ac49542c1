//! The Ego4D stand-in for video pre-training: the same kinds of manipulation done by a human
//! hand, filmed from a moving, differently placed and differently lit viewpoint, on all four
//! desks with jittered colours; short clips with an Ego4D-style narration and no robot state
//! or actions, frames 3 world steps apart (the world steps at 10 Hz, so 0.3 s: Ego4D's 1/3 s).

use gr1_preprocess::Image;

use crate::chain::{draw_task, run_expert};
use crate::expert::ExpertConfig;
use crate::lang::narration;
use crate::render::{render, Embodiment, View};
use crate::rng::SimRng;
use crate::scene::Scene;
use crate::task::{Task, TaskSet};
use crate::world::World;

/// World steps between clip frames.
pub const FRAME_STRIDE: usize = 3;

/// A clip.
#[derive(Debug, Clone)]
pub struct Clip {
    /// Frames in order.
    pub frames: Vec<Image>,
    /// Narration (`#C C ...`).
    pub narration: String,
    /// What is being done.
    pub task: Task,
    /// Where.
    pub scene: Scene,
}

/// Records the clips of one "video" `index` of the seeded set: a person doing one task on one
/// of `desks` (drawn; none means all four), cut into clips of `frames_per_clip` frames
/// (overlapping by half) at `size` pixels. With all four desks in order, a video is the same
/// whichever way they are named.
pub fn record_video(
    seed: u64,
    index: u64,
    frames_per_clip: usize,
    size: usize,
    desks: &[Scene],
) -> Vec<Clip> {
    let desks = if desks.is_empty() {
        &Scene::ALL[..]
    } else {
        desks
    };
    let mut rng = SimRng::derive(seed ^ 0xe6_04d, index);
    let scene = desks[rng.below(desks.len())];
    let mut w = World::random(scene, &mut rng);
    let Some(task) = draw_task(&w, TaskSet::All, &[], true, &mut rng) else {
        return Vec::new();
    };
    let mut view = View {
        center: (rng.uniform(-0.06, 0.06), rng.uniform(-0.1, 0.02)),
        span: rng.uniform(0.62, 0.9),
        angle: rng.uniform(-0.5, 0.5),
        light: rng.uniform(0.75, 1.2),
        embodiment: Embodiment::Human,
    };
    // A head-mounted camera drifts.
    let drift = (rng.uniform(-0.002, 0.002), rng.uniform(-0.002, 0.002));
    let mut frames = Vec::new();
    let mut step = 0usize;
    let expert_rng = SimRng::derive(rng.next_u64(), 11);
    let (ok, _) = run_expert(
        &mut w,
        task,
        ExpertConfig::default(),
        expert_rng,
        300,
        |s, _| {
            if step.is_multiple_of(FRAME_STRIDE) {
                frames.push(render(s, &view, size));
            }
            view.center.0 += drift.0;
            view.center.1 += drift.1;
            step += 1;
        },
    );
    if !ok || frames.len() < frames_per_clip {
        return Vec::new();
    }
    let text = narration(task, rng.below(2));
    let hop = (frames_per_clip / 2).max(1);
    (0..=frames.len() - frames_per_clip)
        .step_by(hop)
        .map(|s| Clip {
            frames: frames[s..s + frames_per_clip].to_vec(),
            narration: text.clone(),
            task,
            scene,
        })
        .collect()
}
