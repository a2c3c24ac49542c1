//! A CALVIN split folder (`training/` or `validation/` of `task_ABCD_D`, `task_ABC_D`,
//! `task_D_D` or `calvin_debug_dataset`).
//!
//! Layout (mees/calvin dataset/README.md): one `episode_%07d.npz` per frame (global index,
//! written with `np.savez_compressed`; plain `np.savez` is accepted too), `ep_start_end_ids.npy`
//! (int64 `(E, 2)`, **inclusive** ends), `lang_annotations/auto_lang_ann.npy` (see
//! [`crate::lang_ann`]). Per frame gr1 reads `rgb_static` (uint8 200x200x3), `rgb_gripper`
//! (uint8 84x84x3), `robot_obs` (15: tcp xyz, tcp Euler xyz, gripper width, 7 joints, gripper
//! action) and `rel_actions` (7: xyz and Euler deltas scaled by 50 / 20 and clipped to [-1, 1],
//! gripper -1 close / +1 open); any float dtype is accepted for the vectors.

use std::path::{Path, PathBuf};

use gr1_preprocess::Image;

use crate::error::{DataError, Result};
use crate::lang_ann::{read_lang_annotations, Segment};
use crate::npy::{read_npy, read_npz};

/// One decoded CALVIN frame.
#[derive(Debug, Clone)]
pub struct RawFrame {
    /// Global frame index.
    pub index: u64,
    /// Static camera.
    pub rgb_static: Image,
    /// Gripper camera.
    pub rgb_gripper: Image,
    /// `robot_obs`.
    pub robot_obs: [f32; 15],
    /// `rel_actions`.
    pub rel_actions: [f32; 7],
}

/// An opened split folder.
#[derive(Debug, Clone)]
pub struct CalvinSplit {
    /// The folder.
    pub dir: PathBuf,
    /// `(start, end)` of every episode, inclusive.
    pub episodes: Vec<(u64, u64)>,
    /// The language-annotated segments.
    pub segments: Vec<Segment>,
}

fn image(arr: &crate::npy::Array, path: &Path, field: &str, side: Option<usize>) -> Result<Image> {
    if !arr.is_u8() || arr.shape.len() != 3 || arr.shape[2] != 3 || arr.shape[..2].contains(&0) {
        return Err(DataError::field(
            path,
            field,
            format!(
                "expected a uint8 H x W x 3 image, found {} of shape {:?}{}",
                arr.descr,
                arr.shape,
                if arr.shape.len() == 3 && arr.shape[..2].contains(&0) {
                    " (a side of 0)"
                } else {
                    ""
                }
            ),
        ));
    }
    if let Some(s) = side {
        if arr.shape[0] != s || arr.shape[1] != s {
            return Err(DataError::field(
                path,
                field,
                format!("expected {s} x {s} x 3, found {:?}", arr.shape),
            ));
        }
    }
    Ok(Image {
        height: arr.shape[0],
        width: arr.shape[1],
        pixels: arr.data.clone(),
    })
}

fn vector<const N: usize>(arr: &crate::npy::Array, path: &Path, field: &str) -> Result<[f32; N]> {
    let v = arr.to_f32();
    if v.len() != N || arr.shape.iter().product::<usize>() != N {
        return Err(DataError::field(
            path,
            field,
            format!("expected {N} values, found shape {:?}", arr.shape),
        ));
    }
    if let Some(i) = v.iter().position(|x| !x.is_finite()) {
        return Err(DataError::field(
            path,
            field,
            format!("value {i} is {} (not finite)", v[i]),
        ));
    }
    Ok(std::array::from_fn(|i| v[i]))
}

