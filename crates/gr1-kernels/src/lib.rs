//! # gr1-kernels
//!
//! The fast paths of gr1, in one crate: vectorised f32 math, the GEMM of the linear layers,
//! fused attention, and the autograd nodes that training on the CPU runs instead of candle's
//! compositions (whole transformer blocks, the perceiver's cross-attention, L_video, the
//! in-place AdamW), with the dropout stream and the hand-over of parameter gradients.
//!
//! The model crates (`gr1-transformer`, `gr1-encoders`, `gr1-heads`, `gr1-model`) write each
//! layer as candle-transformers writes it. Where a fast path exists, the layer makes one call
//! here first: every entry takes the [`Kernels`] the caller chose and returns `None` where it
//! does not apply (candle's kernels chosen, another device or dtype, a shape it does not take),
//! and the layer then runs its own composition. Every entry equals that composition, bit for
//! bit or to float rounding as its docs say, and a test in the model crate compares the two.
//! README.md lists the entries, what each computes and where it applies. This crate knows
//! nothing of the model: weights and options arrive as plain tensors and numbers.
//!
//! ```
//! use candle_core::{Device, Tensor};
//! use gr1_kernels::Kernels;
//!
//! # fn main() -> candle_core::Result<()> {
//! let x = Tensor::new(&[[-1f32, 0.5, 2.0]], &Device::Cpu)?;
//! let (w, b) = (Tensor::ones(3, candle_core::DType::F32, &Device::Cpu)?, Tensor::zeros(3, candle_core::DType::F32, &Device::Cpu)?);
//! // gr1's LayerNorm kernel, then the same through candle's kernels: None, the caller composes.
//! let fast = gr1_kernels::layer_norm(Kernels::FAST, &x, &w, &b, 1e-5).expect("f32 on the CPU")?;
//! assert!(gr1_kernels::layer_norm(Kernels::CANDLE, &x, &w, &b, 1e-5).is_none());
//! let mean = fast.mean_all()?.to_scalar::<f32>()?;
//! assert!(mean.abs() < 1e-6);
//! # Ok(())
//! # }
//! ```

pub mod adamw;
pub mod alloc;
mod attention;
pub mod bf16;
mod block;
mod causal_tiles;
pub mod dropout;
mod elementwise;
pub mod flops;
mod gemm;
mod head_products;
pub mod math;
mod media_attention;
pub mod mmap;
pub mod param_grads;
mod pixel_targets;
mod util;
mod video_loss;

use candle_core::{DType, Result, Tensor};

pub use attention::ScoreMask;
pub use bf16::Precision;
pub use block::{blocks_applied, Block, BlockActivation, LinearRef, Norm};
pub use dropout::{Dropout, DropoutStream};
pub use media_attention::MediaAttention;
pub use util::with_f32_values;

/// Which kernels a layer runs.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum KernelSet {
    /// candle's own ops: every layer runs its composition.
    Candle,
    /// gr1's kernels where they apply (f32 on the CPU), the composition elsewhere.
    #[default]
    Fast,
}

/// The kernels and the precision a model runs with, chosen by whoever builds it and passed to
/// every layer (no process-wide switch).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Kernels {
    /// gr1's kernels or candle's.
    pub set: KernelSet,
    /// The precision of the linear layers' products at inference.
    pub precision: Precision,
}

impl Kernels {
    /// gr1's kernels, f32.
    pub const FAST: Self = Self {
        set: KernelSet::Fast,
        precision: Precision::F32,
    };

    /// candle's kernels, f32.
    pub const CANDLE: Self = Self {
        set: KernelSet::Candle,
        precision: Precision::F32,
    };

    /// `self` with linear layers at inference in `precision`; bf16 needs the `mkl` build.
    pub fn with_precision(self, precision: Precision) -> std::result::Result<Self, String> {
        if precision == Precision::Bf16 && !bf16::available() {
            return Err(
                "the bf16 path needs gr1 built with the `mkl` feature (see docs/PERFORMANCE.md)"
                    .into(),
            );
        }
        Ok(Self { precision, ..self })
    }

    /// `self` with matrix products in `precision` for training on a device (`on_cpu` or not).
    /// bf16 training is autocast on candle's composition ([`matmul`]), what a CUDA device
    /// runs; gr1's CPU kernels train in f32, so on the CPU bf16 needs [`KernelSet::Candle`]
    /// (candle's CPU product rounds to bf16 the same way, slowly: for tests).
    pub fn for_training(
        self,
        precision: Precision,
        on_cpu: bool,
    ) -> std::result::Result<Self, String> {
        if precision == Precision::Bf16 && on_cpu && self.set == KernelSet::Fast {
            return Err(
                "bf16 training runs on a CUDA device (--device cuda): on the CPU, \
                        gr1's kernels train in f32"
                    .into(),
            );
        }
        Ok(Self { precision, ..self })
    }

