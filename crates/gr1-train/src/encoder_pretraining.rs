//! Pre-training GR-1's image encoder on its own, as MAE (He et al. 2022) pre-trained the ViT
//! that GR-1 loads frozen: 75% of each image's patches are masked at random, the encoder sees
//! the rest ([`MaeImageEncoder::forward_visible`]), a light decoder
//! ([`gr1_heads::mae_decoder::MaeDecoder`]) reconstructs the masked patches' normalised pixels,
//! and only the encoder is kept. Where no MAE weights can be loaded (the demo's small encoder),
//! this stage gives every later stage, and every arm of an ablation, the same frozen encoder.
//!
//! ```
//! use candle_core::{Device, Tensor};
//! use gr1_encoders::MaeConfig;
//! use gr1_train::encoder_pretraining::{pretrain_image_encoder, MaeTraining};
//!
//! let mae = MaeConfig { img_size: 16, patch_size: 8, embed_dim: 16, depth: 1, num_heads: 2,
//!                       ..MaeConfig::vit_base_patch16() };
//! let frames = Tensor::zeros((4, 3, 16, 16), candle_core::DType::U8, &Device::Cpu).unwrap();
//! let cfg = MaeTraining { steps: 2, batch_size: 2, ..MaeTraining::default() };
//! let (tensors, report) = pretrain_image_encoder(&mae, &frames, &cfg, |_, _| {}).unwrap();
//! assert!(tensors.contains_key("model_mae.pos_embed"));
//! assert_eq!(report.steps, 2);
//! ```

use std::collections::BTreeMap;
use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;
use gr1_data::rng::Rng;
use gr1_encoders::{MaeConfig, MaeImageEncoder};
use gr1_heads::mae_decoder::{masked_patch_loss, MaeDecoder, MaeDecoderConfig};
use gr1_model::weights::WeightStore;
use gr1_transformer::Kernels;
use serde::{Deserialize, Serialize};

use crate::error::{Result, TrainError};
use crate::optim::AdamW;
use crate::schedule::lr_at;

/// The encoder stage's recipe (MAE's, scaled to a small encoder).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MaeTraining {
    /// Optimiser steps.
    pub steps: u64,
    /// Images per step.
    pub batch_size: usize,
    /// Peak learning rate (linear warm-up over 5% of the steps, then cosine to a tenth).
    pub lr: f64,
    /// Share of each image's patches masked (MAE: 0.75).
    pub mask_ratio: f64,
    /// AdamW weight decay (MAE: 0.05, betas 0.9 and 0.95).
    pub weight_decay: f64,
    /// Decoder width.
    pub decoder_dim: usize,
    /// Decoder blocks.
    pub decoder_depth: usize,
    /// Decoder attention heads.
    pub decoder_heads: usize,
    /// Seed of the initialisation, the batches and the masks.
    pub seed: u64,
}

impl Default for MaeTraining {
    fn default() -> Self {
        Self {
            steps: 1000,
            batch_size: 64,
            lr: 1e-3,
            mask_ratio: 0.75,
            weight_decay: 0.05,
            decoder_dim: 64,
            decoder_depth: 1,
            decoder_heads: 4,
            seed: 0,
        }
    }
}

/// What the stage did.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MaeReport {
    /// Steps taken.
    pub steps: u64,
    /// Mean reconstruction loss of the first 10 steps.
    pub first_loss: f64,
    /// Mean reconstruction loss of the last 10 steps.
    pub last_loss: f64,
    /// Wall time.
    pub seconds: f64,
}

/// MAE's `random_masking` for `n` images of `patches` patches, keeping `keep` of each:
/// `(keep indices (n, keep), restore (n, patches), mask (n, patches))` — the kept patches in
/// shuffled order (u32), each patch's position in that order (u32), and 1.0 where a patch is
/// masked.
pub fn random_masking(
    n: usize,
    patches: usize,
    keep: usize,
    rng: &mut Rng,
    dev: &Device,
) -> Result<(Tensor, Tensor, Tensor)> {
    let (mut kept, mut restore, mut mask) = (Vec::new(), Vec::new(), Vec::new());
    for _ in 0..n {
        let mut order: Vec<u32> = (0..patches as u32).collect();
        rng.shuffle(&mut order);
        let mut position = vec![0u32; patches];
        for (pos, &p) in order.iter().enumerate() {
            position[p as usize] = pos as u32;
        }
        kept.extend_from_slice(&order[..keep]);
        mask.extend(position.iter().map(|&pos| f32::from(pos as usize >= keep)));
        restore.extend(position);
    }
    Ok((
        Tensor::from_vec(kept, (n, keep), dev)?,
        Tensor::from_vec(restore, (n, patches), dev)?,
        Tensor::from_vec(mask, (n, patches), dev)?,
    ))
}