impl CalvinSplit {
    /// Opens a split folder: reads the episode table and the language annotations.
    pub fn open(dir: &Path) -> Result<Self> {
        if !dir.is_dir() {
            return Err(DataError::Dataset {
                path: dir.to_path_buf(),
                message: "not a folder (expected a CALVIN training/ or validation/ folder)".into(),
            });
        }
        let ids_path = dir.join("ep_start_end_ids.npy");
        let ids = read_npy(&ids_path)?;
        if ids.shape.len() != 2 || ids.shape[1] != 2 {
            return Err(DataError::field(
                &ids_path,
                "<file>",
                format!("expected shape (E, 2), found {:?}", ids.shape),
            ));
        }
        let v = ids.to_i64();
        let mut episodes = Vec::new();
        for (i, p) in v.chunks_exact(2).enumerate() {
            if p[0] < 0 || p[1] < p[0] {
                return Err(DataError::field(
                    &ids_path,
                    format!("[{i}]"),
                    format!("({}, {}) is not an inclusive range", p[0], p[1]),
                ));
            }
            episodes.push((p[0] as u64, p[1] as u64));
        }
        let split = Self {
            dir: dir.to_path_buf(),
            episodes,
            segments: Vec::new(),
        };
        split.check_episodes(&ids_path)?;
        let ann_path = dir.join("lang_annotations").join("auto_lang_ann.npy");
        let segments = read_lang_annotations(&ann_path)?;
        for (i, s) in segments.iter().enumerate() {
            let inside = split
                .episode_of(s.start)
                .is_some_and(|(_, end)| s.end <= end);
            if !inside {
                return Err(DataError::field(
                    &ann_path,
                    format!("info.indx[{i}]"),
                    format!(
                        "frames {}..={} do not lie within one episode of ep_start_end_ids.npy",
                        s.start, s.end
                    ),
                ));
            }
        }
        Ok(Self { segments, ..split })
    }

    /// The episode table against the files that back it: episodes in order without overlap,
    /// each one's first and last frame file present, and no more frames in all than
    /// `episode_*.npz` files in the folder (so that a table claiming 10^12 frames over a few
    /// files is refused before anything is sized by it).
    fn check_episodes(&self, ids_path: &Path) -> Result<()> {
        let bad = |i: usize, m: String| DataError::field(ids_path, format!("[{i}]"), m);
        for (i, w) in self.episodes.windows(2).enumerate() {
            if w[1].0 <= w[0].1 {
                return Err(bad(
                    i + 1,
                    format!(
                        "episode ({}, {}) starts before the previous one ends at {}",
                        w[1].0, w[1].1, w[0].1
                    ),
                ));
            }
        }
        for (i, &(start, end)) in self.episodes.iter().enumerate() {
            for f in [start, end] {
                if !self.frame_path(f).is_file() {
                    return Err(bad(
                        i,
                        format!(
                            "episode ({start}, {end}) needs {}, which is not in the folder",
                            self.frame_path(f).display()
                        ),
                    ));
                }
            }
        }
        let files = std::fs::read_dir(&self.dir)
            .map_err(|e| DataError::io(&self.dir, e))?
            .filter_map(|e| e.ok())
            .filter(|e| {
                let name = e.file_name();
                let name = name.to_string_lossy();
                name.starts_with("episode_") && name.ends_with(".npz")
            })
            .count() as u64;
        let frames = self
            .episodes
            .iter()
            .try_fold(0u64, |n, (s, e)| n.checked_add(e - s + 1))
            .unwrap_or(u64::MAX);
        if frames > files {
            return Err(DataError::field(
                ids_path,
                "<file>",
                format!(
                    "the episodes hold {frames} frames, but the folder has only {files} \
                     episode_*.npz files"
                ),
            ));
        }
        Ok(())
    }

    /// `episode_%07d.npz` of frame `index`.
    pub fn frame_path(&self, index: u64) -> PathBuf {
        self.dir.join(format!("episode_{index:07}.npz"))
    }

    /// The episode `(start, end)` holding frame `index`.
    pub fn episode_of(&self, index: u64) -> Option<(u64, u64)> {
        // The episodes are in order without overlap (checked when the split was opened).
        let i = self.episodes.partition_point(|&(_, e)| e < index);
        self.episodes
            .get(i)
            .copied()
            .filter(|&(s, e)| s <= index && index <= e)
    }

    /// Frames in all episodes.
    pub fn num_frames(&self) -> u64 {
        self.episodes.iter().map(|(s, e)| e - s + 1).sum()
    }

    /// Reads and checks frame `index`.
    pub fn read_frame(&self, index: u64) -> Result<RawFrame> {
        let path = self.frame_path(index);
        let names = ["rgb_static", "rgb_gripper", "robot_obs", "rel_actions"];
        let arrays = read_npz(&path, &names)?;
        Ok(RawFrame {
            index,
            rgb_static: image(&arrays[0], &path, "rgb_static", None)?,
            rgb_gripper: image(&arrays[1], &path, "rgb_gripper", None)?,
            robot_obs: vector::<15>(&arrays[2], &path, "robot_obs")?,
            rel_actions: vector::<7>(&arrays[3], &path, "rel_actions")?,
        })
    }
}
