//! Timing workloads of the full model on synthetic inputs, for `gr1 bench`.
//!
//! The figures mirror how the official evaluation step spends its time (batch 1, `seq_len`
//! timesteps, both cameras): the frozen encoders over all images of the window, the trainable
//! part given encoder features, and the whole step with everything re-encoded, as
//! bytedance/GR-1's `calvin_evaluation.py` does at every control step.

use std::time::Instant;

use candle_core::{DType, Device, Tensor};

use crate::gr1::{Camera, Gr1, Gr1Inputs, RobotState, TokenInputs};
use crate::{Kernels, TrainingTargets};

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

/// [`time`] on `dev`, waiting for the device after each run (CUDA runs asynchronously).
pub fn time_on(
    dev: &Device,
    name: &str,
    repeats: usize,
    mut f: impl FnMut() -> candle_core::Result<()>,
) -> candle_core::Result<Timing> {
    time(name, repeats, || {
        f()?;
        dev.synchronize()
    })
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
    push(time_on(
        &dev,
        "CLIP text encoder, 1 instruction",
        repeats,
        || model.encoders.encode_language(&inputs.language).map(drop),
    )?);
    push(time_on(
        &dev,
        &format!("MAE encoder, {l} frames"),
        repeats,
        || model.encoders.encode_images(&frames).map(drop),
    )?);
    push(time_on(
        &dev,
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
    push(time_on(
        &dev,
        &format!("perceiver resampler, 2 x {l} frames"),
        repeats,
        || {
            model.core.resample(&feats)?;
            model.core.resample(&hand_feats)?;
            Ok(())
        },
    )?);
    push(time_on(
        &dev,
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
                .forward_tokens(&tokens, &layout, None, None)
                .map(drop)
        },
    )?);
    push(time_on(
        &dev,
        "(c) whole evaluation step, everything re-encoded",
        repeats,
        || model.forward(&inputs, &layout, None, None).map(drop),
    )?);
    Ok(out)
}

/// One kernel timed with candle's kernels and with gr1's, interleaved.
#[derive(Debug, Clone)]
pub struct KernelTiming {
    /// What was timed.
    pub name: String,
    /// Median with candle's kernels, ms.
    pub candle_ms: f64,
    /// Median with gr1's kernels, ms.
    pub gr1_ms: f64,
}

/// Times `f` under both kernel sets (`f` takes the set to run with), alternating so that machine
/// noise hits both alike.
pub fn time_both(
    name: &str,
    repeats: usize,
    f: impl Fn(Kernels) -> candle_core::Result<()>,
) -> candle_core::Result<KernelTiming> {
    let (mut a, mut b) = (Vec::new(), Vec::new());
    for k in [Kernels::CANDLE, Kernels::FAST] {
        f(k)?; // warm-up
    }
    for _ in 0..repeats.max(1) {
        for (k, out) in [(Kernels::CANDLE, &mut a), (Kernels::FAST, &mut b)] {
            let t = Instant::now();
            f(k)?;
            out.push(t.elapsed().as_secs_f64() * 1e3);
        }
    }
    Ok(KernelTiming {
        name: name.to_string(),
        candle_ms: median(&a),
        gr1_ms: median(&b),
    })
}

/// The kernels of the CPU-speed table on GR-1's shapes (f32 unless named), plus the whole MAE
/// ViT-B/16 encoder over 10 frames (zero weights, random images).
pub fn kernel_workloads(
    repeats: usize,
    mut report: impl FnMut(&KernelTiming),
) -> candle_core::Result<Vec<KernelTiming>> {
    use gr1_transformer::attention::{multi_head_attention, ScoreMask};
    use gr1_transformer::norm::softmax_last_dim;
    use gr1_transformer::{Activation, LayerNorm, Linear};
    let dev = Device::Cpu;
    let r = |shape: &[usize]| Tensor::randn(0f32, 1.0, shape, &dev);
    let mut out = Vec::new();
    let mut push = |t: KernelTiming| {
        report(&t);
        out.push(t);
    };
    let a = r(&[2048, 2048])?;
    push(time_both("f32 matmul 2048^3", repeats, |_| {
        a.matmul(&a).map(drop)
    })?);
    let x = r(&[1970, 768])?;
    for (name, n_out) in [
        ("linear 1970x768 -> 2304 (qkv)", 2304),
        ("linear 1970x768 -> 3072 (fc1)", 3072),
    ] {
        let (w, b) = (r(&[n_out, 768])?, r(&[n_out])?);
        let lin = |k| Linear::from_tensors(w.clone(), Some(b.clone()), k);
        let both = [lin(Kernels::CANDLE), lin(Kernels::FAST)];
        push(time_both(name, repeats, |k| {
            candle_core::Module::forward(&both[(k == Kernels::FAST) as usize], &x).map(drop)
        })?);
    }
    let x3 = r(&[1970, 3072])?;
    let (w, b) = (r(&[768, 3072])?, r(&[768])?);
    let fc2 = [Kernels::CANDLE, Kernels::FAST]
        .map(|k| Linear::from_tensors(w.clone(), Some(b.clone()), k));
    push(time_both("linear 1970x3072 -> 768 (fc2)", repeats, |k| {
        candle_core::Module::forward(&fc2[(k == Kernels::FAST) as usize], &x3).map(drop)
    })?);
    let qkv = r(&[10, 197, 3 * 768])?;
    let (q, k, v) = (
        qkv.narrow(2, 0, 768)?,
        qkv.narrow(2, 768, 768)?,
        qkv.narrow(2, 1536, 768)?,
    );
    push(time_both(
        "attention (10, 12, 197, 64), softmax(q k^T) v",
        repeats,
        |kernels| {
            let mask = ScoreMask::default();
            multi_head_attention(&q, &k, &v, 12, 0.125, mask, None, kernels).map(drop)
        },
    )?);
    let scores = r(&[10, 12, 197, 197])?;
    push(time_both(
        "softmax over the last dim (10, 12, 197, 197)",
        repeats,
        |k| softmax_last_dim(&scores, k).map(drop),
    )?);
    let (w, b) = (r(&[768])?, r(&[768])?);
    let ln = [Kernels::CANDLE, Kernels::FAST]
        .map(|k| LayerNorm::from_tensors(w.clone(), b.clone(), 1e-6, k));
    push(time_both("LayerNorm (1970 x 768)", repeats, |k| {
        candle_core::Module::forward(&ln[(k == Kernels::FAST) as usize], &x).map(drop)
    })?);
    push(time_both("GELU (erf), 1970 x 3072", repeats, |k| {
        Activation::Gelu.apply(&x3, k).map(drop)
    })?);
    let ab = a.to_dtype(DType::BF16)?;
    push(time_both(
        "bf16 matmul 2048^3 (candle: widened to f32)",
        repeats,
        |_| ab.matmul(&ab).map(drop),
    )?);
    let cfg = crate::Gr1Config::gr1_calvin();
    let zeros = crate::WeightStore::zeros();
    let (vb, _) = zeros.builder(DType::F32, &dev, None);
    let mae = [Kernels::CANDLE, Kernels::FAST]
        .map(|k| gr1_encoders::MaeImageEncoder::new(&cfg.mae, k, vb.pp("model_mae")));
    let [candle_mae, fast_mae] = mae;
    let mae = [candle_mae?, fast_mae?];
    let images = r(&[10, 3, 224, 224])?;
    push(time_both(
        "whole MAE ViT-B/16 encoder, 10 images",
        repeats,
        |k| {
            mae[(k == Kernels::FAST) as usize]
                .forward(&images)
                .map(drop)
        },
    )?);
    Ok(out)
}