    /// gr1's kernels are chosen and every one of `xs` is an f32 CPU tensor (tracked or not).
    pub fn apply_to(self, xs: &[&Tensor]) -> bool {
        self.set == KernelSet::Fast
            && xs
                .iter()
                .all(|x| x.dtype() == DType::F32 && x.device().is_cpu())
    }

    /// [`Self::apply_to`], and none of `xs` takes part in a gradient graph (the inference
    /// kernels, which record no backward pass).
    fn infer_on(self, xs: &[&Tensor]) -> bool {
        self.apply_to(xs) && !xs.iter().any(|x| x.track_op())
    }
}

/// The cached bf16 copy of a linear layer's weight, made on the first bf16 product.
pub type Bf16Weight = std::sync::Arc<std::sync::OnceLock<Vec<u16>>>;

/// A linear layer, `bias + x W^T` (`weight` `(out, in)`, `transposed`, as `torch.nn.Linear`)
/// or `bias + x W` (`weight` `(in, out)`, as GPT-2's `Conv1D`), over the last dimension of
/// `x`, with the GEMM accumulating into the bias rows. Where an input tracks gradients it is
/// one autograd node that keeps only its inputs. With [`Precision::Bf16`], inference runs
/// bf16 x bf16 -> f32 products on MKL and caches the rounded weight in `bf16_weight`.
/// Reference: `x.matmul(W^T) + bias`, to float rounding.
pub fn linear(
    k: Kernels,
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    transposed: bool,
    bf16_weight: &Bf16Weight,
) -> Option<Result<Tensor>> {
    let mut inputs = vec![x, weight];
    inputs.extend(bias);
    if !k.apply_to(&inputs) {
        return None;
    }
    gemm::linear(x, weight, bias, transposed, k.precision, bf16_weight)
}

/// A matrix product of candle's composition in the precision `k` asks for: f32 as it is, or
/// with [`Precision::Bf16`] as `torch.autocast` runs a product on a GPU: both f32 operands
/// rounded to bf16, the product in bf16 (f32 accumulation: cuBLAS on CUDA, candle's CPU
/// product), the result back to f32 for the norms, softmax and losses that follow.
/// Differentiable: gradients flow back through the casts to the f32 operands, so master
/// weights and their AdamW moments stay f32. Reference: `a.matmul(b)`, to bf16 rounding.
pub fn matmul(k: Kernels, a: &Tensor, b: &Tensor) -> Result<Tensor> {
    if k.precision == Precision::Bf16 && a.dtype() == DType::F32 && b.dtype() == DType::F32 {
        let product = a.to_dtype(DType::BF16)?.matmul(&b.to_dtype(DType::BF16)?)?;
        return product.to_dtype(DType::F32);
    }
    a.matmul(b)
}

/// LayerNorm over the last dimension, `(x - mean) / sqrt(var + eps) * weight + bias` with the
/// biased variance, threaded over rows; an autograd node that keeps only its inputs where one
/// of them tracks gradients. Reference: the mean/variance composition, to float rounding.
pub fn layer_norm(
    k: Kernels,
    x: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    eps: f64,
) -> Option<Result<Tensor>> {
    k.apply_to(&[x, weight, bias])
        .then(|| elementwise::layer_norm(x, weight, bias, eps))
}

/// Softmax over the last dimension, for inference. Reference: candle's `softmax_last_dim`.
pub fn softmax_last_dim(k: Kernels, x: &Tensor) -> Option<Result<Tensor>> {
    k.infer_on(&[x]).then(|| elementwise::softmax_last_dim(x))
}

/// Exact-erf GELU (|error| < 2e-6); on a tracked input one node whose backward pass is one
/// kernel. Reference: candle's `gelu_erf`, to float rounding.
pub fn gelu(k: Kernels, x: &Tensor) -> Option<Result<Tensor>> {
    k.apply_to(&[x]).then(|| elementwise::gelu(x))
}

/// ReLU in parallel chunks, for inference. Reference: candle's `relu`, bit for bit.
pub fn relu(k: Kernels, x: &Tensor) -> Option<Result<Tensor>> {
    k.infer_on(&[x]).then(|| elementwise::relu(x))
}

/// CLIP's QuickGELU, `x * sigmoid(1.702 x)`, for inference. Reference: that composition.
pub fn quick_gelu(k: Kernels, x: &Tensor) -> Option<Result<Tensor>> {
    k.infer_on(&[x]).then(|| elementwise::quick_gelu(x))
}

