//! # gr1-transformer
//!
//! The causal GPT-2 trunk of GR-1 (Wu et al., ICLR 2024) with the official parameter names and
//! numerics, GR-1's per-timestep token layout and key mask, and the transformer building blocks
//! the other GR-1 crates share: a timm ViT block, `Conv1D`/`Linear` layers in the checkpoint
//! orientations, scaled dot-product attention, and a LayerNorm/softmax that keep gradients
//! when training needs them (candle's fused kernels do not record a backward pass).
//!
//! Each layer is written as candle's composition. Its fast path lives in `gr1-kernels`,
//! reached through one call that falls back to the composition; which one runs is decided by
//! the [`Kernels`] the layer is built with, and dropout by the [`DropoutStream`] a training
//! forward pass is given.
//!
//! Use it on its own to put GR-1's trunk into another model:
//!
//! ```
//! use candle_core::{DType, Device, Tensor};
//! use candle_nn::{VarBuilder, VarMap};
//! use gr1_transformer::{CausalTransformer, Gpt2Config, Kernels, TokenLayout};
//!
//! # fn main() -> candle_core::Result<()> {
//! let dev = Device::Cpu;
//! let cfg = Gpt2Config { n_embd: 32, n_layer: 2, n_head: 4, n_inner: 64, ..Gpt2Config::gr1_calvin() };
//! let varmap = VarMap::new();
//! let vb = VarBuilder::from_varmap(&varmap, DType::F32, &dev);
//! let trunk = CausalTransformer::new(&cfg, Kernels::FAST, vb.pp("transformer"))?;
//!
//! // Two timesteps of the evaluation layout (language, state, 9 + 1 per camera, \[ACT\]).
//! let layout = TokenLayout::evaluation(9, true);
//! let attention_mask = Tensor::new(&[[1u8, 0]], &dev)?; // the second timestep is padding
//! let key_mask = layout.key_mask(&attention_mask, DType::F32)?;
//! let tokens = Tensor::randn(0f32, 1., (1, 2 * layout.tokens_per_step(), 32), &dev)?;
//! let hidden = trunk.forward(&tokens, &key_mask, None)?; // None: inference, no dropout
//! assert_eq!(hidden.dims(), &[1, 46, 32]);
//! # Ok(())
//! # }
//! ```

pub mod activation;
pub mod attention;
pub mod gpt2;
pub mod layout;
pub mod linear;
pub mod norm;
pub mod vit_block;

pub use activation::Activation;
pub use gpt2::{CausalTransformer, Gpt2Config};
pub use gr1_kernels::{DropoutStream, KernelSet, Kernels};
pub use layout::{TokenKind, TokenLayout};
pub use linear::{Conv1D, Linear};
pub use norm::LayerNorm;
pub use vit_block::{VitBlock, VitBlockConfig};
