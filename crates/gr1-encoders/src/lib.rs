//! # gr1-encoders
//!
//! The input encoders of GR-1 (Wu et al., ICLR 2024), with the official key layouts so that the
//! published weights load unchanged:
//!
//! * [`ClipTextEncoder`]: OpenAI CLIP ViT-B/32's text tower (frozen in GR-1), `encode_text`
//!   followed by GR-1's [`normalize_text_features`];
//! * [`MaeImageEncoder`]: the MAE ViT-B/16 encoder in timm naming (frozen), returning the CLS and
//!   patch tokens after the final norm;
//! * [`PerceiverResampler`]: flamingo-pytorch's resampler, 196 patch tokens -> 9 latents;
//! * [`StateEncoder`]: arm pose + one-hot gripper -> one token;
//! * [`ClipTokenizer`]: OpenAI's `clip.tokenize` (77 ids), with the vocabulary embedded;
//! * [`preprocess`]: the image pre-processing the MAE expects (the `gr1-preprocess` crate).
//!
//! Each takes a `candle_nn::VarBuilder` positioned at its checkpoint prefix and the
//! [`gr1_transformer::Kernels`] it runs with. A tiny MAE encoder with zero weights, to show the
//! shapes:
//!
//! ```
//! use candle_core::{DType, Device, Tensor};
//! use candle_nn::VarBuilder;
//! use gr1_encoders::{MaeConfig, MaeImageEncoder, PerceiverResampler, PerceiverResamplerConfig};
//! use gr1_transformer::Kernels;
//!
//! # fn main() -> candle_core::Result<()> {
//! let dev = Device::Cpu;
//! let cfg = MaeConfig { embed_dim: 32, depth: 1, num_heads: 2, ..MaeConfig::vit_base_patch16() };
//! let mae = MaeImageEncoder::new(&cfg, Kernels::FAST, VarBuilder::zeros(DType::F32, &dev))?;
//! let images = Tensor::zeros((2, 3, 224, 224), DType::F32, &dev)?;
//! let features = mae.forward(&images)?;
//! assert_eq!(features.cls.dims(), &[2, 32]);
//! assert_eq!(features.patches.dims(), &[2, 196, 32]);
//!
//! let rcfg = PerceiverResamplerConfig { dim: 32, depth: 1, dim_head: 8, heads: 2, ..PerceiverResamplerConfig::gr1_calvin() };
//! let resampler = PerceiverResampler::new(&rcfg, Kernels::FAST, VarBuilder::zeros(DType::F32, &dev))?;
//! assert_eq!(resampler.forward_frames(&features.patches)?.dims(), &[2, 9, 32]);
//! # Ok(())
//! # }
//! ```

pub mod bag_of_words;
pub mod clip_text;
pub mod clip_tokenizer;
pub mod mae;
pub mod perceiver;
pub mod state;

/// The input pre-processing these encoders expect (the `gr1-preprocess` crate).
pub use gr1_preprocess as preprocess;

pub use bag_of_words::bag_of_words_init;
pub use clip_text::{normalize_text_features, ClipTextConfig, ClipTextEncoder};
pub use clip_tokenizer::{ClipTokenizer, TokenizerError};
pub use mae::{MaeConfig, MaeFeatures, MaeImageEncoder};
pub use perceiver::{PerceiverResampler, PerceiverResamplerConfig};
pub use state::{StateEncoder, StateEncoderConfig};
