//! GR-1's action head (spec section 6): `pred_act_mlps.0`, `pred_act_mlps.1`, then
//! `pred_arm_act` and `pred_gripper_act` on the \[ACT\] token of every timestep.
//!
//! bytedance/GR-1@4a2e956:models/gr1.py applies the two `pred_act_mlps` layers in a loop with
//! **no activation** between or after them, so the whole head is one affine map; the four layers
//! are still stored separately to match the checkpoint. Outputs: 6 raw arm values (no tanh, no
//! clipping, no de-normalisation) and one gripper logit. Keys are at the GR-1 root.

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;
use gr1_transformer::{Kernels, Linear};
use serde::{Deserialize, Serialize};

/// Sizes of the action head.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActionHeadConfig {
    /// Width of the \[ACT\] token (H, 384).
    pub hidden_size: usize,
    /// Width of the two stacked layers (`hidden_size / 2` = 192 in the official code).
    pub mlp_hidden: usize,
    /// Arm action values (`act_dim - 1` = 6).
    pub arm_dim: usize,
}

impl ActionHeadConfig {
    /// The official head for hidden size `h`: `h / 2` wide, 6 arm values.
    pub fn for_hidden(h: usize) -> Self {
        Self {
            hidden_size: h,
            mlp_hidden: h / 2,
            arm_dim: 6,
        }
    }
}

/// Predicted actions for every timestep.
#[derive(Debug, Clone)]
pub struct ActionPrediction {
    /// `(..., arm_dim)` raw relative arm action (CALVIN `rel_actions[0:6]` units).
    pub arm: Tensor,
    /// `(..., 1)` gripper logit; `> 0` means open (+1), otherwise close (-1).
    pub gripper_logit: Tensor,
}

/// The action head.
#[derive(Debug, Clone)]
pub struct ActionHead {
    pred_act_mlps: [Linear; 2],
    pred_arm_act: Linear,
    pred_gripper_act: Linear,
}

impl ActionHead {
    /// Loads the four layers from `vb` positioned at the GR-1 root.
    pub fn new(cfg: &ActionHeadConfig, k: Kernels, vb: VarBuilder) -> Result<Self> {
        let (h, hidden) = (cfg.hidden_size, cfg.mlp_hidden);
        let mlps = vb.pp("pred_act_mlps");
        Ok(Self {
            pred_act_mlps: [
                Linear::new(h, hidden, k, mlps.pp(0))?,
                Linear::new(hidden, hidden, k, mlps.pp(1))?,
            ],
            pred_arm_act: Linear::new(hidden, cfg.arm_dim, k, vb.pp("pred_arm_act"))?,
            pred_gripper_act: Linear::new(hidden, 1, k, vb.pp("pred_gripper_act"))?,
        })
    }

    /// `act_tokens` `(..., hidden_size)` -> arm `(..., arm_dim)` and gripper logit `(..., 1)`.
    pub fn forward(&self, act_tokens: &Tensor) -> Result<ActionPrediction> {
        let mut xs = act_tokens.clone();
        for layer in &self.pred_act_mlps {
            xs = layer.forward(&xs)?; // no activation: the official loop applies none
        }
        Ok(ActionPrediction {
            arm: self.pred_arm_act.forward(&xs)?,
            gripper_logit: self.pred_gripper_act.forward(&xs)?,
        })
    }
}

/// The gripper command the official evaluation sends: `sigmoid(logit) > 0.5` -> +1 (open),
/// otherwise -1 (close).
pub fn gripper_command(logit: f32) -> f32 {
    if logit > 0.0 {
        1.0
    } else {
        -1.0
    }
}
