//! Recorded play data: the noisy expert doing feasible tasks back to back in one episode, every
//! frame with both cameras, `robot_obs`, `scene_obs` and the absolute and relative actions, and
//! a language annotation over the frames of every task it completed (CALVIN's structure: long
//! episodes, annotated segments).

use gr1_preprocess::Image;

use crate::chain::{draw_task, run_expert};
use crate::expert::ExpertConfig;
use crate::lang::{phrasings, Phrasing};
use crate::render::{render_gripper, render_static};
use crate::rng::SimRng;
use crate::scene::Scene;
use crate::task::{Task, TaskSet};
use crate::world::{World, POS_SCALE, YAW_SCALE};

/// One recorded frame: the observation and the action taken from it.
#[derive(Debug, Clone)]
pub struct Frame {
    /// Static camera.
    pub rgb_static: Image,
    /// Gripper camera.
    pub rgb_gripper: Image,
    /// CALVIN `robot_obs` (15).
    pub robot_obs: [f32; 15],
    /// CALVIN `scene_obs` (24).
    pub scene_obs: [f32; 24],
    /// Absolute action: target tcp xyz, Euler xyz, gripper.
    pub actions: [f32; 7],
    /// Relative action (what the world is driven with).
    pub rel_actions: [f32; 7],
}

/// An annotated frame range of an episode (indices into its frames, inclusive).
#[derive(Debug, Clone, PartialEq)]
pub struct Segment {
    /// First frame.
    pub start: usize,
    /// Last frame.
    pub end: usize,
    /// The task done.
    pub task: Task,
    /// Its instruction.
    pub instruction: String,
}

/// A recorded episode.
#[derive(Debug, Clone)]
pub struct Episode {
    /// The desk.
    pub scene: Scene,
    /// Frames in order.
    pub frames: Vec<Frame>,
    /// Annotated segments.
    pub segments: Vec<Segment>,
}

/// Camera sizes of recorded data.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CameraSizes {
    /// Static camera side (CALVIN: 200).
    pub static_size: usize,
    /// Gripper camera side (CALVIN: 84).
    pub gripper_size: usize,
}

/// Records episode `index` of the seeded set: `tasks` feasible tasks of `set` in a row from a
/// random start in `scene`, annotated with training phrasings.
pub fn record_episode(
    scene: Scene,
    set: TaskSet,
    seed: u64,
    index: u64,
    tasks: usize,
    sizes: CameraSizes,
    expert: ExpertConfig,
) -> Episode {
    let mut rng = SimRng::derive(seed, index);
    let mut w = World::random(scene, &mut rng);
    let mut frames = Vec::new();
    let mut segments = Vec::new();
    let mut used = Vec::new();
    for k in 0..tasks {
        let Some(task) = draw_task(&w, set, &used, k + 1 == tasks, &mut rng) else {
            break;
        };
        used.push(task);
        let first = frames.len();
        let expert_rng = SimRng::derive(rng.next_u64(), 7);
        let (ok, _) = run_expert(&mut w, task, expert, expert_rng, 300, |s, a| {
            frames.push(record(s, a, sizes));
        });
        if ok && frames.len() > first {
            let options = phrasings(task, Phrasing::Train);
            segments.push(Segment {
                start: first,
                end: frames.len() - 1,
                task,
                instruction: options[rng.below(options.len())].clone(),
            });
        }
    }
    Episode {
        scene,
        frames,
        segments,
    }
}

fn record(w: &World, a: &[f32; 7], sizes: CameraSizes) -> Frame {
    let robot_obs = w.robot_obs();
    let mut actions = [0f32; 7];
    for k in 0..3 {
        actions[k] = w.hand[k] + a[k] * POS_SCALE;
    }
    actions[5] = crate::world::wrap(w.yaw + a[5] * YAW_SCALE);
    actions[6] = if a[6] < 0.0 { -1.0 } else { 1.0 };
    let mut rel = *a;
    rel[6] = actions[6];
    Frame {
        rgb_static: render_static(w, sizes.static_size),
        rgb_gripper: render_gripper(w, sizes.gripper_size),
        robot_obs,
        scene_obs: w.scene_obs(),
        actions,
        rel_actions: rel,
    }
}
