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
    let dev = batch.rgb.device();
    let mut total = Tensor::new(0f32, dev)?;
    let mut parts = LossParts::default();
    let mask = &batch.attention_mask;
    if let (Some(arm), Some(target)) = (&out.arm_action_preds, &batch.arm_action) {
        let l = masked_timestep_mean(&smooth_l1(arm, target, 1.0)?, mask)?;
        parts.arm = scalar(&l)?;
        total = (total + (l * w.arm)?)?;
    }
    if let (Some(logit), Some(target)) = (&out.gripper_action_preds, &batch.gripper_action) {
        let l = masked_timestep_mean(&bce_with_logits(&logit.squeeze(D::Minus1)?, target)?, mask)?;
        parts.gripper = scalar(&l)?;
        total = (total + (l * w.gripper)?)?;
    }
    if let Some(pred) = &out.obs_preds {
        let l = video_term(pred, &batch.future_rgb, &batch.target_mask, cfg, k)?;
        parts.video = scalar(&l)?;
        total = (total + (l * w.video)?)?;
    }
    if let (Some(pred), Some(future)) = (&out.obs_hand_preds, &batch.future_hand_rgb) {
        let l = video_term(pred, future, &batch.target_mask, cfg, k)?;
        parts.video_hand = scalar(&l)?;
        total = (total + (l * w.video)?)?;
    }
    parts.total = scalar(&total)?;
    Ok((total, parts))
}
