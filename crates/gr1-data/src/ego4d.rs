//! Ego4D-style video clips for video pre-training (paper section 3.2.1 and A.1): short clips
//! with a narration, pre-extracted to frames equally spaced 1/3 s apart.
//!
//! A clip dataset is a folder with `manifest.jsonl`, one JSON object per line:
//! `{"clip_id": str, "source": str (video uid or file), "start_sec": f64, "end_sec": f64,
//! "narration": str, "frames_dir": str (relative to the manifest), "fps": f64}` and, in each
//! `frames_dir`, the frames as `000000.jpg` / `.png`, in order. [`clips_from_narrations`]
//! builds such a folder from Ego4D's `annotations/narration.json` and its videos, with the
//! `ffmpeg` command.

use std::path::{Path, PathBuf};
use std::process::Command;

use gr1_preprocess::{image::preprocess_u8_hwc, Image};
use serde::{Deserialize, Serialize};

use crate::error::{DataError, Result};
use crate::sample::Sample;

/// The manifest file of a clip folder.
pub const MANIFEST: &str = "manifest.jsonl";

/// One clip of the manifest.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Clip {
    /// Unique id.
    pub clip_id: String,
    /// The source video (Ego4D video uid or file name).
    pub source: String,
    /// Start in the source video, seconds.
    pub start_sec: f64,
    /// End in the source video, seconds.
    pub end_sec: f64,
    /// The narration, used as the instruction.
    pub narration: String,
    /// Frame folder, relative to the manifest.
    pub frames_dir: String,
    /// Frames per second of the extracted frames (3 for 1/3 s spacing).
    pub fps: f64,
}

/// An opened clip folder.
#[derive(Debug, Clone)]
pub struct ClipDataset {
    /// The folder holding the manifest.
    pub root: PathBuf,
    /// The clips, with their frame files in order.
    pub clips: Vec<(Clip, Vec<PathBuf>)>,
}

impl ClipDataset {
    /// Reads `root/manifest.jsonl` and lists every clip's frames. A clip whose folder has no
    /// frame is an error naming it (or, with `skip_bad`, is dropped and counted).
    pub fn open(root: &Path, skip_bad: bool) -> Result<(Self, usize)> {
        let path = root.join(MANIFEST);
        let text = std::fs::read_to_string(&path).map_err(|e| DataError::io(&path, e))?;
        let mut clips = Vec::new();
        let mut skipped = 0;
        for (i, line) in text
            .lines()
            .enumerate()
            .filter(|(_, l)| !l.trim().is_empty())
        {
            let clip: Clip = serde_json::from_str(line).map_err(|e| {
                DataError::field(
                    &path,
                    format!("line {}", i + 1),
                    format!("not a clip record: {e}"),
                )
            })?;
            let rel = gr1_io::relative_path(&clip.frames_dir).ok_or_else(|| {
                DataError::field(
                    &path,
                    format!("line {}: frames_dir", i + 1),
                    format!(
                        "`{}` leaves the dataset folder: frames_dir must be a relative path \
                         without `..`",
                        clip.frames_dir
                    ),
                )
            })?;
            let dir = root.join(rel);
            let mut frames: Vec<PathBuf> = match std::fs::read_dir(&dir) {
                Ok(rd) => rd
                    .filter_map(|e| e.ok().map(|e| e.path()))
                    .filter(|p| {
                        p.extension()
                            .is_some_and(|x| x == "jpg" || x == "jpeg" || x == "png")
                    })
                    .collect(),
                Err(_) => Vec::new(),
            };
            frames.sort();
            if frames.is_empty() {
                if skip_bad {
                    skipped += 1;
                    continue;
                }
                return Err(DataError::field(
                    &path,
                    format!("line {}", i + 1),
                    format!("clip {}: no frames in {}", clip.clip_id, dir.display()),
                ));
            }
            clips.push((clip, frames));
        }
        if clips.is_empty() {
            return Err(DataError::Dataset {
                path: root.to_path_buf(),
                message: "the manifest lists no usable clip".into(),
            });
        }
        Ok((
            Self {
                root: root.to_path_buf(),
                clips,
            },
            skipped,
        ))
    }

