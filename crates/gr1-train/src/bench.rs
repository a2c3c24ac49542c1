//! The training-step benchmark: forward + backward + AdamW of a fresh model on a synthetic
//! fine-tuning batch (both cameras, every loss), timed per part, with the process's peak
//! resident memory.

use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use gr1_data::Batch;
use gr1_model::{Gr1Config, Kernels};

use crate::config::TrainConfig;
use crate::error::Result;
use crate::trainer::Trainer;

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
        frame_ids: vec![vec![None; l]; b],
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
    /// Floating-point operations of the matrix products gr1's kernels ran in each timed
    /// forward + backward pass ([`gr1_kernels::flops`]); empty where none were
    /// counted (candle's own kernels).
    pub product_flops: Vec<u64>,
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

    /// The median of the timed passes' product counts, GFLOP, where any were counted.
    pub fn product_gflop(&self) -> Option<f64> {
        let v: Vec<f64> = self.product_flops.iter().map(|&f| f as f64 / 1e9).collect();
        (!v.is_empty()).then(|| gr1_model::bench::median(&v))
    }
}

/// The process's peak resident set size (Linux `VmHWM`).
pub fn peak_rss_bytes() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

/// Writes a feature cache of `batch`'s input frames (ids `0..b*l`, sample-major) into `dir`
/// with `trainer`'s encoders, points the batch at it and the trainer to it.
/// Off the CPU the cache is loaded into the device's memory ([`FeatureCache::load_on`]).
fn cache_batch(
    trainer: &mut Trainer,
    batch: &mut Batch,
    dir: &std::path::Path,
    device: &Device,
) -> Result<()> {
    use crate::feature_cache::{encoder_fingerprint, write_extra, write_shard, CacheManifest};
    let (b, l, _, s, _) = batch.rgb.dims5()?;
    let ids: Vec<u64> = (0..(b * l) as u64).collect();
    let px = |t: &Tensor| t.flatten_all()?.to_vec1::<f32>();
    let hand = batch.hand_rgb.as_ref().map(px).transpose()?;
    std::fs::create_dir_all(dir)
        .map_err(|e| crate::error::TrainError::Checkpoint(e.to_string()))?;
    let shard = "frames-00000.safetensors".to_string();
    write_shard(
        &dir.join(&shard),
        &ids,
        px(&batch.rgb)?,
        hand.clone(),
        &trainer.model,
        s,
    )?;
    write_extra(dir, &trainer.model, s, &batch.instructions[..1])?;
    let manifest = CacheManifest {
        format: crate::feature_cache::FORMAT.into(),
        data: dir.to_path_buf(),
        frames: ids.len() as u64,
        image_size: s,
        hand: hand.is_some(),
        encoders: encoder_fingerprint(&trainer.frozen_tensors())?,
        shard_crc32: vec![crate::feature_cache::file_crc(&dir.join(&shard))?],
        extra_crc32: crate::feature_cache::file_crc(&dir.join("extra.safetensors"))?,
        shards: vec![shard],
        instructions: batch.instructions[..1].to_vec(),
        mapping: None,
    };
    manifest.write(dir)?;
    let cache = crate::feature_cache::FeatureCache::open_on(dir, device)?;
    trainer.use_feature_cache(std::sync::Arc::new(cache))?;
    batch.frame_ids = ids
        .chunks(l)
        .map(|c| c.iter().map(|&f| Some(f)).collect())
        .collect();
    Ok(())
}

/// Times `repeats` training steps (after one warm-up step) of a fresh `model` at `batch_size`
/// with the kernels `k`, encoders frozen (the paper's fine-tuning).
pub fn time_training(
    model: &Gr1Config,
    batch_size: usize,
    repeats: usize,
    k: Kernels,
) -> Result<TrainTiming> {
    time_training_with(model, batch_size, repeats, k, None, &Device::Cpu)
}

/// As [`time_training`] on `device` (the trainer is built on the CPU and moved; on CUDA each
/// part is timed to the device's synchronisation). With `cache_dir`, the encoders' outputs are
/// first written to a feature cache there and every step reads them from it (memory-mapped)
/// instead of running CLIP/MAE.
pub fn time_training_with(
    model: &Gr1Config,
    batch_size: usize,
    repeats: usize,
    k: Kernels,
    cache_dir: Option<&std::path::Path>,
    device: &Device,
) -> Result<TrainTiming> {
    let cfg = TrainConfig {
        batch_size,
        augment: false,
        kernels: k,
        ..TrainConfig::finetune()
    };
    let mut trainer = Trainer::fresh(model, cfg, gr1_encoders::ClipTokenizer::embedded())?;
    trainer.state.steps_per_epoch = 1000;
    let mut batch = synthetic_batch(model, batch_size)?;
    if let Some(dir) = cache_dir {
        cache_batch(&mut trainer, &mut batch, dir, device)?;
    }
    let mut trainer = trainer.to_device(device)?;
    let mut timing = TrainTiming {
        batch_size,
        forward_backward_ms: Vec::new(),
        optimizer_ms: Vec::new(),
        peak_rss_bytes: None,
        product_flops: Vec::new(),
    };
    for i in 0..=repeats {
        let flops = gr1_kernels::flops::product_flops();
        let t = Instant::now();
        let (acc, loss) = trainer.accumulate(&[(batch.clone(), "synthetic".into())])?;
        device.synchronize()?;
        let fb = t.elapsed().as_secs_f64() * 1e3;
        let flops = gr1_kernels::flops::product_flops() - flops;
        let t = Instant::now();
        trainer.apply(acc, loss, batch_size)?;
        device.synchronize()?;
        let opt = t.elapsed().as_secs_f64() * 1e3;
        if i > 0 {
            timing.forward_backward_ms.push(fb);
            timing.optimizer_ms.push(opt);
            if flops > 0 {
                timing.product_flops.push(flops);
            }
        }
    }
    timing.peak_rss_bytes = peak_rss_bytes();
    Ok(timing)
}
