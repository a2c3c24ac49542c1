//! Scaled dot-product attention over `(batch, heads, tokens, head_dim)` tensors, the core that
//! the GPT-2 trunk, the ViT blocks, the CLIP text encoder and the perceiver resampler share.

use std::sync::{Arc, Mutex};

use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Storage, Tensor, D};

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
/// When `q`, `k` or `v` take part in a gradient graph (training) on the CPU in f32, with the fast
/// kernels on and constant masks, this is one graph node with its own backward pass
/// ([`RecomputedAttention`]): it keeps q, k, v and the dropout mask and recomputes the
/// probabilities in the backward pass, where the composition keeps every intermediate (scores,
/// masked scores, the softmax's parts, the dropped probabilities: about eight `(b, h, n_q, n_k)`
/// tensors per attention). Otherwise the differentiable composition runs.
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
    let inputs = [q, k, v];
    let recompute = crate::kernels::fast_f32_cpu(&inputs)
        && inputs.iter().any(|t| t.track_op())
        && ![mask.keep, mask.bias]
            .iter()
            .flatten()
            .any(|t| t.track_op());
    if recompute {
        return RecomputedAttention::new(scale, mask).apply(q, k, v, dropout);
    }
    let mut probs = probabilities(q, k, scale, mask)?;
    if let Some(p) = dropout.filter(|p| *p > 0.0) {
        probs = crate::dropout::dropout(&probs, p)?;
    }
    probs.matmul(&v.contiguous()?)
}

/// `softmax(q k^T * scale ⊙ keep + bias)`, `(b, h, n_q, n_k)`.
fn probabilities(q: &Tensor, k: &Tensor, scale: f64, mask: ScoreMask<'_>) -> Result<Tensor> {
    let mut scores = (q.contiguous()?.matmul(&k.t()?.contiguous()?)? * scale)?;
    if let Some(keep) = mask.keep {
        scores = scores.broadcast_mul(keep)?;
    }
    if let Some(bias) = mask.bias {
        scores = scores.broadcast_add(bias)?;
    }
    softmax_last_dim(&scores)
}

/// Attention as one autograd node: the forward pass runs on detached inputs (so the fast
/// softmax applies and no intermediate is kept), the backward pass recomputes the
/// probabilities `P` from q and k and applies, with `D` the dropout mask and `G` the output's
/// gradient: `dV = (P D)^T G`, `dP = (G V^T) D`, `dS = P (dP - rowsum(dP P))`,
/// `dQ = dS ⊙ keep * scale K`, `dK = (dS ⊙ keep * scale)^T Q`.
struct RecomputedAttention {
    scale: f64,
    keep: Option<Tensor>,
    bias: Option<Tensor>,
    /// The dropout mask (0 or `1 / (1 - p)`), drawn where the composition would draw it.
    drop: Option<Tensor>,
    /// The forward result, computed before the op is applied and handed over once.
    out: Mutex<Option<Tensor>>,
}

impl RecomputedAttention {
    fn new(scale: f64, mask: ScoreMask<'_>) -> Self {
        Self {
            scale,
            keep: mask.keep.cloned(),
            bias: mask.bias.cloned(),
            drop: None,
            out: Mutex::new(None),
        }
    }

    /// Computes the result on detached inputs, then applies the op to `q`, `k`, `v`.
    fn apply(mut self, q: &Tensor, k: &Tensor, v: &Tensor, dropout: Option<f32>) -> Result<Tensor> {
        let (q0, k0, v0) = (q.detach(), k.detach(), v.detach());
        let mut probs = self.probabilities(&q0, &k0)?;
        if let Some(p) = dropout {
            self.drop = crate::dropout::mask(probs.shape(), p, probs.device())?;
        }
        if let Some(d) = &self.drop {
            probs = probs.mul(d)?;
        }
        let out = probs.matmul(&v0.contiguous()?)?;
        drop(probs);
        self.out = Mutex::new(Some(out));
        q.apply_op3_arc(k, v, Arc::new(Box::new(self)))
    }

    fn probabilities(&self, q: &Tensor, k: &Tensor) -> Result<Tensor> {
        let mask = ScoreMask {
            keep: self.keep.as_ref(),
            bias: self.bias.as_ref(),
        };
        probabilities(q, k, self.scale, mask)
    }
}

