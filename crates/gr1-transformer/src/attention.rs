//! Scaled dot-product attention over `(batch, heads, tokens, head_dim)` tensors, the core that
//! the GPT-2 trunk, the ViT blocks, the CLIP text encoder and the perceiver resampler share.

use candle_core::{Result, Tensor};

use crate::norm::softmax_last_dim;

/// What is applied to the attention scores before the softmax.
#[derive(Debug, Clone, Copy, Default)]
pub struct ScoreMask<'a> {
    /// Multiplied into the scores, `0.0` or `1.0`, broadcastable to `(b, h, q, k)`.
    /// GPT-2's causal rule *replaces* future scores by -1e4 (`torch.where(bias, w, -1e4)`):
    /// `w * keep + (1 - keep) * -1e4` is that replacement exactly for finite scores.
    pub keep: Option<&'a Tensor>,
    /// Added to the scores after `keep`, broadcastable to `(b, h, q, k)`.
    pub bias: Option<&'a Tensor>,
}

/// `softmax(q k^T * scale ⊙ keep + bias) v`, then optional dropout on the probabilities.
///
/// # Shapes
/// `q` `(b, h, n_q, d)`, `k` and `v` `(b, h, n_k, d)`; returns `(b, h, n_q, d)`.
pub fn scaled_dot_product(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    scale: f64,
    mask: ScoreMask<'_>,
    dropout: Option<f32>,
) -> Result<Tensor> {
    let mut scores = (q.contiguous()?.matmul(&k.t()?.contiguous()?)? * scale)?;
    if let Some(keep) = mask.keep {
        scores = scores.broadcast_mul(keep)?;
    }
    if let Some(bias) = mask.bias {
        scores = scores.broadcast_add(bias)?;
    }
    let mut probs = softmax_last_dim(&scores)?;
    if let Some(p) = dropout.filter(|p| *p > 0.0) {
        probs = candle_nn::ops::dropout(&probs, p)?;
    }
    probs.matmul(&v.contiguous()?)
}

/// `(b, n, heads * d)` -> `(b, heads, n, d)` with the head-major channel split
/// (channel = head * d + i) that PyTorch's `view(b, n, heads, d).transpose(1, 2)` gives.
pub fn split_heads(xs: &Tensor, heads: usize) -> Result<Tensor> {
    let (b, n, c) = xs.dims3()?;
    xs.reshape((b, n, heads, c / heads))?.transpose(1, 2)
}

/// `(b, heads, n, d)` -> `(b, n, heads * d)`, the inverse of [`split_heads`].
pub fn merge_heads(xs: &Tensor) -> Result<Tensor> {
    let (b, h, n, d) = xs.dims4()?;
    xs.transpose(1, 2)?.reshape((b, n, h * d))
}