/// Trains a fresh encoder of `mae`'s shape on `frames` (uint8 `(N, 3, img_size, img_size)`)
/// and returns its tensors under GR-1's names (`model_mae.*`) with what the stage did;
/// `progress` hears `(step, loss)` after every step. The same frames, configuration and seed
/// give the same tensors.
pub fn pretrain_image_encoder(
    mae: &MaeConfig,
    frames: &Tensor,
    cfg: &MaeTraining,
    mut progress: impl FnMut(u64, f64),
) -> Result<(BTreeMap<String, Tensor>, MaeReport)> {
    let (count, c, h, w) = frames.dims4()?;
    if frames.dtype() != DType::U8 || c != mae.in_chans || h != mae.img_size || w != mae.img_size {
        return Err(TrainError::Config(format!(
            "encoder pre-training: frames {:?} {:?}, expected uint8 (n, {}, {s}, {s})",
            frames.dims(),
            frames.dtype(),
            mae.in_chans,
            s = mae.img_size
        )));
    }
    if count == 0 || cfg.batch_size == 0 || !(0.0..1.0).contains(&cfg.mask_ratio) {
        return Err(TrainError::Config(format!(
            "encoder pre-training: {count} frames, batch {}, mask ratio {} (expected frames, a \
             batch and a ratio in [0, 1))",
            cfg.batch_size, cfg.mask_ratio
        )));
    }
    let dev = Device::Cpu;
    let k = Kernels::FAST;
    let varmap = VarMap::new();
    let store = WeightStore::seeded(cfg.seed);
    let (vb, _) = store.builder_with(DType::F32, &dev, Some(&varmap), Some(|_| true));
    let encoder = MaeImageEncoder::new(mae, k, vb.pp("model_mae"))?;
    let dec_cfg = MaeDecoderConfig {
        encoder_dim: mae.embed_dim,
        dim: cfg.decoder_dim,
        depth: cfg.decoder_depth,
        num_heads: cfg.decoder_heads,
        grid: mae.grid(),
        patch_size: mae.patch_size,
        channels: mae.in_chans,
    };
    let decoder = MaeDecoder::new(&dec_cfg, k, vb.pp("mae_decoder"))?;
    let vars = crate::trainer::vars_by_name(&varmap);
    // MAE starts (and keeps) its position embeddings at the 2-D sin-cos table; here they start
    // there and are trained, as GR-1's checkpoint stores them as weights.
    if let Some(pos) = vars.get("model_mae.pos_embed") {
        let zero = Tensor::zeros((1, 1, mae.embed_dim), DType::F32, &dev)?;
        let table = gr1_heads::sincos::sincos_2d(mae.embed_dim, mae.grid(), &dev)?;
        pos.set(&Tensor::cat(&[&zero, &table], 1)?)?;
    }
    let mut opt = AdamW::new(vars.clone(), (0.9, 0.95), 1e-8, cfg.weight_decay)?;
    let patches = mae.num_patches();
    let keep = ((patches as f64 * (1.0 - cfg.mask_ratio)).round() as usize).clamp(1, patches);
    let mut rng = Rng::new(cfg.seed ^ 0x3ae_5eed);
    let warmup = (cfg.steps / 20).max(1);
    let t0 = Instant::now();
    let mut losses = Vec::new();
    for step in 0..cfg.steps {
        let picks: Vec<u32> = (0..cfg.batch_size)
            .map(|_| rng.below(count as u64) as u32)
            .collect();
        let batch = frames.index_select(&Tensor::new(picks.as_slice(), &dev)?, 0)?;
        let images = gr1_preprocess::image::normalize_u8_images(&batch)?;
        let (kept, restore, mask) = random_masking(cfg.batch_size, patches, keep, &mut rng, &dev)?;
        let encoded = encoder.forward_visible(&images, &kept)?;
        let pred = decoder.forward(&encoded, &restore)?;
        let target = gr1_heads::targets::pixel_targets(&images, mae.patch_size, true, k)?;
        let loss = masked_patch_loss(&pred, &target, &mask)?;
        let grads = loss.backward()?;
        let grads: BTreeMap<String, Tensor> = vars
            .iter()
            .filter_map(|(name, v)| grads.get(v.as_tensor()).map(|g| (name.clone(), g.clone())))
            .collect();
        let lr = lr_at(step, cfg.steps, warmup, cfg.lr, cfg.lr / 10.0);
        opt.step(&grads, lr)?;
        let value = loss.to_scalar::<f32>()? as f64;
        losses.push(value);
        progress(step + 1, value);
    }
    let mean = |s: &[f64]| s.iter().sum::<f64>() / s.len().max(1) as f64;
    let n = losses.len().min(10);
    let report = MaeReport {
        steps: cfg.steps,
        first_loss: mean(&losses[..n]),
        last_loss: mean(&losses[losses.len() - n..]),
        seconds: t0.elapsed().as_secs_f64(),
    };
    let tensors = vars
        .into_iter()
        .filter(|(name, _)| name.starts_with("model_mae."))
        .map(|(name, v)| (name, v.as_tensor().detach()))
        .collect();
    Ok((tensors, report))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn masks_keep_the_asked_share_and_restore_inverts_the_shuffle() -> Result<()> {
        let dev = Device::Cpu;
        let (kept, restore, mask) = random_masking(3, 36, 9, &mut Rng::new(4), &dev)?;
        let (kept, restore, mask) = (
            kept.to_vec2::<u32>()?,
            restore.to_vec2::<u32>()?,
            mask.to_vec2::<f32>()?,
        );
        for i in 0..3 {
            assert_eq!(mask[i].iter().filter(|&&m| m == 0.0).count(), 9);
            for (pos, &p) in kept[i].iter().enumerate() {
                assert_eq!(restore[i][p as usize], pos as u32);
                assert_eq!(mask[i][p as usize], 0.0);
            }
        }
        assert_ne!(kept[0], kept[1], "each image has its own mask");
        Ok(())
    }

    #[test]
    fn the_encoder_learns_to_reconstruct_and_is_reproducible() -> Result<()> {
        // Images of two halves in random colours: a masked patch is predictable from the
        // visible ones.
        let mut rng = Rng::new(1);
        let mut pixels = Vec::new();
        for _ in 0..32 {
            let cols: Vec<u8> = (0..6).map(|_| rng.below(256) as u8).collect();
            for ch in 0..3 {
                for y in 0..16 {
                    for _x in 0..16 {
                        pixels.push(cols[ch + 3 * usize::from(y >= 8)]);
                    }
                }
            }
        }
        let frames = Tensor::from_vec(pixels, (32, 3, 16, 16), &Device::Cpu)?;
        let mae = MaeConfig {
            img_size: 16,
            patch_size: 4,
            embed_dim: 32,
            depth: 1,
            num_heads: 2,
            ..MaeConfig::vit_base_patch16()
        };
        let cfg = MaeTraining {
            steps: 150,
            batch_size: 16,
            decoder_dim: 32,
            decoder_heads: 2,
            ..MaeTraining::default()
        };
        let (a, report) = pretrain_image_encoder(&mae, &frames, &cfg, |_, _| {})?;
        assert!(report.last_loss < 0.5 * report.first_loss, "{report:?}");
        let (b, _) = pretrain_image_encoder(&mae, &frames, &cfg, |_, _| {})?;
        for (name, t) in &a {
            let d = (t - &b[name])?.abs()?.max_all()?.to_scalar::<f32>()?;
            assert_eq!(d, 0.0, "{name}");
        }
        // What it returns loads as GR-1's image encoder.
        let store = WeightStore::from_tensors("stage", a.into_iter().collect());
        let (vb, _) = store.builder(DType::F32, &Device::Cpu, None);
        MaeImageEncoder::new(&mae, Kernels::FAST, vb.pp("model_mae"))?;
        // Bad frames are refused.
        let wrong = Tensor::zeros((2, 3, 8, 8), DType::U8, &Device::Cpu)?;
        assert!(pretrain_image_encoder(&mae, &wrong, &cfg, |_, _| {}).is_err());
        Ok(())
    }
}
