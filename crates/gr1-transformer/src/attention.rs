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
        probs = crate::dropout::dropout(&probs, p)?;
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

/// Multi-head attention on packed projections: `q` `(b, n_q, heads * d)`, `k` and `v`
/// `(b, n_k, heads * d)` (channel = head * d + i) -> `(b, n_q, heads * d)`.
///
/// Uses the fused kernel of [`crate::kernels::attention`] for f32 CPU inference and the
/// differentiable composition ([`split_heads`], [`scaled_dot_product`], [`merge_heads`]) when
/// gradients are tracked, dropout is on, or the fast kernels are switched off.
pub fn multi_head_attention(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    heads: usize,
    scale: f64,
    mask: ScoreMask<'_>,
    dropout: Option<f32>,
) -> Result<Tensor> {
    let no_dropout = dropout.is_none_or(|p| p <= 0.0);
    let tracked = [Some(q), Some(k), Some(v), mask.keep, mask.bias]
        .iter()
        .flatten()
        .any(|t| t.track_op());
    if no_dropout && !tracked && crate::kernels::kernel_set() == crate::kernels::KernelSet::Fast {
        if let Some(out) =
            crate::kernels::attention::attention(q, k, v, heads, scale, mask.keep, mask.bias)
        {
            return out;
        }
    }
    let (q, k, v) = (
        split_heads(q, heads)?,
        split_heads(k, heads)?,
        split_heads(v, heads)?,
    );
    merge_heads(&scaled_dot_product(&q, &k, &v, scale, mask, dropout)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::{set_kernel_set, KernelSet};
    use candle_core::Device;

    fn rand(shape: &[usize], seed: usize) -> Tensor {
        let n: usize = shape.iter().product();
        let v: Vec<f32> = (0..n)
            .map(|i| (((i + seed * 7919) * 2654435761 % 1000) as f32 / 500.0 - 1.0) * 1.5)
            .collect();
        Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
    }

    fn reference(
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        h: usize,
        scale: f64,
        mask: ScoreMask<'_>,
    ) -> Tensor {
        let (q, k, v) = (
            split_heads(q, h).unwrap(),
            split_heads(k, h).unwrap(),
            split_heads(v, h).unwrap(),
        );
        merge_heads(&scaled_dot_product(&q, &k, &v, scale, mask, None).unwrap()).unwrap()
    }

    #[test]
    fn fused_attention_matches_the_reference_on_odd_sizes() {
        // (batch, queries, keys, heads, head dim), including one row and non-multiples of 16.
        for &(b, nq, nk, h, d) in &[
            (1, 1, 1, 1, 1),
            (2, 7, 13, 3, 5),
            (1, 197, 197, 2, 64),
            (3, 9, 205, 4, 16),
        ] {
            let qkv = rand(&[b, nq, 3 * h * d], nq);
            let q = qkv.narrow(2, 0, h * d).unwrap(); // a strided view, as the model passes it
            let k = rand(&[b, nk, h * d], 2);
            let v = rand(&[b, nk, h * d], 3);
            let keep = Tensor::from_vec(
                (0..nq * nk)
                    .map(|i| {
                        if i % nk <= i / nk + nk.saturating_sub(nq) {
                            1f32
                        } else {
                            0.0
                        }
                    })
                    .collect(),
                (nq, nk),
                &Device::Cpu,
            )
            .unwrap();
            let bias = rand(&[b, 1, nq, nk], 5);
            for mask in [
                ScoreMask::default(),
                ScoreMask {
                    keep: Some(&keep),
                    bias: Some(&bias),
                },
                ScoreMask {
                    keep: None,
                    bias: Some(&keep),
                },
            ] {
                let scale = 1.0 / (d as f64).sqrt();
                set_kernel_set(KernelSet::Fast);
                let fast = multi_head_attention(&q, &k, &v, h, scale, mask, None).unwrap();
                let want = reference(&q, &k, &v, h, scale, mask);
                let diff = (fast - want)
                    .unwrap()
                    .abs()
                    .unwrap()
                    .flatten_all()
                    .unwrap()
                    .max(0)
                    .unwrap();
                assert!(
                    diff.to_scalar::<f32>().unwrap() < 1e-5,
                    "{b} {nq} {nk} {h} {d}: {diff}"
                );
            }
        }
    }
}
