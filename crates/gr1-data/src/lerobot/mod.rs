//! LeRobot datasets (the format of most robot data on the Hugging Face hub) as a
//! [`FrameSource`]: both layouts in use, v3.0 (many episodes per parquet and mp4 file, located
//! by the episode table) and v2.1 (one parquet and one mp4 per episode), with cameras stored as
//! video (decoded by ffmpeg: AV1, H.264, HEVC) or as images inside the parquet.
//!
//! The [`Mapping`] says which features feed GR-1; every episode's task string is its
//! instruction, and each run of frames with one task is an annotated segment.

pub mod mapping;
pub mod meta;
pub mod table;
pub mod video;
pub mod writer;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

pub use mapping::{ActionMode, Gripper, Mapping, OpenWhen};
pub use meta::{Episode, FeatureStats, Info, Layout};

use crate::error::{DataError, Result};
use crate::lang_ann::Segment;
use crate::source::{FrameSource, Step};
use table::Table;

/// The standardisation of the arm values: `(x - mean) / (std + 1e-8)`, as LeRobot's
/// `MEAN_STD` normalisation does.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Normalization {
    /// Mean of each arm state value.
    pub state_mean: Vec<f64>,
    /// Standard deviation of each arm state value.
    pub state_std: Vec<f64>,
    /// Mean of each regressed action value ([`Mapping::regressed_action_dims`]).
    pub action_mean: Vec<f64>,
    /// Standard deviation of each regressed action value.
    pub action_std: Vec<f64>,
    /// Where the statistics come from.
    pub source: String,
}

/// The `eps` of the standardisation.
pub const NORM_EPS: f64 = 1e-8;

impl Normalization {
    /// The identity (no standardisation).
    pub fn identity(state: usize, action: usize) -> Self {
        Self {
            state_mean: vec![0.0; state],
            state_std: vec![1.0 - NORM_EPS; state],
            action_mean: vec![0.0; action],
            action_std: vec![1.0 - NORM_EPS; action],
            source: "none".into(),
        }
    }

    /// A model-space action value back in the dataset's units.
    pub fn unnormalize_action(&self, a: &[f32]) -> Vec<f64> {
        a.iter()
            .zip(self.action_mean.iter().zip(&self.action_std))
            .map(|(&x, (m, s))| x as f64 * (s + NORM_EPS) + m)
            .collect()
    }
}

/// The conversion between a LeRobot dataset's state and action vectors and GR-1's inputs and
/// targets, both ways: what training reads and what `gr1 serve` answers with. Stored beside a
/// model trained on the dataset (`lerobot.json` in the model folder).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ActionUnits {
    /// The mapping training used.
    pub mapping: Mapping,
    /// The standardisation training used.
    pub normalization: Normalization,
    /// Width of the dataset's state vector.
    pub state_width: usize,
    /// Width of the dataset's action vector.
    pub action_width: usize,
    /// The action's gripper value that means open and the one that means closed (the max and
    /// the min of the dataset's statistics, swapped when `open_when` is below).
    pub gripper_open_closed: Option<(f64, f64)>,
    /// Frames per second of the dataset.
    pub fps: f64,
}

/// The regressed action values of a raw `(state, action)` before standardisation:
/// [`Mapping::regressed_action_dims`] of `action`, minus the paired state values with
/// `actions=minus_state`.
fn regressed(m: &Mapping, state: &[f32], action: &[f32]) -> Vec<f64> {
    m.regressed_action_dims()
        .iter()
        .enumerate()
        .map(|(j, &d)| {
            let mut v = action[d] as f64;
            if m.actions == ActionMode::MinusState && j < m.action_arm.len() {
                v -= state[m.state_arm[j]] as f64;
            }
            v
        })
        .collect()
}