impl CustomOp3 for RecomputedAttention {
    fn name(&self) -> &'static str {
        "gr1-recomputed-attention"
    }

    fn cpu_fwd(
        &self,
        _: &CpuStorage,
        _: &Layout,
        _: &CpuStorage,
        _: &Layout,
        _: &CpuStorage,
        _: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let out = self.out.lock().expect("unpoisoned").take();
        let out = out.ok_or_else(|| candle_core::Error::Msg("attention applied twice".into()))?;
        let (storage, layout) = out.storage_and_layout();
        match &*storage {
            Storage::Cpu(s) if layout.is_contiguous() && layout.start_offset() == 0 => {
                Ok((s.clone(), layout.shape().clone()))
            }
            _ => candle_core::bail!("attention: expected a contiguous CPU result"),
        }
    }

    fn bwd(
        &self,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (q, k, v) = (
            q.detach().contiguous()?,
            k.detach().contiguous()?,
            v.detach().contiguous()?,
        );
        let g = grad.detach().contiguous()?;
        let p = self.probabilities(&q, &k)?;
        let (dv, dp) = match &self.drop {
            Some(d) => (p.mul(d)?.t()?.matmul(&g)?, g.matmul(&v.t()?)?.mul(d)?),
            None => (p.t()?.matmul(&g)?, g.matmul(&v.t()?)?),
        };
        let row = dp.mul(&p)?.sum_keepdim(D::Minus1)?;
        let mut ds = p.mul(&dp.broadcast_sub(&row)?)?;
        if let Some(keep) = &self.keep {
            ds = ds.broadcast_mul(keep)?;
        }
        let ds = (ds * self.scale)?;
        let dq = ds.matmul(&k)?;
        let dk = ds.t()?.matmul(&q)?;
        Ok((Some(dq), Some(dk), Some(dv)))
    }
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

    fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
        let d = (a - b).and_then(|d| d.abs()?.max_all()?.to_scalar::<f32>());
        d.unwrap()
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
                let diff = max_abs_diff(&fast, &want);
                assert!(diff < 1e-5, "{b} {nq} {nk} {h} {d}: {diff}");
            }
        }
    }

    /// Sum of `out * w` for a fixed weighting `w`, so every output element gets its own gradient.
    fn weighted_sum(out: &Tensor) -> Tensor {
        let w = rand(out.dims(), 11);
        out.mul(&w).unwrap().sum_all().unwrap()
    }

    #[test]
    fn recomputed_attention_matches_the_composition_and_its_gradients() {
        use candle_core::Var;
        let (b, h, nq, nk, d) = (2, 3, 7, 11, 5);
        let keep = Tensor::from_vec(
            (0..nq * nk)
                .map(|i| if i % nk <= i / nk + 4 { 1f32 } else { 0.0 })
                .collect(),
            (nq, nk),
            &Device::Cpu,
        )
        .unwrap();
        let bias = rand(&[b, 1, nq, nk], 5);
        let mask = ScoreMask {
            keep: Some(&keep),
            bias: Some(&bias),
        };
        let scale = 1.0 / (d as f64).sqrt();
        for dropout in [None, Some(0.3)] {
            let q = Var::from_tensor(&rand(&[b, h, nq, d], 1)).unwrap();
            let k = Var::from_tensor(&rand(&[b, h, nk, d], 2)).unwrap();
            // A transposed view, as split_heads passes them.
            let v = Var::from_tensor(&rand(&[b, nk, h, d], 3)).unwrap();
            let vt = v.as_tensor().transpose(1, 2).unwrap();
            set_kernel_set(KernelSet::Fast);
            crate::dropout::set_seed(9);
            let fused = scaled_dot_product(q.as_tensor(), k.as_tensor(), &vt, scale, mask, dropout)
                .unwrap();
            // The composition, built directly: every op is an autograd node.
            crate::dropout::set_seed(9);
            let mut probs = probabilities(q.as_tensor(), k.as_tensor(), scale, mask).unwrap();
            if let Some(p) = dropout {
                probs = crate::dropout::dropout(&probs, p).unwrap();
            }
            let composed = probs.matmul(&vt.contiguous().unwrap()).unwrap();
            assert!(max_abs_diff(&fused, &composed) < 1e-5, "{dropout:?}");
            let gf = weighted_sum(&fused).backward().unwrap();
            let gc = weighted_sum(&composed).backward().unwrap();
            for (name, var) in [("q", &q), ("k", &k), ("v", &v)] {
                let (a, c) = (gf.get(var).unwrap(), gc.get(var).unwrap());
                let size = max_abs_diff(c, &c.zeros_like().unwrap());
                assert!(size > 1e-3, "{name}: the gradient is not trivially zero");
                let diff = max_abs_diff(a, c);
                assert!(diff < 1e-5, "{name} {dropout:?}: {diff}");
            }
        }
    }
}