    /// The window of `seq_len` frames (plus `delta_t` target frames) of clip `clip` from frame
    /// `start`, frames pre-processed to `size`; missing frames at the end are padding.
    pub fn load_window(
        &self,
        clip: usize,
        start: usize,
        seq_len: usize,
        delta_t: usize,
        size: usize,
    ) -> Result<Sample> {
        let (meta, frames) = &self.clips[clip];
        let frame = 3 * size * size;
        let total = seq_len + delta_t;
        let mut static_frames = vec![0f32; total * frame];
        let mut frame_valid = vec![0u8; total];
        let mut attention_mask = vec![0u8; seq_len];
        for t in 0..total {
            let Some(p) = frames.get(start + t) else {
                break;
            };
            let img = read_image(p)?;
            let x = preprocess_u8_hwc(
                &img.pixels,
                img.height,
                img.width,
                size,
                &candle_core::Device::Cpu,
            )
            .and_then(|x| x.flatten_all()?.to_vec1::<f32>())
            .map_err(|e| DataError::field(p, "<pre-processing>", e.to_string()))?;
            static_frames[t * frame..(t + 1) * frame].copy_from_slice(&x);
            frame_valid[t] = 1;
            if t < seq_len {
                attention_mask[t] = 1;
            }
        }
        Ok(Sample {
            instruction: meta.narration.clone(),
            task: None,
            seq_len,
            delta_t,
            image_size: size,
            static_frames,
            gripper_frames: None,
            attention_mask,
            frame_valid,
            robot: None,
            origin: format!("{}#{}", meta.clip_id, start),
            frame_ids: vec![None; seq_len],
        })
    }
}

/// Decodes a JPEG or PNG frame (within [`crate::image_file`]'s limits).
pub fn read_image(path: &Path) -> Result<Image> {
    crate::image_file::read(path)
}

/// Writes a manifest (one JSON line per clip), atomically.
pub fn write_manifest(root: &Path, clips: &[Clip]) -> Result<()> {
    std::fs::create_dir_all(root).map_err(|e| DataError::io(root, e))?;
    let path = root.join(MANIFEST);
    let text: String = clips
        .iter()
        .map(|c| serde_json::to_string(c).expect("clip serialises") + "\n")
        .collect();
    let tmp = path.with_extension("jsonl.tmp");
    std::fs::write(&tmp, text).map_err(|e| DataError::io(&tmp, e))?;
    std::fs::rename(&tmp, &path).map_err(|e| DataError::io(&path, e))
}

