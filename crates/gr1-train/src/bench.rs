//! The training-step benchmark: forward + backward + AdamW of a fresh model on a synthetic
//! fine-tuning batch (both cameras, every loss), timed per part, with the process's peak
//! resident memory.

use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use gr1_data::Batch;
use gr1_model::Gr1Config;

use crate::config::TrainConfig;
use crate::trainer::{Result, Trainer};

/// A fine-tuning batch of `b` samples with random frames and actions, shaped for `cfg`.
pub fn synthetic_batch(cfg: &Gr1Config, b: usize) -> Result<Batch> {
    let (l, s) = (cfg.seq_len, cfg.mae.img_size);
    let dev = Device::Cpu;
    let img = || Tensor::randn(0f32, 1.0, (b, l, 3, s, s), &dev);
    Ok(Batch {
        instructions: vec!["open the drawer".to_string(); b],
        rgb: img()?,
        hand_rgb: Some(img()?),
        future_rgb: img()?,
        future_hand_rgb: Some(img()?),
        attention_mask: Tensor::ones((b, l), DType::U8, &dev)?,
        target_mask: Tensor::ones((b, l), DType::U8, &dev)?,
        arm_state: Some(Tensor::randn(0f32, 0.3, (b, l, 6), &dev)?),
        gripper_state: Some(Tensor::ones((b, l, 2), DType::F32, &dev)?.affine(0.5, 0.0)?),
        arm_action: Some(Tensor::randn(0f32, 0.5, (b, l, 6), &dev)?),
        gripper_action: Some(Tensor::ones((b, l), DType::F32, &dev)?),
    })
}

/// Timings of training steps at one batch size.
#[derive(Debug, Clone)]
pub struct TrainTiming {
    /// Samples per step.
    pub batch_size: usize,
    /// Forward + backward per timed step, ms.
    pub forward_backward_ms: Vec<f64>,
    /// Gradient norm, clipping and AdamW per timed step, ms.
    pub optimizer_ms: Vec<f64>,
    /// Peak resident memory of the process so far (VmHWM), bytes, where the OS reports it.
    pub peak_rss_bytes: Option<u64>,
}

impl TrainTiming {
    /// Median whole-step time, ms.
    pub fn step_ms(&self) -> f64 {
        let v: Vec<f64> = self
            .forward_backward_ms
            .iter()
            .zip(&self.optimizer_ms)
            .map(|(a, b)| a + b)
            .collect();
        gr1_model::bench::median(&v)
    }

    /// Samples per second at the median step time.
    pub fn samples_per_s(&self) -> f64 {
        self.batch_size as f64 / (self.step_ms() / 1e3)
    }
}

/// The process's peak resident set size (Linux `VmHWM`).
pub fn peak_rss_bytes() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

/// Times `repeats` training steps (after one warm-up step) of a fresh `model` at `batch_size`,
/// encoders frozen (the paper's fine-tuning).
pub fn time_training(model: &Gr1Config, batch_size: usize, repeats: usize) -> Result<TrainTiming> {
    let cfg = TrainConfig {
        batch_size,
        augment: false,
        ..TrainConfig::finetune()
    };
    let mut trainer = Trainer::fresh(model, cfg, gr1_encoders::ClipTokenizer::embedded())?;
    trainer.state.steps_per_epoch = 1000;
    let batch = synthetic_batch(model, batch_size)?;
    let mut timing = TrainTiming {
        batch_size,
        forward_backward_ms: Vec::new(),
        optimizer_ms: Vec::new(),
        peak_rss_bytes: None,
    };
    for i in 0..=repeats {
        let t = Instant::now();
        let (acc, loss) = trainer.accumulate(&[(batch.clone(), "synthetic".into())])?;
        let fb = t.elapsed().as_secs_f64() * 1e3;
        let t = Instant::now();
        trainer.apply(acc, loss, batch_size)?;
        let opt = t.elapsed().as_secs_f64() * 1e3;
        if i > 0 {
            timing.forward_backward_ms.push(fb);
            timing.optimizer_ms.push(opt);
        }
    }
    timing.peak_rss_bytes = peak_rss_bytes();
    Ok(timing)
}
