//! What a dataset holds: `gr1 data inspect`.

use std::collections::BTreeMap;

use serde::Serialize;

use crate::error::Result;
use crate::sheet::{contact_sheet, Canvas};
use crate::source::FrameSource;

/// Per-dimension statistics.
#[derive(Debug, Clone, Serialize)]
pub struct Stats {
    /// Mean per dimension.
    pub mean: Vec<f64>,
    /// Standard deviation per dimension.
    pub std: Vec<f64>,
    /// Minimum per dimension.
    pub min: Vec<f64>,
    /// Maximum per dimension.
    pub max: Vec<f64>,
}

fn stats(rows: &[Vec<f32>]) -> Stats {
    let d = rows.first().map_or(0, |r| r.len());
    let n = rows.len().max(1) as f64;
    let mut s = Stats {
        mean: vec![0.0; d],
        std: vec![0.0; d],
        min: vec![f64::INFINITY; d],
        max: vec![f64::NEG_INFINITY; d],
    };
    for r in rows {
        for (i, &v) in r.iter().enumerate() {
            let v = v as f64;
            s.mean[i] += v / n;
            s.min[i] = s.min[i].min(v);
            s.max[i] = s.max[i].max(v);
        }
    }
    for r in rows {
        for (i, &v) in r.iter().enumerate() {
            s.std[i] += (v as f64 - s.mean[i]).powi(2) / n;
        }
    }
    s.std.iter_mut().for_each(|v| *v = v.sqrt());
    s
}

/// The summary `gr1 data inspect --json` prints.
#[derive(Debug, Clone, Serialize)]
pub struct Inspection {
    /// The dataset location.
    pub path: String,
    /// Episodes.
    pub episodes: usize,
    /// Frames in all episodes.
    pub frames: u64,
    /// Annotated segments.
    pub annotations: usize,
    /// Windows over the annotated segments (one per annotated start frame).
    pub annotated_windows: u64,
    /// Annotations per task.
    pub tasks: BTreeMap<String, usize>,
    /// Distinct instructions.
    pub instructions: usize,
    /// Frames the statistics were computed on (evenly spaced).
    pub stats_frames: usize,
    /// The arm state as the model reads it (CALVIN: `robot_obs[0:6]`).
    pub arm_state: Stats,
    /// The arm action as the model predicts it (CALVIN: `rel_actions[0:6]`).
    pub arm_action: Stats,
    /// Fraction of frames whose action opens the gripper.
    pub gripper_open_fraction: f64,
}

/// Inspects `source`, reading at most `max_frames` frames for the statistics.
pub fn inspect(source: &dyn FrameSource, max_frames: usize) -> Result<Inspection> {
    let mut tasks = BTreeMap::new();
    for s in source.segments() {
        *tasks.entry(s.task.clone()).or_insert(0) += 1;
    }
    let instructions: std::collections::BTreeSet<&str> = source
        .segments()
        .iter()
        .map(|s| s.instruction.as_str())
        .collect();
    let all: Vec<u64> = source.episodes().iter().flat_map(|&(s, e)| s..=e).collect();
    let step = (all.len() / max_frames.max(1)).max(1);
    let picked: Vec<u64> = all.iter().step_by(step).copied().take(max_frames).collect();
    use rayon::prelude::*;
    let frames = picked
        .par_iter()
        .map(|&i| source.read_step(i))
        .collect::<Result<Vec<_>>>()?;
    let states: Vec<Vec<f32>> = frames.iter().map(|f| f.arm_state.clone()).collect();
    let actions: Vec<Vec<f32>> = frames.iter().map(|f| f.arm_action.clone()).collect();
    let open = frames.iter().filter(|f| f.gripper_action > 0.0).count() as f64
        / frames.len().max(1) as f64;
    Ok(Inspection {
        path: source.location().display().to_string(),
        episodes: source.episodes().len(),
        frames: source.num_frames(),
        annotations: source.segments().len(),
        annotated_windows: source.segments().iter().map(|s| s.end - s.start + 1).sum(),
        tasks,
        instructions: instructions.len(),
        stats_frames: frames.len(),
        arm_state: stats(&states),
        arm_action: stats(&actions),
        gripper_open_fraction: open,
    })
}

/// A contact sheet of the first `windows` annotated segments: for each, `frames` static and
/// gripper views from its start, captioned with the instruction.
pub fn sheet(source: &dyn FrameSource, windows: usize, frames: usize) -> Result<Canvas> {
    let mut rows = Vec::new();
    for seg in source.segments().iter().take(windows) {
        let (mut st, mut gr) = (Vec::new(), Vec::new());
        let last = source.episode_of(seg.start).map_or(seg.end, |e| e.1);
        for f in (seg.start..=seg.end.min(last)).take(frames) {
            let raw = source.read_step(f)?;
            st.push(raw.rgb_static);
            gr.extend(raw.rgb_gripper);
        }
        rows.push((
            format!(
                "{} ({}) frames {}-{}",
                seg.instruction, seg.task, seg.start, seg.end
            ),
            st,
        ));
        if !gr.is_empty() {
            rows.push((String::new(), gr));
        }
    }
    Ok(contact_sheet(&rows, 2))
}