/// Clips from Ego4D's `narration.json` (`{video_uid: {"narration_pass_1": {"narrations":
/// [{"timestamp_sec", "narration_text", ...}]}, ...}}`): one clip of `clip_sec` seconds centred
/// on every narration of pass 1 (pass 2 when pass 1 is absent), at most `limit` in all. The
/// camera wearer's tag (`#C C`, `#O`) is removed from the text.
pub fn clips_from_narrations(
    narrations: &Path,
    clip_sec: f64,
    fps: f64,
    limit: Option<usize>,
) -> Result<Vec<Clip>> {
    let text = std::fs::read_to_string(narrations).map_err(|e| DataError::io(narrations, e))?;
    let v: serde_json::Value = serde_json::from_str(&text)
        .map_err(|e| DataError::field(narrations, "<file>", format!("not JSON: {e}")))?;
    let videos = v
        .as_object()
        .ok_or_else(|| DataError::field(narrations, "<root>", "expected {video_uid: {...}}"))?;
    let mut clips = Vec::new();
    for (uid, passes) in videos {
        if !gr1_io::plain_name(uid) {
            return Err(DataError::field(
                narrations,
                format!("video uid `{uid}`"),
                "is not a plain name (it would place clips outside --out)",
            ));
        }
        let pass = passes
            .get("narration_pass_1")
            .or_else(|| passes.get("narration_pass_2"));
        let Some(list) = pass
            .and_then(|p| p.get("narrations"))
            .and_then(|n| n.as_array())
        else {
            continue;
        };
        for (i, n) in list.iter().enumerate() {
            let (Some(t), Some(text)) = (
                n.get("timestamp_sec").and_then(|t| t.as_f64()),
                n.get("narration_text").and_then(|t| t.as_str()),
            ) else {
                return Err(DataError::field(
                    narrations,
                    format!("{uid}.narrations[{i}]"),
                    "expected timestamp_sec and narration_text",
                ));
            };
            let narration = clean_narration(text);
            if narration.is_empty() {
                continue;
            }
            let start = (t - clip_sec / 2.0).max(0.0);
            let clip_id = format!("{uid}_{i:05}");
            clips.push(Clip {
                frames_dir: format!("frames/{clip_id}"),
                clip_id,
                source: uid.clone(),
                start_sec: start,
                end_sec: start + clip_sec,
                narration,
                fps,
            });
            if limit.is_some_and(|l| clips.len() >= l) {
                return Ok(clips);
            }
        }
    }
    Ok(clips)
}

/// `"#C C picks up a knife"` -> `"C picks up a knife"`; drops `#unsure`-style tags.
pub fn clean_narration(text: &str) -> String {
    text.split_whitespace()
        .filter(|w| !w.starts_with('#'))
        .collect::<Vec<_>>()
        .join(" ")
}

/// Extracts a clip's frames with ffmpeg: `fps` frames per second from `start_sec` for
/// `end_sec - start_sec` seconds, short side scaled to `short_side`.
pub fn extract_clip(
    ffmpeg: &Path,
    video: &Path,
    clip: &Clip,
    root: &Path,
    short_side: u32,
) -> Result<()> {
    let rel = gr1_io::relative_path(&clip.frames_dir).ok_or_else(|| {
        DataError::field(
            root,
            format!("clip {}: frames_dir", clip.clip_id),
            format!("`{}` leaves the output folder", clip.frames_dir),
        )
    })?;
    let dir = root.join(rel);
    std::fs::create_dir_all(&dir).map_err(|e| DataError::io(&dir, e))?;
    let out = Command::new(ffmpeg)
        .args(["-loglevel", "error", "-nostdin", "-y", "-ss"])
        .arg(format!("{:.3}", clip.start_sec))
        .arg("-t")
        .arg(format!("{:.3}", clip.end_sec - clip.start_sec))
        .arg("-i")
        .arg(video)
        .arg("-vf")
        .arg(format!(
            "fps={},scale='if(gt(iw,ih),-2,{short_side})':'if(gt(iw,ih),{short_side},-2)'",
            clip.fps
        ))
        .args(["-q:v", "2"])
        .arg(dir.join("%06d.jpg"))
        .output()
        .map_err(|e| DataError::io(ffmpeg, e))?;
    if !out.status.success() {
        return Err(DataError::field(
            video,
            "<ffmpeg>",
            String::from_utf8_lossy(&out.stderr).trim().to_string(),
        ));
    }
    Ok(())
}

/// The `ffmpeg` program on PATH, or an error saying how to get it.
pub fn find_ffmpeg(path_var: Option<&std::ffi::OsStr>) -> Result<PathBuf> {
    let paths = path_var.map(std::env::split_paths).into_iter().flatten();
    for dir in paths {
        let p = dir.join("ffmpeg");
        if p.is_file() {
            return Ok(p);
        }
    }
    Err(DataError::Dataset {
        path: PathBuf::from("ffmpeg"),
        message: "the ffmpeg command is not installed (Debian: `apt-get install ffmpeg`); it extracts the clip frames".into(),
    })
}