impl ActionUnits {
    /// The model's arm state (standardised) and gripper state (±1) of a raw state vector.
    pub fn observe(&self, state: &[f32]) -> std::result::Result<(Vec<f32>, f32), String> {
        if state.len() != self.state_width {
            return Err(format!(
                "{} values, the dataset's {} has {}",
                state.len(),
                self.mapping.state,
                self.state_width
            ));
        }
        let (m, n) = (&self.mapping, &self.normalization);
        let arm = m
            .state_arm
            .iter()
            .enumerate()
            .map(|(j, &d)| {
                ((state[d] as f64 - n.state_mean[j]) / (n.state_std[j] + NORM_EPS)) as f32
            })
            .collect();
        let gripper = m.state_gripper.map_or(-1.0, |g| {
            m.gripper.sign(state[g] as f64, m.gripper.state_threshold)
        });
        Ok((arm, gripper))
    }

    /// The model's arm action target (standardised) and gripper target (±1) of a raw
    /// `(state, action)`.
    pub fn target(&self, state: &[f32], action: &[f32]) -> (Vec<f32>, f32) {
        let (m, n) = (&self.mapping, &self.normalization);
        let arm = regressed(m, state, action)
            .iter()
            .enumerate()
            .map(|(j, &v)| ((v - n.action_mean[j]) / (n.action_std[j] + NORM_EPS)) as f32)
            .collect();
        let gripper = m.action_gripper.map_or(-1.0, |g| {
            m.gripper.sign(action[g] as f64, m.gripper.action_threshold)
        });
        (arm, gripper)
    }

    /// The dataset's action vector for a predicted arm (model space) and gripper (±1), with
    /// the current raw state vector (`actions=minus_state` adds it back).
    pub fn action(&self, arm: &[f32], gripper: f32, state: &[f32]) -> Vec<f64> {
        let m = &self.mapping;
        let arm = self.normalization.unnormalize_action(arm);
        let mut out = vec![0.0; self.action_width];
        for (j, &d) in m.regressed_action_dims().iter().enumerate() {
            let mut v = arm[j];
            if m.actions == ActionMode::MinusState && j < m.action_arm.len() {
                v += state.get(m.state_arm[j]).copied().unwrap_or(0.0) as f64;
            }
            out[d] = v;
        }
        if let (Some(g), Some((open, closed)), false) =
            (m.action_gripper, self.gripper_open_closed, m.gripper.as_arm)
        {
            out[g] = if gripper > 0.0 { open } else { closed };
        }
        out
    }
}

/// One frame's place.
#[derive(Debug, Clone, Copy)]
struct FrameRow {
    episode: u32,
    frame_index: u64,
    timestamp: f64,
    table: u32,
    row: u32,
}

/// An opened LeRobot dataset.
pub struct LeRobotDataset {
    /// The dataset folder.
    pub root: PathBuf,
    /// `meta/info.json`.
    pub info: Info,
    /// The episode table.
    pub episode_table: Vec<Episode>,
    /// Task strings by index.
    pub tasks: BTreeMap<i64, String>,
    /// Statistics of the vector features.
    pub stats: BTreeMap<String, FeatureStats>,
    /// The file they come from (`meta/stats.json`, or v2.1's pooled per-episode statistics).
    pub stats_source: &'static str,
    /// The mapping in use.
    pub mapping: Mapping,
    /// The conversion of its state and action vectors (mapping and standardisation).
    pub units: ActionUnits,
    episodes: Vec<(u64, u64)>,
    segments: Vec<Segment>,
    frames: Vec<FrameRow>,
    state: Vec<f32>,
    action: Vec<f32>,
    tables: Vec<Table>,
    ffmpeg: Option<PathBuf>,
}

impl std::fmt::Debug for LeRobotDataset {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "LeRobotDataset({}, {} episodes, {} frames)",
            self.root.display(),
            self.episodes.len(),
            self.frames.len()
        )
    }
}

/// Whether `dir` looks like a LeRobot dataset (it has `meta/info.json`).
pub fn is_lerobot(dir: &Path) -> bool {
    dir.join("meta").join("info.json").is_file()
}

/// The mapping gr1 proposes for the dataset at `root`, with its reasons.
pub fn propose(root: &Path) -> Result<(Info, Mapping, mapping::Reasons)> {
    let info = Info::read(root)?;
    let keys = vector_keys(&info);
    let (stats, _) = meta::read_stats(root, &keys)?;
    let (m, why) = Mapping::propose(&info, &stats)
        .map_err(|e| DataError::field(&root.join("meta/info.json"), "features", e))?;
    Ok((info, m, why))
}

