//! GR-1's training loss (paper section 3.3): L = w_arm L_arm + w_gripper L_gripper +
//! w_video (L_video static + L_video hand), each averaged over the valid timesteps only.
//!
//! * L_arm: Smooth-L1 (beta 1) on the 6 relative arm values, mean over the values of a step.
//! * L_gripper: binary cross-entropy on the gripper logit against open (1) / close (0), in the
//!   numerically stable form.
//! * L_video: MSE between the predicted patches of step t and the per-patch-normalised patches of
//!   the frame `t + delta_t` (GR-1's normalisation, spec 5.4), over steps whose target exists.
//!
//! The official release has no loss code; the terms are the paper's, the reductions are the
//! natural masked means (documented choice).

use candle_core::{DType, Result, Tensor, D};
use gr1_data::Batch;
use gr1_heads::losses::{bce_with_logits, masked_timestep_mean, smooth_l1};
use gr1_heads::targets::pixel_targets;
use gr1_heads::video_loss::video_loss;
use gr1_model::{Gr1Config, Gr1Outputs, Kernels};

use crate::config::LossWeights;

/// The loss terms of a batch.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct LossParts {
    /// The weighted sum.
    pub total: f64,
    /// L_arm.
    pub arm: f64,
    /// L_gripper.
    pub gripper: f64,
    /// L_video, static camera.
    pub video: f64,
    /// L_video, hand camera.
    pub video_hand: f64,
}

impl LossParts {
    /// The parts in order: total, arm, gripper, video, video_hand.
    pub fn fields(&self) -> [f64; 5] {
        [
            self.total,
            self.arm,
            self.gripper,
            self.video,
            self.video_hand,
        ]
    }

    /// The parts, mutable, in the order of [`Self::fields`].
    pub fn fields_mut(&mut self) -> [&mut f64; 5] {
        [
            &mut self.total,
            &mut self.arm,
            &mut self.gripper,
            &mut self.video,
            &mut self.video_hand,
        ]
    }
}

fn scalar(t: &Tensor) -> Result<f64> {
    t.to_dtype(DType::F64)?.to_scalar::<f64>()
}

fn video_term(
    pred: &Tensor,
    future: &Tensor,
    mask: &Tensor,
    cfg: &Gr1Config,
    k: Kernels,
) -> Result<Tensor> {
    let target = pixel_targets(future, cfg.decoder.patch_size, cfg.norm_pixel_loss, k)?;
    video_loss(pred, &target, mask, k)
}

/// The loss of `out` against `batch`, and its parts, computed with the kernels `k`.
pub fn gr1_loss(
    out: &Gr1Outputs,
    batch: &Batch,
    w: &LossWeights,
    cfg: &Gr1Config,
    k: Kernels,
) -> Result<(Tensor, LossParts)> {
    gr1_loss_shared(out, batch, w, cfg, k, LossShares::WHOLE)
}

/// What share of a global batch's valid elements a shard holds, per normaliser: the action
/// losses average over valid timesteps (`attention_mask`), L_video over valid targets
/// (`target_mask`). A shard's mean times its share, summed over the shards, is the mean
/// over the whole batch.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LossShares {
    /// This shard's valid timesteps over the global batch's.
    pub timesteps: f64,
    /// This shard's valid video targets over the global batch's.
    pub targets: f64,
}

impl LossShares {
    /// The whole batch.
    pub const WHOLE: LossShares = LossShares {
        timesteps: 1.0,
        targets: 1.0,
    };

    /// The valid timesteps and video targets of `batch`, the counts the shares divide.
    pub fn counts(batch: &Batch) -> Result<[f64; 2]> {
        let sum = |t: &Tensor| scalar(&t.to_dtype(DType::F64)?.sum_all()?);
        Ok([sum(&batch.attention_mask)?, sum(&batch.target_mask)?])
    }

    /// The shares of a shard with `local` counts in a batch with `global` ones.
    pub fn of(local: [f64; 2], global: [f64; 2]) -> Self {
        let share = |l: f64, g: f64| if g > 0.0 { l / g } else { 0.0 };
        LossShares {
            timesteps: share(local[0], global[0]),
            targets: share(local[1], global[1]),
        }
    }
}

/// `l * share`, left as it is for a whole batch (the same bits as an unsharded run).
fn shared(l: Tensor, share: f64) -> Result<Tensor> {
    if share == 1.0 {
        Ok(l)
    } else {
        l * share
    }
}

/// [`gr1_loss`] of one shard of a batch: each part is its mean over the shard times the
/// shard's share of that part's normaliser, so the shards' losses sum to the batch's.
pub fn gr1_loss_shared(
    out: &Gr1Outputs,
    batch: &Batch,
    w: &LossWeights,
    cfg: &Gr1Config,
    k: Kernels,
    shares: LossShares,
) -> Result<(Tensor, LossParts)> {
    let dev = batch.rgb.device();
    let mut total = Tensor::new(0f32, dev)?;
    let mut parts = LossParts::default();
    let mask = &batch.attention_mask;
    if let (Some(arm), Some(target)) = (&out.arm_action_preds, &batch.arm_action) {
        let l = masked_timestep_mean(&smooth_l1(arm, target, 1.0)?, mask)?;
        let l = shared(l, shares.timesteps)?;
        parts.arm = scalar(&l)?;
        total = (total + (l * w.arm)?)?;
    }
    if let (Some(logit), Some(target)) = (&out.gripper_action_preds, &batch.gripper_action) {
        let l = masked_timestep_mean(&bce_with_logits(&logit.squeeze(D::Minus1)?, target)?, mask)?;
        let l = shared(l, shares.timesteps)?;
        parts.gripper = scalar(&l)?;
        total = (total + (l * w.gripper)?)?;
    }
    if let Some(pred) = &out.obs_preds {
        let l = video_term(pred, &batch.future_rgb, &batch.target_mask, cfg, k)?;
        let l = shared(l, shares.targets)?;
        parts.video = scalar(&l)?;
        total = (total + (l * w.video)?)?;
    }
    if let (Some(pred), Some(future)) = (&out.obs_hand_preds, &batch.future_hand_rgb) {
        let l = video_term(pred, future, &batch.target_mask, cfg, k)?;
        let l = shared(l, shares.targets)?;
        parts.video_hand = scalar(&l)?;
        total = (total + (l * w.video)?)?;
    }
    parts.total = scalar(&total)?;
    Ok((total, parts))
}