/// Multi-head attention `softmax(q k^T scale ⊙ keep + bias) v` on packed projections, `q`
/// `(b, n_q, heads d)`, `k` and `v` `(b, n_k, heads d)`, with optional dropout on the
/// probabilities: the fused inference kernel, or in training one node that recomputes its
/// probabilities backward. Reference: the composition over head-split tensors, to float
/// rounding (the dropout masks drawn at the same point of the stream).
#[allow(clippy::too_many_arguments)]
pub fn attention(
    k: Kernels,
    q: &Tensor,
    keys: &Tensor,
    v: &Tensor,
    heads: usize,
    scale: f64,
    mask: ScoreMask<'_>,
    dropout: Option<Dropout<'_>>,
) -> Option<Result<Tensor>> {
    attention::attention(k, q, keys, v, heads, scale, mask, dropout)
}

/// [`attention`] on one packed `(b, n, 3 heads d)` self-attention projection (q, k, v along
/// the last dimension); in training the node's gradient is the projection's, in one piece,
/// and keys that every query has masked are dropped first where that provably changes nothing.
pub fn self_attention(
    k: Kernels,
    qkv: &Tensor,
    heads: usize,
    scale: f64,
    mask: ScoreMask<'_>,
    dropout: Option<Dropout<'_>>,
) -> Option<Result<Tensor>> {
    attention::self_attention(k, qkv, heads, scale, mask, dropout)
}

/// [`attention`] with keys and values in one packed `(b, n_k, 2 heads d)` projection.
pub fn attention_kv(
    k: Kernels,
    q: &Tensor,
    kv: &Tensor,
    heads: usize,
    scale: f64,
    mask: ScoreMask<'_>,
    dropout: Option<Dropout<'_>>,
) -> Option<Result<Tensor>> {
    attention::attention_kv(k, q, kv, heads, scale, mask, dropout)
}

/// A whole pre-norm transformer block in training, `x1 = x + attn(ln_1(x))`,
/// `y = x1 + mlp(ln_2(x1))`, as one autograd node whose backward pass chains the layers'
/// kernels. Reference: the block layer by layer with these kernels, bit for bit (dropout masks
/// included); applies where something tracks gradients.
pub fn block(
    k: Kernels,
    spec: &Block<'_>,
    x: &Tensor,
    stream: Option<&DropoutStream>,
) -> Option<Result<Tensor>> {
    block::applies(k, spec, x, None).then(|| block::forward(spec, x, stream))
}

/// [`block`] on `[head; tail]`, `head` `(b, q, dim)` and one `tail` `(n, dim)` shared by every
/// batch element (the video decoders' mask tokens): the tail's `ln_1` and q|k|v projection
/// run once, and on AVX-512 its attention among itself too. Reference: the block on the
/// concatenation, to float rounding.
pub fn block_shared_tail(
    k: Kernels,
    spec: &Block<'_>,
    head: &Tensor,
    tail: &Tensor,
) -> Option<Result<Tensor>> {
    block::applies(k, spec, head, Some(tail)).then(|| block::forward_shared_tail(spec, head, tail))
}

/// The perceiver resampler's cross-attention in training, with its key/value projection
/// absorbed into the queries and the attended rows. Reference: `norm_media`, `to_kv` on the
/// concatenated rows and attention, to float rounding.
pub fn media_attention(k: Kernels, args: &MediaAttention<'_>) -> Option<Result<Tensor>> {
    media_attention::media_attention(k, args)
}

/// L_video, the mean over valid timesteps of each timestep's mean squared error, as one node
/// (each timestep summed in f64). Reference: the masked mean of `(pred - target)^2`.
pub fn video_loss(
    k: Kernels,
    pred: &Tensor,
    target: &Tensor,
    mask: &Tensor,
) -> Option<Result<Tensor>> {
    k.apply_to(&[pred, target])
        .then(|| video_loss::video_loss(pred, target, mask))
}

/// GR-1's pixel targets: images `(..., c, h, w)` cut into patches in `(py, px, c)` order and,
/// with `normalize`, each patch normalised with its unbiased deviation, in one parallel pass.
/// Reference: `patchify` then the per-patch normalisation, to float rounding.
pub fn pixel_targets(
    k: Kernels,
    images: &Tensor,
    patch: usize,
    normalize: bool,
) -> Option<Result<Tensor>> {
    (k.set == KernelSet::Fast && images.rank() >= 3)
        .then(|| pixel_targets::pixel_targets(images, patch, normalize))
        .flatten()
}