fn vector_keys(info: &Info) -> Vec<&str> {
    info.features
        .iter()
        .filter(|(_, f)| !f.is_camera())
        .map(|(k, _)| k.as_str())
        .collect()
}

impl LeRobotDataset {
    /// Opens the dataset at `root` with `mapping` (None: the proposed one).
    pub fn open(root: &Path, mapping: Option<Mapping>) -> Result<Self> {
        let info = Info::read(root)?;
        let info_path = root.join("meta").join("info.json");
        let (stats, stats_source) = meta::read_stats(root, &vector_keys(&info))?;
        let mapping = match mapping {
            Some(m) => m,
            None => {
                Mapping::propose(&info, &stats)
                    .map_err(|e| DataError::field(&info_path, "features", e))?
                    .0
            }
        };
        mapping
            .check(&info)
            .map_err(|e| DataError::field(&info_path, "<mapping>", e))?;
        let episode_table = meta::read_episodes(root, &info)?;
        let tasks = meta::read_tasks(root, &info)?;
        let uses_video = std::iter::once(&mapping.static_camera)
            .chain(mapping.wrist_camera.as_ref())
            .any(|k| info.features[k].dtype == "video");
        let ffmpeg = if uses_video {
            Some(video::ffmpeg()?)
        } else {
            None
        };

        // The data files, in the episode table's order.
        let mut files: Vec<PathBuf> = Vec::new();
        for e in &episode_table {
            if !files.contains(&e.data_file) {
                files.push(e.data_file.clone());
            }
        }
        let total: u64 = episode_table.iter().map(|e| e.length).sum();
        if total > 1 << 31 {
            return Err(DataError::Dataset {
                path: root.to_path_buf(),
                message: format!("{total} frames: gr1 reads datasets of up to 2^31 frames"),
            });
        }
        let ws = info.features[&mapping.state].width();
        let wa = info.features[&mapping.action].width();
        // The episode table's lengths must be rows the data files hold, and their values
        // must fit the reader's limit, before anything of that size is allocated.
        let opened: Vec<Table> = files
            .iter()
            .map(|f| Table::open(f))
            .collect::<Result<_>>()?;
        let rows: u64 = opened.iter().map(|t| t.rows() as u64).sum();
        if total > rows {
            return Err(DataError::Dataset {
                path: root.join("meta/episodes"),
                message: format!(
                    "the episodes' lengths add up to {total} frames; their data files hold {rows} rows"
                ),
            });
        }
        let bytes = total.saturating_mul((ws + wa) as u64 * 4 + 64);
        let limit = gr1_io::Limits::default().max_bytes;
        if bytes > limit {
            return Err(DataError::Dataset {
                path: root.to_path_buf(),
                message: format!(
                    "{total} frames of {ws} state and {wa} action values take {bytes} bytes; \
                     gr1 reads at most {limit}"
                ),
            });
        }
        let mut frames: Vec<Option<FrameRow>> = vec![None; total as usize];
        let mut task_of = vec![0i64; total as usize];
        let mut state = vec![0f32; total as usize * ws];
        let mut action = vec![0f32; total as usize * wa];
        let mut tables = Vec::new();
        for (ti, (t, f)) in opened.into_iter().zip(&files).enumerate() {
            let index = t.integers("index")?;
            let episode = t.integers("episode_index")?;
            let frame_index = t.integers("frame_index")?;
            let timestamp = t.numbers("timestamp")?;
            let task_index = t.integers("task_index")?;
            let s = t.numbers(&mapping.state)?;
            let a = t.numbers(&mapping.action)?;
            for (name, got, want) in [
                (&mapping.state, s.width, ws),
                (&mapping.action, a.width, wa),
            ] {
                if got != want {
                    return Err(DataError::field(
                        f,
                        name.as_str(),
                        format!("{got} values per row, info.json says {want}"),
                    ));
                }
            }
            if timestamp.width != 1 {
                return Err(DataError::field(
                    f,
                    "timestamp",
                    "expected one value per row",
                ));
            }
            for r in 0..index.len() {
                let g = index[r];
                let slot = usize::try_from(g)
                    .ok()
                    .filter(|&g| g < frames.len())
                    .ok_or_else(|| {
                        DataError::field(
                            f,
                            "index",
                            format!(
                                "row {r}: {g} is outside 0..{} (the episodes' lengths)",
                                total
                            ),
                        )
                    })?;
                if frames[slot].is_some() {
                    return Err(DataError::field(
                        f,
                        "index",
                        format!("row {r}: frame {g} appears twice"),
                    ));
                }
                let ep = u32::try_from(episode[r])
                    .ok()
                    .filter(|&e| (e as usize) < episode_table.len())
                    .ok_or_else(|| {
                        DataError::field(
                            f,
                            "episode_index",
                            format!("row {r}: no episode {}", episode[r]),
                        )
                    })?;
                frames[slot] = Some(FrameRow {
                    episode: ep,
                    frame_index: u64::try_from(frame_index[r]).map_err(|_| {
                        DataError::field(f, "frame_index", format!("row {r}: negative"))
                    })?,
                    timestamp: timestamp.values[r],
                    table: ti as u32,
                    row: r as u32,
                });
                task_of[slot] = task_index[r];
                for (dst, src, w) in [(&mut state, &s.values, ws), (&mut action, &a.values, wa)] {
                    for j in 0..w {
                        dst[slot * w + j] = src[r * w + j] as f32;
                    }
                }
            }
            tables.push(t);
        }
        let frames: Vec<FrameRow> = frames
            .into_iter()
            .enumerate()
            .map(|(i, f)| {
                f.ok_or_else(|| DataError::Dataset {
                    path: root.to_path_buf(),
                    message: format!(
                        "frame {i} is in no data file (the episodes list {total} frames)"
                    ),
                })
            })
            .collect::<Result<_>>()?;

        // Episodes: contiguous runs of global indices, in frame order; segments: runs of one
        // task within an episode.
        let mut episodes = vec![(u64::MAX, 0u64); episode_table.len()];
        for (i, f) in frames.iter().enumerate() {
            let e = &mut episodes[f.episode as usize];
            e.0 = e.0.min(i as u64);
            e.1 = e.1.max(i as u64);
        }
        let mut segments = Vec::new();
        for (ei, (&(s, e), meta)) in episodes.iter().zip(&episode_table).enumerate() {
            let where_ = || root.join("meta");
            if s == u64::MAX {
                return Err(DataError::Dataset {
                    path: where_(),
                    message: format!("episode {ei} has no frames in the data files"),
                });
            }
            if e - s + 1 != meta.length {
                return Err(DataError::Dataset {
                    path: where_(),
                    message: format!(
                        "episode {ei}: the episode table says {} frames, the data has {} \
                         (or they are not contiguous)",
                        meta.length,
                        e - s + 1
                    ),
                });
            }
            for i in s..=e {
                let f = &frames[i as usize];
                if f.episode as usize != ei || f.frame_index != i - s {
                    return Err(DataError::Dataset {
                        path: tables[f.table as usize].path.clone(),
                        message: format!(
                            "frame {i}: episode {} frame_index {}, expected episode {ei} frame {}",
                            f.episode,
                            f.frame_index,
                            i - s
                        ),
                    });
                }
            }
            let mut start = s;
            for i in s..=e {
                if i == e || task_of[i as usize + 1] != task_of[start as usize] {
                    let task = tasks.get(&task_of[start as usize]).ok_or_else(|| {
                        DataError::field(
                            &tables[frames[start as usize].table as usize].path,
                            "task_index",
                            format!("frame {start}: no task {}", task_of[start as usize]),
                        )
                    })?;
                    segments.push(Segment {
                        start,
                        end: i,
                        instruction: task.clone(),
                        task: task.clone(),
                    });
                    start = i + 1;
                }
            }
        }

        let mut ds = Self {
            root: root.to_path_buf(),
            units: ActionUnits {
                normalization: Normalization::identity(0, 0),
                mapping: mapping.clone(),
                state_width: info.features[&mapping.state].width(),
                action_width: info.features[&mapping.action].width(),
                gripper_open_closed: None,
                fps: info.fps,
            },
            info,
            episode_table,
            tasks,
            stats,
            stats_source,
            mapping,
            episodes,
            segments,
            frames,
            state,
            action,
            tables,
            ffmpeg,
        };
        ds.units.normalization = ds.measure_normalization()?;
        ds.units.gripper_open_closed = ds.gripper_open_closed();
        Ok(ds)
    }

