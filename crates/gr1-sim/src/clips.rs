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

/// A world on one of `desks` (none means all four), a task to do there, and a free viewpoint
/// of a human hand, drawn from `rng`.
fn filmed_task(rng: &mut SimRng, desks: &[Scene]) -> Option<(Scene, World, Task, View)> {
    let desks = if desks.is_empty() {
        &Scene::ALL[..]
    } else {
        desks
    };
    let scene = desks[rng.below(desks.len())];
    let w = World::random(scene, rng);
    let task = draw_task(&w, TaskSet::All, &[], true, rng)?;
    let view = View {
        center: (rng.uniform(-0.06, 0.06), rng.uniform(-0.1, 0.02)),
        span: rng.uniform(0.62, 0.9),
        angle: rng.uniform(-0.5, 0.5),
        light: rng.uniform(0.75, 1.2),
        embodiment: Embodiment::Human,
    };
    Some((scene, w, task, view))
}

/// Where the pre-training clips are filmed from.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ClipView {
    /// A person's hand, from a moving, turned, zoomed and differently lit viewpoint (the
    /// Ego4D stand-in).
    #[default]
    Free,
    /// The robot's gripper, from the robot's static camera (a probe: video of the fine-tuning
    /// data's own look, without its actions).
    Robot,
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
    record_video_from(seed, index, frames_per_clip, size, desks, ClipView::Free)
}

/// [`record_video`] filmed from `view`: the same worlds, tasks and motions either way.
pub fn record_video_from(
    seed: u64,
    index: u64,
    frames_per_clip: usize,
    size: usize,
    desks: &[Scene],
    clip_view: ClipView,
) -> Vec<Clip> {
    let mut rng = SimRng::derive(seed ^ 0xe6_04d, index);
    let Some((scene, mut w, task, mut view)) = filmed_task(&mut rng, desks) else {
        return Vec::new();
    };
    // A head-mounted camera drifts.
    let mut drift = (rng.uniform(-0.002, 0.002), rng.uniform(-0.002, 0.002));
    if clip_view == ClipView::Robot {
        view = View::static_camera();
        drift = (0.0, 0.0);
    }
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

/// World steps between the frames of [`record_stills`].
pub const STILL_STRIDE: usize = 10;

/// Still frames for pre-training an image encoder, MAE-style: one world `index` of the seeded
/// set on one of `desks` (drawn; none means all four), the robot's expert doing one task, and
/// every [`STILL_STRIDE`] steps three views of the same state at `size` pixels: the static
/// camera (robot seen), the gripper camera, and a free viewpoint of the clips with a human hand
/// where the gripper is. No robot state or actions.
pub fn record_stills(seed: u64, index: u64, size: usize, desks: &[Scene]) -> Vec<Image> {
    let mut rng = SimRng::derive(seed ^ 0x5_7111, index);
    let Some((_, mut w, task, free)) = filmed_task(&mut rng, desks) else {
        return Vec::new();
    };
    let mut frames = Vec::new();
    let mut step = 0usize;
    let expert_rng = SimRng::derive(rng.next_u64(), 13);
    run_expert(
        &mut w,
        task,
        ExpertConfig::default(),
        expert_rng,
        300,
        |s, _| {
            if step.is_multiple_of(STILL_STRIDE) {
                frames.push(crate::render::render_static(s, size));
                frames.push(crate::render::render_gripper(s, size));
                frames.push(render(s, &free, size));
            }
            step += 1;
        },
    );
    frames
}
