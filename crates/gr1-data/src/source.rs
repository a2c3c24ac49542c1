//! Where robot frames come from: a CALVIN split folder, a folder of MCAP robot logs or a
//! LeRobot dataset. Each gives episodes, language-annotated segments and decoded [`Step`]s
//! through [`FrameSource`], so windowing, batching and statistics are shared.

use std::path::Path;

use gr1_preprocess::Image;

use crate::calvin::{CalvinSplit, RawFrame};
use crate::error::Result;
use crate::lang_ann::Segment;

/// One robot step as GR-1 consumes it: both cameras, the arm state and action in the model's
/// units, and the gripper state and action as -1 (closed / close) or +1 (open).
#[derive(Debug, Clone, PartialEq)]
pub struct Step {
    /// Global frame index.
    pub index: u64,
    /// Static (third-person) camera.
    pub rgb_static: Image,
    /// Wrist (gripper) camera, when the source has one.
    pub rgb_gripper: Option<Image>,
    /// Arm state (`state.arm_dim` values; CALVIN: `robot_obs[0:6]`).
    pub arm_state: Vec<f32>,
    /// Gripper state, -1 closed or +1 open (CALVIN: `robot_obs[14]`).
    pub gripper_state: f32,
    /// Arm action (`action_head.arm_dim` values; CALVIN: `rel_actions[0:6]`).
    pub arm_action: Vec<f32>,
    /// Gripper action, -1 close or +1 open (CALVIN: `rel_actions[6]`).
    pub gripper_action: f32,
}

impl From<RawFrame> for Step {
    fn from(f: RawFrame) -> Self {
        Self {
            index: f.index,
            rgb_static: f.rgb_static,
            rgb_gripper: Some(f.rgb_gripper),
            arm_state: f.robot_obs[..6].to_vec(),
            gripper_state: f.robot_obs[14],
            arm_action: f.rel_actions[..6].to_vec(),
            gripper_action: f.rel_actions[6],
        }
    }
}

/// A source of robot episodes.
pub trait FrameSource: Sync + Send {
    /// The folder or file it reads, for messages.
    fn location(&self) -> &Path;
    /// `(start, end)` of every episode, inclusive global frame indices.
    fn episodes(&self) -> &[(u64, u64)];
    /// The language-annotated segments.
    fn segments(&self) -> &[Segment];
    /// Decodes frame `index`.
    fn read_step(&self, index: u64) -> Result<Step>;
    /// Decodes the `count` consecutive frames from `first` (of one episode); a source whose
    /// frames are decoded together (video) reads them in one pass.
    fn read_steps(&self, first: u64, count: u64) -> Result<Vec<Step>> {
        use rayon::prelude::*;
        (first..first + count)
            .into_par_iter()
            .map(|i| self.read_step(i))
            .collect()
    }
    /// Decodes several runs `(first, count)` at once (a training batch's windows), one result
    /// per run in order; the default reads them in parallel one by one, a video source decodes
    /// many runs per ffmpeg process.
    fn read_windows(&self, runs: &[(u64, u64)]) -> Vec<Result<Vec<Step>>> {
        use rayon::prelude::*;
        runs.par_iter()
            .map(|&(first, count)| self.read_steps(first, count))
            .collect()
    }
    /// `(arm state, arm action)` widths of its steps.
    fn arm_dims(&self) -> (usize, usize) {
        (6, 6)
    }
    /// The file (and position) of frame `index`, for messages.
    fn frame_label(&self, index: u64) -> String;

    /// The episode holding frame `index`.
    fn episode_of(&self, index: u64) -> Option<(u64, u64)> {
        self.episodes()
            .iter()
            .copied()
            .find(|&(s, e)| s <= index && index <= e)
    }

    /// Frames in all episodes.
    fn num_frames(&self) -> u64 {
        self.episodes().iter().map(|(s, e)| e - s + 1).sum()
    }
}

impl FrameSource for CalvinSplit {
    fn location(&self) -> &Path {
        &self.dir
    }
    fn episodes(&self) -> &[(u64, u64)] {
        &self.episodes
    }
    fn segments(&self) -> &[Segment] {
        &self.segments
    }
    fn read_step(&self, index: u64) -> Result<Step> {
        CalvinSplit::read_frame(self, index).map(Step::from)
    }
    fn frame_label(&self, index: u64) -> String {
        self.frame_path(index).display().to_string()
    }
}
