//! Windows over CALVIN's language-annotated segments, loaded as [`Sample`]s.
//!
//! Only annotated frames are used, as in the paper. Every segment `(start, end)` yields windows
//! starting at `start, start + stride, ..., end`; a window covers `seq_len` input steps, of
//! which those past `end` are right padding (attention mask 0), plus `delta_t` more frames for
//! the video targets, which must lie in the same episode (else their target is masked).

use gr1_preprocess::gripper_one_hot;
use gr1_preprocess::{image::preprocess_u8_hwc, Image};

use crate::augment::{draw_shift, shift, ShiftAugment};
use crate::error::{DataError, Result};
use crate::rng::Rng;
use crate::sample::{RobotData, Sample};
use crate::source::{FrameSource, Step};

/// How windows are cut and pre-processed.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct WindowConfig {
    /// Input steps per window (GR-1: 10).
    pub seq_len: usize,
    /// Frames between an input step and its video target (3 for robot data, 1 for clips).
    pub delta_t: usize,
    /// Step between consecutive window starts within a segment.
    pub stride: usize,
    /// Side of the pre-processed frames (224).
    pub image_size: usize,
    /// Whether to load the gripper camera.
    pub use_gripper: bool,
    /// Random-shift augmentation, if any.
    pub augment: Option<ShiftAugment>,
}

impl WindowConfig {
    /// GR-1 fine-tuning on CALVIN: 10 steps, targets 3 ahead, 224 pixels, both cameras.
    pub fn calvin() -> Self {
        Self {
            seq_len: 10,
            delta_t: 3,
            stride: 1,
            image_size: 224,
            use_gripper: true,
            augment: None,
        }
    }
}

/// A window: segment `segment` of the split, input steps from frame `start`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct WindowRef {
    /// Index into `CalvinSplit::segments`.
    pub segment: usize,
    /// First frame.
    pub start: u64,
}

/// Every window of the annotated segments `segments` (indices into the split's list).
pub fn windows(split: &dyn FrameSource, segments: &[usize], cfg: &WindowConfig) -> Vec<WindowRef> {
    let stride = cfg.stride.max(1) as u64;
    segments
        .iter()
        .flat_map(|&i| {
            let s = &split.segments()[i];
            (s.start..=s.end)
                .step_by(stride as usize)
                .map(move |start| WindowRef { segment: i, start })
        })
        .collect()
}

fn prep(
    img: &Image,
    size: usize,
    pad: usize,
    offset: Option<(usize, usize)>,
) -> candle_core::Result<Vec<f32>> {
    let img = match offset {
        Some(o) => shift(img, pad, o),
        None => img.clone(),
    };
    preprocess_u8_hwc(
        &img.pixels,
        img.height,
        img.width,
        size,
        &candle_core::Device::Cpu,
    )?
    .flatten_all()?
    .to_vec1()
}

/// Frame `index` of `split` pre-processed as windows of `cfg` have it without augmentation:
/// `(static, gripper)` frames `(3, S, S)`, the gripper one when `cfg` uses that camera.
pub fn preprocess_frame(
    split: &dyn FrameSource,
    index: u64,
    cfg: &WindowConfig,
) -> Result<(Vec<f32>, Option<Vec<f32>>)> {
    let raw = split.read_step(index)?;
    let err = |e: candle_core::Error| {
        DataError::field(
            std::path::Path::new(&split.frame_label(index)),
            "<pre-processing>",
            e.to_string(),
        )
    };
    let st = prep(&raw.rgb_static, cfg.image_size, 0, None).map_err(err)?;
    let gr = if cfg.use_gripper {
        let img = gripper_image(split, &raw)?;
        Some(prep(img, cfg.image_size, 0, None).map_err(err)?)
    } else {
        None
    };
    Ok((st, gr))
}

