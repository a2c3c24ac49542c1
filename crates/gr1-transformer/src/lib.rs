//! # gr1-transformer
//!
//! The causal GPT-2 trunk of GR-1 (Wu et al., ICLR 2024) with the official parameter names and
//! numerics, GR-1's per-timestep token layout and key mask, and the transformer building blocks
//! the other GR-1 crates share: a timm ViT block, `Conv1D`/`Linear` layers in the checkpoint
//! orientations, scaled dot-product attention, the perceiver resampler's cross-attention with
//! its key/value projection absorbed, as one training node (`media_attention`), and a
//! LayerNorm/softmax that keep gradients
//! when training needs them (candle's fused kernels do not record a backward pass).
//!
//! Use it on its own to put GR-1's trunk into another model:
//!
//! ```
//! use candle_core::{DType, Device, Tensor};
//! use candle_nn::{VarBuilder, VarMap};
//! use gr1_transformer::{CausalTransformer, Gpt2Config, TokenLayout};
//!
//! # fn main() -> candle_core::Result<()> {
//! let dev = Device::Cpu;
//! let cfg = Gpt2Config { n_embd: 32, n_layer: 2, n_head: 4, n_inner: 64, ..Gpt2Config::gr1_calvin() };
//! let varmap = VarMap::new();
//! let trunk = CausalTransformer::new(&cfg, VarBuilder::from_varmap(&varmap, DType::F32, &dev).pp("transformer"))?;
//!
//! // Two timesteps of the evaluation layout (language, state, 9 + 1 per camera, [ACT]).
//! let layout = TokenLayout::evaluation(9, true);
//! let attention_mask = Tensor::new(&[[1u8, 0]], &dev)?; // the second timestep is padding
//! let key_mask = layout.key_mask(&attention_mask, DType::F32)?;
//! let tokens = Tensor::randn(0f32, 1., (1, 2 * layout.tokens_per_step(), 32), &dev)?;
//! let hidden = trunk.forward(&tokens, &key_mask, false)?;
//! assert_eq!(hidden.dims(), &[1, 46, 32]);
//! # Ok(())
//! # }
//! ```

pub mod activation;
pub mod attention;
pub mod dropout;
mod fused_block;
pub mod gpt2;
pub mod kernels;
pub mod layout;
pub mod linear;
mod live_keys;
pub mod media_attention;
pub mod norm;
pub mod param_grads;
mod shared_tail_attention;
pub mod vit_block;

pub use activation::Activation;
pub use gpt2::{CausalTransformer, Gpt2Config};
pub use layout::{TokenKind, TokenLayout};
pub use linear::{Conv1D, Linear};
pub use norm::LayerNorm;
pub use vit_block::{VitBlock, VitBlockConfig};

#[cfg(test)]
mod test_util {
    /// The largest absolute elementwise difference of two f32 tensors of one shape.
    pub fn max_abs_diff(a: &candle_core::Tensor, b: &candle_core::Tensor) -> f32 {
        (a - b)
            .and_then(|d| d.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>())
            .unwrap()
    }

    /// `n` values spread over `[-scale, scale]` in a pattern fixed by `seed`.
    pub fn ramp(n: usize, seed: usize, scale: f32) -> Vec<f32> {
        (0..n)
            .map(|i| (((i * 7919 + seed * 104_729) % 2003) as f32 / 1001.5 - 1.0) * scale)
            .collect()
    }

    /// Each named variable's gradient in `got` agrees with the one in `expected` to
    /// `tol` times the larger of 1 and the expected gradient's largest magnitude, which must
    /// not be 0.
    pub fn assert_grads_agree(
        got: &candle_core::backprop::GradStore,
        expected: &candle_core::backprop::GradStore,
        vars: &[(&str, &candle_core::Var)],
        tol: f32,
    ) {
        for (name, v) in vars {
            let (a, e) = (
                got.get(v.as_tensor()).unwrap(),
                expected.get(v.as_tensor()).unwrap(),
            );
            assert_eq!(a.dims(), e.dims(), "{name}");
            let scale = e
                .abs()
                .and_then(|t| t.flatten_all()?.max(0)?.to_scalar::<f32>())
                .unwrap();
            let diff = max_abs_diff(a, e);
            assert!(
                scale > 0.0 && diff <= tol * scale.max(1.0),
                "{name}: {diff} of {scale}"
            );
        }
    }
}
