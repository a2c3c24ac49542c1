//! Dataset splits of the paper: ABCD -> D, ABC -> D (train on `task_ABCD_D/training` or
//! `task_ABC_D/training`, evaluate on environment D), the 10% data setting (66 annotated
//! trajectories per task, 2,244 for CALVIN's 34 tasks, drawn with a recorded seed), and
//! paraphrased instructions for the unseen-language setting.

use std::collections::BTreeMap;

use crate::lang_ann::Segment;
use crate::rng::Rng;

/// The paper's per-task count of the 10% setting.
pub const TEN_PERCENT_PER_TASK: usize = 66;

/// A drawn subset of segments and how it was drawn.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct SegmentSubset {
    /// The seed of the draw.
    pub seed: u64,
    /// At most this many per task.
    pub per_task: usize,
    /// Chosen indices into the split's segments, ascending.
    pub segments: Vec<usize>,
}

/// Draws up to `per_task` segments of every task (all of a task with fewer), uniformly, from
/// `seed`. The same seed and annotations give the same subset.
pub fn per_task_subset(segments: &[Segment], per_task: usize, seed: u64) -> SegmentSubset {
    SegmentSubset {
        seed,
        per_task,
        segments: draw_per_task(segments, seed, |_| per_task),
    }
}

/// Draws the same `fraction` of every task's segments (rounded up, at least one), uniformly,
/// from `seed`: the paper's 10% setting for data with other counts than CALVIN's. `per_task`
/// records the largest count drawn.
pub fn per_task_fraction(segments: &[Segment], fraction: f64, seed: u64) -> SegmentSubset {
    let count = |n: usize| ((fraction.clamp(0.0, 1.0) * n as f64).ceil() as usize).max(1);
    let chosen = draw_per_task(segments, seed, count);
    let mut by_task: BTreeMap<&str, usize> = BTreeMap::new();
    for s in segments {
        *by_task.entry(s.task.as_str()).or_default() += 1;
    }
    SegmentSubset {
        seed,
        per_task: by_task.values().map(|&n| count(n)).max().unwrap_or(0),
        segments: chosen,
    }
}

/// Indices of `count(n)` segments of each task of `n`, shuffled by `seed`, ascending.
fn draw_per_task(segments: &[Segment], seed: u64, count: impl Fn(usize) -> usize) -> Vec<usize> {
    let mut by_task: BTreeMap<&str, Vec<usize>> = BTreeMap::new();
    for (i, s) in segments.iter().enumerate() {
        by_task.entry(s.task.as_str()).or_default().push(i);
    }
    let mut rng = Rng::new(seed);
    let mut chosen = Vec::new();
    for (_, mut idx) in by_task {
        rng.shuffle(&mut idx);
        idx.truncate(count(idx.len()));
        chosen.extend(idx);
    }
    chosen.sort_unstable();
    chosen
}

/// Replaces each segment's instruction by one of the paraphrases of its task (chosen by
/// `seed`); segments of tasks without paraphrases keep theirs. Returns how many changed.
pub fn paraphrase(
    segments: &mut [Segment],
    paraphrases: &BTreeMap<String, Vec<String>>,
    seed: u64,
) -> usize {
    let mut rng = Rng::new(seed);
    let mut changed = 0;
    for s in segments.iter_mut() {
        if let Some(options) = paraphrases.get(&s.task).filter(|o| !o.is_empty()) {
            s.instruction = options[rng.below(options.len() as u64) as usize].clone();
            changed += 1;
        }
    }
    changed
}