/// The wrist camera of `step`, or an error saying the model needs one.
fn gripper_image<'a>(split: &dyn FrameSource, step: &'a Step) -> Result<&'a Image> {
    step.rgb_gripper.as_ref().ok_or_else(|| {
        DataError::field(
            std::path::Path::new(&split.frame_label(step.index)),
            "<wrist camera>",
            "the model reads a wrist camera (use_hand_rgb) and this source maps none",
        )
    })
}

/// Loads window `w`; `seed` drives the augmentation draw (the same seed, the same shift).
pub fn load_window(
    split: &dyn FrameSource,
    w: WindowRef,
    cfg: &WindowConfig,
    seed: u64,
) -> Result<Sample> {
    let (first, count) = window_frames(split, w, cfg)?;
    build_window(split, w, cfg, seed, split.read_steps(first, count)?)
}

/// The frames window `w` reads: `(first, count)`, within its episode.
pub fn window_frames(
    split: &dyn FrameSource,
    w: WindowRef,
    cfg: &WindowConfig,
) -> Result<(u64, u64)> {
    split
        .segments()
        .get(w.segment)
        .ok_or_else(|| DataError::Dataset {
            path: split.location().to_path_buf(),
            message: format!("no segment {}", w.segment),
        })?;
    let (_, ep_end) = episode_end(split, w)?;
    Ok((
        w.start,
        ((cfg.seq_len + cfg.delta_t) as u64).min(ep_end - w.start + 1),
    ))
}

fn episode_end(split: &dyn FrameSource, w: WindowRef) -> Result<(u64, u64)> {
    split.episode_of(w.start).ok_or_else(|| DataError::Dataset {
        path: split.location().to_path_buf(),
        message: format!(
            "frame {} of segment {} lies in no episode of ep_start_end_ids.npy",
            w.start, w.segment
        ),
    })
}

/// Window `w` made from its decoded `steps` (those [`window_frames`] names).
pub fn build_window(
    split: &dyn FrameSource,
    w: WindowRef,
    cfg: &WindowConfig,
    seed: u64,
    steps: Vec<Step>,
) -> Result<Sample> {
    let seg = split
        .segments()
        .get(w.segment)
        .ok_or_else(|| DataError::Dataset {
            path: split.location().to_path_buf(),
            message: format!("no segment {}", w.segment),
        })?;
    let (l, d, s) = (cfg.seq_len, cfg.delta_t, cfg.image_size);
    let frame = 3 * s * s;
    let mut rng = Rng::for_item(seed, w.start ^ ((w.segment as u64) << 40));
    let aug = cfg.augment.map(|a| {
        (
            a,
            draw_shift(&mut rng, a.pad_static),
            draw_shift(&mut rng, a.pad_gripper),
        )
    });
    let total = l + d;
    let mut static_frames = vec![0f32; total * frame];
    let mut gripper_frames = cfg.use_gripper.then(|| vec![0f32; total * frame]);
    let mut frame_valid = vec![0u8; total];
    let mut attention_mask = vec![0u8; l];
    let (arm_s, arm_a) = split.arm_dims();
    let mut robot = RobotData {
        arm_state: vec![0.0; l * arm_s],
        gripper_state: (0..l).flat_map(|_| gripper_one_hot(-1.0)).collect(),
        arm_action: vec![0.0; l * arm_a],
        gripper_action: vec![0.0; l],
    };
    let map_err = |e: candle_core::Error, f: u64| {
        DataError::field(
            std::path::Path::new(&split.frame_label(f)),
            "<pre-processing>",
            e.to_string(),
        )
    };
    // (static frame, gripper frame) per loaded step.
    type Prepared = (Vec<f32>, Option<Vec<f32>>);
    let prepared: Vec<Prepared> = {
        use rayon::prelude::*;
        steps
            .par_iter()
            .map(|raw| {
                let f = raw.index;
                let st = prep(
                    &raw.rgb_static,
                    s,
                    aug.map_or(0, |a| a.0.pad_static),
                    aug.map(|a| a.1),
                )
                .map_err(|e| map_err(e, f))?;
                let gr = if cfg.use_gripper {
                    Some(
                        prep(
                            gripper_image(split, raw)?,
                            s,
                            aug.map_or(0, |a| a.0.pad_gripper),
                            aug.map(|a| a.2),
                        )
                        .map_err(|e| map_err(e, f))?,
                    )
                } else {
                    None
                };
                Ok((st, gr))
            })
            .collect::<Result<Vec<_>>>()?
    };
    for (t, (raw, (st, gr))) in steps.iter().zip(prepared).enumerate() {
        if raw.arm_state.len() != arm_s || raw.arm_action.len() != arm_a {
            return Err(DataError::field(
                std::path::Path::new(&split.frame_label(raw.index)),
                "<arm>",
                format!(
                    "expected {arm_s} arm state and {arm_a} arm action values, found {} and {}",
                    raw.arm_state.len(),
                    raw.arm_action.len()
                ),
            ));
        }
        static_frames[t * frame..(t + 1) * frame].copy_from_slice(&st);
        if let (Some(dst), Some(gr)) = (gripper_frames.as_mut(), gr) {
            dst[t * frame..(t + 1) * frame].copy_from_slice(&gr);
        }
        frame_valid[t] = 1;
        // Input steps past the segment are padding: invisible to the model (mask 0), with the
        // official padding state; their frames still serve as video targets of earlier steps.
        if t < l && raw.index <= seg.end {
            attention_mask[t] = 1;
            robot.arm_state[t * arm_s..(t + 1) * arm_s].copy_from_slice(&raw.arm_state);
            robot.gripper_state[t * 2..t * 2 + 2]
                .copy_from_slice(&gripper_one_hot(raw.gripper_state));
            robot.arm_action[t * arm_a..(t + 1) * arm_a].copy_from_slice(&raw.arm_action);
            robot.gripper_action[t] = if raw.gripper_action > 0.0 { 1.0 } else { 0.0 };
        }
    }
    let frame_ids = (0..l)
        .map(|t| (frame_valid[t] == 1).then_some(w.start + t as u64))
        .collect();
    Ok(Sample {
        instruction: seg.instruction.clone(),
        task: Some(seg.task.clone()),
        seq_len: l,
        delta_t: d,
        image_size: s,
        static_frames,
        gripper_frames,
        attention_mask,
        frame_valid,
        robot: Some(robot),
        origin: format!("{}#{}", split.location().display(), w.start),
        frame_ids,
    })
}