    fn measure_normalization(&self) -> Result<Normalization> {
        let m = &self.mapping;
        let (ns, na) = (m.state_arm_dim(), m.action_arm_dim());
        if !m.normalize {
            return Ok(Normalization::identity(ns, na));
        }
        let path = self
            .root
            .join(self.stats_source.split(' ').next().unwrap_or_default());
        let pick = |key: &str, dims: &[usize]| -> Result<(Vec<f64>, Vec<f64>)> {
            let s = self.stats.get(key).ok_or_else(|| {
                DataError::field(
                    &path,
                    key,
                    "no statistics for it (normalize=false trains without)",
                )
            })?;
            dims.iter()
                .map(|&d| match (s.mean.get(d), s.std.get(d)) {
                    (Some(&m), Some(&sd)) if sd >= 0.0 => Ok((m, sd)),
                    _ => Err(DataError::field(
                        &path,
                        key,
                        format!("no mean/std for dim {d}"),
                    )),
                })
                .collect::<Result<Vec<_>>>()
                .map(|v| v.into_iter().unzip())
        };
        let (state_mean, state_std) = pick(&m.state, &m.state_arm)?;
        let dims = m.regressed_action_dims();
        let (action_mean, action_std, source) = if m.actions == ActionMode::AsStored {
            let (a, b) = pick(&m.action, &dims)?;
            (a, b, self.stats_source.to_string())
        } else {
            // action - state has no entry in stats.json: measured over every frame.
            let n = self.frames.len().max(1) as f64;
            let mut mean = vec![0f64; dims.len()];
            let mut sq = vec![0f64; dims.len()];
            for i in 0..self.frames.len() {
                let v = regressed(m, self.raw_state_at(i), self.raw_action_at(i));
                for j in 0..dims.len() {
                    mean[j] += v[j] / n;
                    sq[j] += v[j] * v[j] / n;
                }
            }
            let std = mean
                .iter()
                .zip(&sq)
                .map(|(m, q)| (q - m * m).max(0.0).sqrt())
                .collect();
            (
                mean,
                std,
                format!(
                    "{} (state); action - state measured over all frames",
                    self.stats_source
                ),
            )
        };
        Ok(Normalization {
            state_mean,
            state_std,
            action_mean,
            action_std,
            source,
        })
    }

