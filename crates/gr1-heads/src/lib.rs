//! # gr1-heads
//!
//! The output side of GR-1 (Wu et al., ICLR 2024): the [`ActionHead`] that reads the \[ACT\] token,
//! the [`VideoDecoder`] that predicts the future frame's patches from the \[OBS\] tokens, the pixel
//! targets it is trained against ([`targets`]) and the [`losses`] ([`video_loss`] for L_video).
//!
//! ```
//! use candle_core::{DType, Device, Tensor};
//! use candle_nn::{VarBuilder, VarMap};
//! use gr1_heads::{ActionHead, ActionHeadConfig, VideoDecoder, VideoDecoderConfig};
//! use gr1_transformer::Kernels;
//!
//! # fn main() -> candle_core::Result<()> {
//! let dev = Device::Cpu;
//! let varmap = VarMap::new();
//! let vb = VarBuilder::from_varmap(&varmap, DType::F32, &dev);
//! let head = ActionHead::new(&ActionHeadConfig::for_hidden(32), Kernels::FAST, vb.clone())?;
//! let act_tokens = Tensor::zeros((1, 10, 32), DType::F32, &dev)?; // (b, l, H)
//! let actions = head.forward(&act_tokens)?;
//! assert_eq!(actions.arm.dims(), &[1, 10, 6]);
//!
//! let decoder = VideoDecoder::new(&VideoDecoderConfig::for_hidden(32), Kernels::FAST, vb)?;
//! let obs_tokens = Tensor::zeros((1, 2, 10, 32), DType::F32, &dev)?; // (b, l, 10 queries, H)
//! assert_eq!(decoder.forward(&obs_tokens)?.dims(), &[1, 2, 196, 768]);
//! # Ok(())
//! # }
//! ```

pub mod action_head;
pub mod losses;
pub mod mae_decoder;
pub mod sincos;
pub mod targets;
pub mod video_decoder;
pub mod video_loss;

pub use action_head::{gripper_command, ActionHead, ActionHeadConfig, ActionPrediction};
pub use video_decoder::{VideoDecoder, VideoDecoderConfig};
