//! GR-1's robot-state encoder: `embed_state(concat(embed_arm_state(arm), embed_gripper_state(gripper)))`.
//!
//! bytedance/GR-1@4a2e956:models/gr1.py. Three `nn.Linear` layers and no nonlinearity. The arm
//! input is `robot_obs[0:6]` (tcp position and Euler angles, raw); the gripper input is the
//! one-hot of `(robot_obs[14] + 1) / 2` (closed = `[1, 0]`, open = `[0, 1]`). Keys (at the GR-1
//! root): `embed_arm_state`, `embed_gripper_state`, `embed_state`.

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;
use gr1_transformer::{Kernels, Linear};
use serde::{Deserialize, Serialize};

/// Sizes of the state encoder.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StateEncoderConfig {
    /// Arm state width (`state_dim - 1` = 6).
    pub arm_dim: usize,
    /// Gripper classes of the one-hot (2).
    pub gripper_dim: usize,
    /// Output width H (384).
    pub hidden_size: usize,
}

impl StateEncoderConfig {
    /// GR-1 on CALVIN: 6 arm values, 2 gripper classes, H 384.
    pub fn gr1_calvin() -> Self {
        Self {
            arm_dim: 6,
            gripper_dim: 2,
            hidden_size: 384,
        }
    }
}

/// Maps `(arm, gripper one-hot)` to one token per timestep.
#[derive(Debug, Clone)]
pub struct StateEncoder {
    embed_arm_state: Linear,
    embed_gripper_state: Linear,
    embed_state: Linear,
}

impl StateEncoder {
    /// Loads the three layers from `vb` positioned at the GR-1 root.
    pub fn new(cfg: &StateEncoderConfig, k: Kernels, vb: VarBuilder) -> Result<Self> {
        let h = cfg.hidden_size;
        Ok(Self {
            embed_arm_state: Linear::new(cfg.arm_dim, h, k, vb.pp("embed_arm_state"))?,
            embed_gripper_state: Linear::new(cfg.gripper_dim, h, k, vb.pp("embed_gripper_state"))?,
            embed_state: Linear::new(2 * h, h, k, vb.pp("embed_state"))?,
        })
    }

    /// `arm` `(..., arm_dim)` and `gripper` `(..., gripper_dim)` -> `(..., hidden_size)`.
    pub fn forward(&self, arm: &Tensor, gripper: &Tensor) -> Result<Tensor> {
        let arm = self.embed_arm_state.forward(arm)?;
        let gripper = self.embed_gripper_state.forward(gripper)?;
        let rank = arm.rank();
        self.embed_state
            .forward(&Tensor::cat(&[&arm, &gripper], rank - 1)?)
    }
}