    fn raw_state_at(&self, i: usize) -> &[f32] {
        let w = self.state_width();
        &self.state[i * w..(i + 1) * w]
    }

    fn raw_action_at(&self, i: usize) -> &[f32] {
        let w = self.action_width();
        &self.action[i * w..(i + 1) * w]
    }

    fn state_width(&self) -> usize {
        self.info.features[&self.mapping.state].width()
    }

    fn action_width(&self) -> usize {
        self.info.features[&self.mapping.action].width()
    }

    /// The raw state vector of frame `index`, as the dataset stores it.
    pub fn raw_state(&self, index: u64) -> Option<&[f32]> {
        let w = self.state_width();
        self.state.get(index as usize * w..(index as usize + 1) * w)
    }

    /// The raw action vector of frame `index`, as the dataset stores it.
    pub fn raw_action_vector(&self, index: u64) -> Option<&[f32]> {
        let w = self.action_width();
        self.action
            .get(index as usize * w..(index as usize + 1) * w)
    }

    /// The task string of frame `index`.
    pub fn task_of(&self, index: u64) -> Option<&str> {
        self.segments
            .iter()
            .find(|s| s.start <= index && index <= s.end)
            .map(|s| s.task.as_str())
    }

    /// `timestamp` of frame `index`.
    pub fn timestamp(&self, index: u64) -> Option<f64> {
        self.frames.get(index as usize).map(|f| f.timestamp)
    }

