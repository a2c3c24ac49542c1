//! Scaled dot-product attention over `(batch, heads, tokens, head_dim)` tensors, the core that
//! the GPT-2 trunk, the ViT blocks, the CLIP text encoder and the perceiver resampler share.
//!
//! Each function here is candle's differentiable composition; the model reaches gr1's kernels
//! through one call at its top ([`gr1_kernels::attention`] and its siblings: the fused
//! inference kernel, or in training one node that recomputes its probabilities backward),
//! which answers `None` where they do not apply.

use candle_core::{Result, Tensor, D};
use gr1_kernels::{Dropout, Kernels};

pub use gr1_kernels::ScoreMask;

use crate::norm::softmax_last_dim;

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
    dropout: Option<Dropout<'_>>,
    kernels: Kernels,
) -> Result<Tensor> {
    let k_t = k.t()?.contiguous()?;
    let mut scores = (gr1_kernels::matmul(kernels, &q.contiguous()?, &k_t)? * scale)?; // (b, h, n_q, n_k)
    if let Some(keep) = mask.keep {
        scores = scores.broadcast_mul(keep)?;
    }
    if let Some(bias) = mask.bias {
        scores = scores.broadcast_add(bias)?;
    }
    let mut probs = softmax_last_dim(&scores, kernels)?;
    if let Some(d) = dropout.filter(|d| d.p > 0.0) {
        probs = d.stream.dropout(&probs, d.p)?;
    }
    gr1_kernels::matmul(kernels, &probs, &v.contiguous()?)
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
#[allow(clippy::too_many_arguments)]
pub fn multi_head_attention(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    heads: usize,
    scale: f64,
    mask: ScoreMask<'_>,
    dropout: Option<Dropout<'_>>,
    kernels: Kernels,
) -> Result<Tensor> {
    if let Some(out) = gr1_kernels::attention(kernels, q, k, v, heads, scale, mask, dropout) {
        return out;
    }
    let (q, k, v) = (
        split_heads(q, heads)?,
        split_heads(k, heads)?,
        split_heads(v, heads)?,
    );
    merge_heads(&scaled_dot_product(
        &q, &k, &v, scale, mask, dropout, kernels,
    )?)
}

/// [`multi_head_attention`] on one packed `(b, n, 3 * heads * d)` projection (q, k, v in that
/// order along the last dimension): self-attention as GPT-2's `c_attn` and timm's `qkv` give it.
pub fn multi_head_self_attention(
    qkv: &Tensor,
    heads: usize,
    scale: f64,
    mask: ScoreMask<'_>,
    dropout: Option<Dropout<'_>>,
    kernels: Kernels,
) -> Result<Tensor> {
    if let Some(out) = gr1_kernels::self_attention(kernels, qkv, heads, scale, mask, dropout) {
        return out;
    }
    let c = qkv.dim(D::Minus1)? / 3;
    let (q, k, v) = (
        qkv.narrow(2, 0, c)?,
        qkv.narrow(2, c, c)?,
        qkv.narrow(2, 2 * c, c)?,
    );
    multi_head_attention(&q, &k, &v, heads, scale, mask, dropout, kernels)
}

/// [`multi_head_attention`] with keys and values in one packed `(b, n_k, 2 * heads * d)`
/// projection (k, then v, along the last dimension), as the perceiver resampler's `to_kv`
/// gives them.
pub fn multi_head_attention_kv(
    q: &Tensor,
    kv: &Tensor,
    heads: usize,
    scale: f64,
    mask: ScoreMask<'_>,
    dropout: Option<Dropout<'_>>,
    kernels: Kernels,
) -> Result<Tensor> {
    if let Some(out) = gr1_kernels::attention_kv(kernels, q, kv, heads, scale, mask, dropout) {
        return out;
    }
    let c = kv.dim(D::Minus1)? / 2;
    let (k, v) = (kv.narrow(2, 0, c)?, kv.narrow(2, c, c)?);
    multi_head_attention(q, &k, &v, heads, scale, mask, dropout, kernels)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};
    use gr1_kernels::DropoutStream;
    use gr1_testkit::max_abs_diff;

    fn rand(shape: &[usize], seed: usize) -> Tensor {
        let n: usize = shape.iter().product();
        let v: Vec<f32> = (0..n)
            .map(|i| (((i + seed * 7919) * 2654435761 % 1000) as f32 / 500.0 - 1.0) * 1.5)
            .collect();
        Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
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
                let fast =
                    multi_head_attention(&q, &k, &v, h, scale, mask, None, Kernels::FAST).unwrap();
                let want = multi_head_attention(&q, &k, &v, h, scale, mask, None, Kernels::CANDLE)
                    .unwrap();
                let diff = max_abs_diff(&fast, &want);
                assert!(diff < 1e-5, "{b} {nq} {nk} {h} {d}: {diff}");
            }
        }
    }

    /// In training (tracked inputs, a causal keep, a bias and dropout), gr1's attention node
    /// and candle's composition give the same output and gradients to float rounding, from
    /// dropout streams of the same seed; self-attention and the packed k|v alike.
    #[test]
    fn training_attention_matches_the_composition() {
        let (b, h, n, nk, d) = (2, 3, 7, 11, 5);
        let c = h * d;
        let keep = Tensor::from_vec(
            (0..n * nk)
                .map(|i| if i % nk <= i / nk + 4 { 1f32 } else { 0.0 })
                .collect(),
            (n, nk),
            &Device::Cpu,
        )
        .unwrap();
        let bias = rand(&[b, 1, n, nk], 6);
        let mask = ScoreMask {
            keep: Some(&keep),
            bias: Some(&bias),
        };
        let scale = 1.0 / (d as f64).sqrt();
        let q = Var::from_tensor(&rand(&[b, n, c], 2)).unwrap();
        let kv = Var::from_tensor(&rand(&[b, nk, 2 * c], 3)).unwrap();
        let weights = rand(&[b, n, c], 11);
        let run = |k: Kernels| {
            let stream = DropoutStream::new(9);
            let drop = Some(Dropout::new(0.3, &stream));
            let out =
                multi_head_attention_kv(q.as_tensor(), kv.as_tensor(), h, scale, mask, drop, k)
                    .unwrap();
            let g = out
                .mul(&weights)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            (out, g)
        };
        let ((out, g), (out_ref, g_ref)) = (run(Kernels::FAST), run(Kernels::CANDLE));
        assert!(max_abs_diff(&out, &out_ref) < 1e-5, "output");
        gr1_testkit::assert_grads_agree(&g, &g_ref, &[("q", &q), ("kv", &kv)], 1e-5);
    }
}