/// The windows of a robot data source as a [`crate::loader::SampleSource`] for training.
pub struct WindowSource {
    /// Where the frames come from.
    pub source: Box<dyn FrameSource>,
    /// The windows, in order.
    pub windows: Vec<WindowRef>,
    /// How they are cut and pre-processed.
    pub cfg: WindowConfig,
}

impl crate::loader::SampleSource for WindowSource {
    fn len(&self) -> usize {
        self.windows.len()
    }
    fn load(&self, i: usize, seed: u64) -> Result<Sample> {
        load_window(self.source.as_ref(), self.windows[i], &self.cfg, seed)
    }
    /// The batch's frames are read together ([`FrameSource::read_windows`]), then each window
    /// is made in parallel.
    fn load_batch(&self, items: &[(usize, u64)]) -> Vec<Result<Sample>> {
        use rayon::prelude::*;
        let src = self.source.as_ref();
        let ranges: Vec<Result<(u64, u64)>> = items
            .iter()
            .map(|&(i, _)| window_frames(src, self.windows[i], &self.cfg))
            .collect();
        let ok: Vec<(u64, u64)> = ranges
            .iter()
            .filter_map(|r| r.as_ref().ok().copied())
            .collect();
        let mut read = src.read_windows(&ok).into_iter();
        let steps: Vec<Result<Vec<Step>>> = ranges
            .into_iter()
            .map(|r| r.and_then(|_| read.next().expect("one result per range")))
            .collect();
        items
            .par_iter()
            .zip(steps)
            .map(|(&(i, seed), steps)| build_window(src, self.windows[i], &self.cfg, seed, steps?))
            .collect()
    }
}