    fn gripper_open_closed(&self) -> Option<(f64, f64)> {
        let m = &self.mapping;
        let g = m.action_gripper?;
        let s = self.stats.get(&m.action)?;
        let (lo, hi) = (*s.min.get(g)?, *s.max.get(g)?);
        Some(match m.gripper.open_when {
            OpenWhen::Above => (hi, lo),
            OpenWhen::Below => (lo, hi),
        })
    }

    /// The images of camera `key` for frames `first..first + count` (one episode).
    pub fn camera_frames(
        &self,
        key: &str,
        first: u64,
        count: u64,
    ) -> Result<Vec<gr1_preprocess::Image>> {
        let f0 = self.frame(first)?;
        let size = self.feature(key)?.image_size().expect("checked at open");
        if let Some((file, time)) = self.video_at(key, first)? {
            let ffmpeg = self.ffmpeg.as_ref().expect("found at open");
            video::decode_frames(ffmpeg, file, time, count as usize, self.info.fps, size)
        } else {
            let t = &self.tables[f0.table as usize];
            let rows = f0.row as usize..f0.row as usize + count as usize;
            let col = t.read(&[key], Some(rows.clone()))?.remove(0);
            let bytes = table::image_bytes(&col, &t.path, key)?;
            bytes
                .iter()
                .enumerate()
                .map(|(i, b)| {
                    crate::image_file::decode(b, &t.path, &format!("{key} row {}", rows.start + i))
                })
                .collect()
        }
    }

    /// The feature `key` of info.json.
    fn feature(&self, key: &str) -> Result<&meta::Feature> {
        self.info.features.get(key).ok_or_else(|| {
            DataError::field(&self.root.join("meta/info.json"), key, "no such feature")
        })
    }

    /// Where frame `index` of camera `key` lies: its mp4 and the time in it, or `None` for a
    /// camera stored in the parquet.
    fn video_at(&self, key: &str, index: u64) -> Result<Option<(&Path, f64)>> {
        let f0 = self.frame(index)?;
        if self.feature(key)?.dtype != "video" {
            return Ok(None);
        }
        let ep = &self.episode_table[f0.episode as usize];
        let (file, from) = ep.videos.get(key).ok_or_else(|| {
            DataError::field(
                &self.root.join("meta"),
                key,
                format!("episode {} lists no video for it", ep.index),
            )
        })?;
        Ok(Some((file.as_path(), from + f0.timestamp)))
    }

    /// Camera `key`'s frames of several runs `(first, count)`; video runs are decoded many
    /// per ffmpeg process ([`video::decode_runs`]).
    fn camera_runs(
        &self,
        key: &str,
        runs: &[(u64, u64)],
    ) -> Vec<Result<Vec<gr1_preprocess::Image>>> {
        use rayon::prelude::*;
        let located: Vec<Result<Option<(&Path, f64)>>> = runs
            .iter()
            .map(|&(first, _)| self.video_at(key, first))
            .collect();
        let video: Vec<video::Run<'_>> = located
            .iter()
            .zip(runs)
            .filter_map(|(l, &(_, count))| match l {
                Ok(Some((file, time))) => Some(video::Run {
                    file,
                    time: *time,
                    count: count as usize,
                }),
                _ => None,
            })
            .collect();
        let mut decoded = if video.is_empty() {
            Vec::new()
        } else {
            let size = self.info.features[key]
                .image_size()
                .expect("checked at open");
            let ffmpeg = self.ffmpeg.as_ref().expect("found at open");
            video::decode_runs(ffmpeg, &video, self.info.fps, size)
        }
        .into_iter();
        let results: Vec<Option<Result<Vec<gr1_preprocess::Image>>>> = located
            .into_iter()
            .map(|l| match l {
                Ok(Some(_)) => Some(decoded.next().expect("one result per video run")),
                Ok(None) => None,
                Err(e) => Some(Err(e)),
            })
            .collect();
        results
            .into_par_iter()
            .zip(runs)
            .map(|(r, &(first, count))| r.unwrap_or_else(|| self.camera_frames(key, first, count)))
            .collect()
    }

    /// Checks that frames `first..first + count` lie in one episode; the count, at least 1.
    fn check_run(&self, first: u64, count: u64) -> Result<u64> {
        let f0 = self.frame(first)?;
        let last = first + count.max(1) - 1;
        let fl = self.frame(last)?;
        if fl.episode != f0.episode {
            return Err(DataError::Dataset {
                path: self.root.clone(),
                message: format!("frames {first}..={last} span two episodes"),
            });
        }
        Ok(count.max(1))
    }

