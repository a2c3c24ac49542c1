//! # gr1-model
//!
//! The complete GR-1 policy (Wu et al., "Unleashing Large-Scale Video Generative Pre-training
//! for Visual Robot Manipulation", ICLR 2024) composed from `gr1-encoders`, `gr1-transformer`
//! and `gr1-heads`, with the official configuration ([`Gr1Config::from_official_json`]), weight
//! loading under the official key names with a strict check ([`weights`]), model folders and
//! input batches ([`io`]). The trainer, the server and the `gr1` command all build on it.
//!
//! Build the tiny configuration without weights and run the evaluation layout:
//!
//! ```
//! use candle_core::{DType, Device, Tensor};
//! use gr1_model::{build_model, Gr1Config, Gr1Inputs, Kernels, RobotState, TrainingTargets, WeightStore};
//!
//! # fn main() -> Result<(), Box<dyn std::error::Error>> {
//! let dev = Device::Cpu;
//! let cfg = Gr1Config::tiny();
//! let (model, weights) = build_model(&cfg, &WeightStore::zeros(), &dev, Kernels::FAST)?;
//! assert_eq!(weights.count(gr1_model::weights::is_trainable), 369_511);
//!
//! let (b, l) = (1, cfg.seq_len);
//! let inputs = Gr1Inputs {
//!     rgb: Tensor::zeros((b, l, 3, 224, 224), DType::F32, &dev)?,
//!     hand_rgb: Some(Tensor::zeros((b, l, 3, 224, 224), DType::F32, &dev)?),
//!     state: Some(RobotState {
//!         arm: Tensor::zeros((b, l, 6), DType::F32, &dev)?,
//!         gripper: Tensor::zeros((b, l, 2), DType::F32, &dev)?,
//!     }),
//!     language: Tensor::new(&[[49406u32, 320, 49407]], &dev)?,
//!     attention_mask: Tensor::ones((b, l), DType::U8, &dev)?,
//! };
//! let out = model.forward(&inputs, &cfg.layout(TrainingTargets::ACT_ONLY), None, None)?; // no dropout
//! assert_eq!(out.arm_action_preds.unwrap().dims(), &[1, 3, 6]);
//! # Ok(())
//! # }
//! ```

pub mod bench;
pub mod config;
pub mod device;
pub mod error;
pub mod gr1;
pub mod hf_layout;
pub mod hub;
pub mod io;
pub mod sources;
pub mod torch;
pub mod weights;

pub use config::{Gr1Config, TrainingTargets};
pub use error::{Error, Result};
pub use gr1::{
    Camera, EncodedInputs, FrameTokens, FrozenEncoders, Gr1, Gr1Core, Gr1Inputs, Gr1Outputs,
    RobotState, TokenInputs, Trace,
};
pub use gr1_kernels::Precision;
pub use gr1_transformer::{DropoutStream, KernelSet, Kernels};
pub use io::{build_model, load_model_dir, read_inputs, save_model_dir};
pub use weights::{LoadedWeights, WeightStore};
