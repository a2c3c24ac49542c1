//! Timing workloads of the full model on synthetic inputs, for `gr1 bench`.
//!
//! The figures mirror how the official evaluation step spends its time (batch 1, `seq_len`
//! timesteps, both cameras): the frozen encoders over all images of the window, the trainable
//! part given encoder features, and the whole step with everything re-encoded, as
//! bytedance/GR-1's `calvin_evaluation.py` does at every control step.

use std::time::Instant;

use candle_core::{DType, Device, Tensor};

use crate::gr1::{Camera, Gr1, Gr1Inputs, RobotState, TokenInputs};
use crate::TrainingTargets;

/// The samples of one workload.
#[derive(Debug, Clone)]
pub struct Timing {
    /// What was timed.
    pub name: String,
    /// Wall time of each repeat, milliseconds.
    pub samples_ms: Vec<f64>,
}

impl Timing {
    /// Median of the samples.
    pub fn median_ms(&self) -> f64 {
        median(&self.samples_ms)
    }
}

/// Median of `xs` (mean of the two middle values for an even count).
pub fn median(xs: &[f64]) -> f64 {
    let mut v = xs.to_vec();
    v.sort_by(|a, b| a.partial_cmp(b).expect("no NaN timings"));
    match v.len() {
        0 => f64::NAN,
        n if n % 2 == 1 => v[n / 2],
        n => 0.5 * (v[n / 2 - 1] + v[n / 2]),
    }
}

/// Runs `f` once to warm up, then `repeats` times, and records each wall time.
pub fn time(
    name: &str,
    repeats: usize,
    mut f: impl FnMut() -> candle_core::Result<()>,
) -> candle_core::Result<Timing> {
    f()?;
    let mut samples_ms = Vec::with_capacity(repeats);
    for _ in 0..repeats {
        let start = Instant::now();
        f()?;
        samples_ms.push(start.elapsed().as_secs_f64() * 1e3);
    }
    Ok(Timing {
        name: name.to_string(),
        samples_ms,
    })
}

/// A batch-1 window of random observations for `model`, every timestep real.
pub fn synthetic_inputs(model: &Gr1, dev: &Device) -> candle_core::Result<Gr1Inputs> {
    let cfg = model.config();
    let (l, s) = (cfg.seq_len, cfg.mae.img_size);
    let mut ids = vec![0u32; cfg.clip.context_length];
    ids[..6].copy_from_slice(&[49406, 1249, 518, 6616, 15020, 49407]); // "open the drawer ..."
    Ok(Gr1Inputs {
        rgb: Tensor::randn(0f32, 1.0, (1, l, 3, s, s), dev)?,
        hand_rgb: Some(Tensor::randn(0f32, 1.0, (1, l, 3, s, s), dev)?),
        state: Some(RobotState {
            arm: Tensor::randn(0f32, 1.0, (1, l, cfg.state.arm_dim), dev)?,
            gripper: Tensor::ones((1, l, cfg.state.gripper_dim), DType::F32, dev)?,
        }),
        language: Tensor::from_vec(ids, (1, cfg.clip.context_length), dev)?,
        attention_mask: Tensor::ones((1, l), DType::U8, dev)?,
    })
}

/// The model-level workloads: CLIP text, MAE over `seq_len` frames, the resampler over both
/// cameras, (a) all frozen encoders of a step, (b) trunk + heads from encoder features, (c) the
/// whole official evaluation step. `report` sees each timing as soon as it is measured.
pub fn model_workloads(
    model: &Gr1,
    repeats: usize,
    mut report: impl FnMut(&Timing),
) -> candle_core::Result<Vec<Timing>> {
    let dev = model.core.transformer.wte().device().clone();
    let inputs = synthetic_inputs(model, &dev)?;
    let cfg = model.config();
    let (l, s) = (cfg.seq_len, cfg.mae.img_size);
    let frames = inputs.rgb.reshape((l, 3, s, s))?;
    let hand = inputs
        .hand_rgb
        .as_ref()
        .expect("synthetic inputs have a hand camera")
        .reshape((l, 3, s, s))?;
    let layout = cfg.layout(TrainingTargets::ACT_ONLY);
    let mut out = Vec::new();
    let mut push = |t: Timing| {
        report(&t);
        out.push(t);
    };
    push(time("CLIP text encoder, 1 instruction", repeats, || {
        model.encoders.encode_language(&inputs.language).map(drop)
    })?);
    push(time(&format!("MAE encoder, {l} frames"), repeats, || {
        model.encoders.encode_images(&frames).map(drop)
    })?);
    push(time(
        &format!("(a) frozen encoders: text + {} images", 2 * l),
        repeats,
        || {
            model.encoders.encode_language(&inputs.language)?;
            model.encoders.encode_images(&frames)?;
            model.encoders.encode_images(&hand)?;
            Ok(())
        },
    )?);
    let lang_feat = model.encoders.encode_language(&inputs.language)?;
    let feats = model.encoders.encode_images(&frames)?;
    let hand_feats = model.encoders.encode_images(&hand)?;
    push(time(
        &format!("perceiver resampler, 2 x {l} frames"),
        repeats,
        || {
            model.core.resample(&feats)?;
            model.core.resample(&hand_feats)?;
            Ok(())
        },
    )?);
    push(time(
        "(b) trunk + heads from encoder features",
        repeats,
        || {
            let language = model.core.embed_language(&lang_feat)?;
            let state = model
                .core
                .embed_state(inputs.state.as_ref().expect("state"))?;
            let frames = model
                .core
                .embed_frames(Camera::Static, &feats)?
                .unflatten(1, l)?;
            let hand_frames = model
                .core
                .embed_frames(Camera::Hand, &hand_feats)?
                .unflatten(1, l)?;
            let tokens = TokenInputs {
                language: &language,
                state: Some(&state),
                frames: &frames,
                hand_frames: Some(&hand_frames),
                attention_mask: &inputs.attention_mask,
            };
            model
                .core
                .forward_tokens(&tokens, &layout, false, None)
                .map(drop)
        },
    )?);
    push(time(
        "(c) whole evaluation step, everything re-encoded",
        repeats,
        || model.forward(&inputs, &layout, false, None).map(drop),
    )?);
    Ok(out)
}