    /// The steps of frames `first..` from their decoded camera frames.
    fn steps(
        &self,
        first: u64,
        st: Vec<gr1_preprocess::Image>,
        wr: Option<Vec<gr1_preprocess::Image>>,
    ) -> Vec<Step> {
        let mut wr = wr.map(|w| w.into_iter());
        st.into_iter()
            .enumerate()
            .map(|(k, rgb_static)| {
                let i = first as usize + k;
                let (arm_state, gripper_state, arm_action, gripper_action) = self.robot_values(i);
                Step {
                    index: i as u64,
                    rgb_static,
                    rgb_gripper: wr.as_mut().and_then(|w| w.next()),
                    arm_state,
                    gripper_state,
                    arm_action,
                    gripper_action,
                }
            })
            .collect()
    }

    fn frame(&self, index: u64) -> Result<FrameRow> {
        self.frames
            .get(index as usize)
            .copied()
            .ok_or_else(|| DataError::Dataset {
                path: self.root.clone(),
                message: format!("no frame {index} (the dataset has {})", self.frames.len()),
            })
    }

    /// Frame `i`'s step values (no images) in model units.
    fn robot_values(&self, i: usize) -> (Vec<f32>, f32, Vec<f32>, f32) {
        let (s, a) = (self.raw_state_at(i), self.raw_action_at(i));
        let (arm_state, gripper_state) = self.units.observe(s).expect("widths checked at open");
        let (arm_action, gripper_action) = self.units.target(s, a);
        (arm_state, gripper_state, arm_action, gripper_action)
    }
}

impl FrameSource for LeRobotDataset {
    fn location(&self) -> &Path {
        &self.root
    }
    fn episodes(&self) -> &[(u64, u64)] {
        &self.episodes
    }
    fn segments(&self) -> &[Segment] {
        &self.segments
    }
    fn read_step(&self, index: u64) -> Result<Step> {
        Ok(self.read_steps(index, 1)?.remove(0))
    }
    fn read_steps(&self, first: u64, count: u64) -> Result<Vec<Step>> {
        let count = self.check_run(first, count)?;
        let (st, wr) = rayon::join(
            || self.camera_frames(&self.mapping.static_camera, first, count),
            || {
                self.mapping
                    .wrist_camera
                    .as_ref()
                    .map(|k| self.camera_frames(k, first, count))
                    .transpose()
            },
        );
        Ok(self.steps(first, st?, wr?))
    }
    fn read_windows(&self, runs: &[(u64, u64)]) -> Vec<Result<Vec<Step>>> {
        let checked: Vec<Result<(u64, u64)>> = runs
            .iter()
            .map(|&(first, count)| self.check_run(first, count).map(|c| (first, c)))
            .collect();
        let ok: Vec<(u64, u64)> = checked
            .iter()
            .filter_map(|r| r.as_ref().ok().copied())
            .collect();
        let (st, wr) = rayon::join(
            || self.camera_runs(&self.mapping.static_camera, &ok),
            || {
                self.mapping
                    .wrist_camera
                    .as_ref()
                    .map(|k| self.camera_runs(k, &ok))
            },
        );
        let mut st = st.into_iter();
        let mut wr = wr.map(|w| w.into_iter());
        checked
            .into_iter()
            .map(|r| {
                let (first, _) = r?;
                let s = st.next().expect("one result per run");
                let w = wr.as_mut().map(|w| w.next().expect("one result per run"));
                Ok(self.steps(first, s?, w.transpose()?))
            })
            .collect()
    }
    fn arm_dims(&self) -> (usize, usize) {
        (self.mapping.state_arm_dim(), self.mapping.action_arm_dim())
    }
    fn frame_label(&self, index: u64) -> String {
        match self.frames.get(index as usize) {
            Some(f) => format!(
                "{} episode {} frame {}",
                self.root.display(),
                f.episode,
                f.frame_index
            ),
            None => format!("{}#{index}", self.root.display()),
        }
    }
}
