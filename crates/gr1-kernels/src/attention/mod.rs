//! Multi-head attention on packed projections: the fused inference kernel ([`fused`]) and,
//! for training, one autograd node that recomputes its probabilities backward
//! ([`RecomputedAttention`]), with the keys no query sees dropped first ([`live_keys`]) and
//! the video decoders' shared mask tokens taken once ([`shared_tail`]).

pub(crate) mod fused;
mod live_keys;
pub(crate) mod shared_tail;

use std::sync::Arc;

use candle_core::{CpuStorage, CustomOp1, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor, D};

use crate::dropout::Dropout;
use crate::util::Pending;
use crate::Kernels;
use live_keys::LiveKeys;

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

/// `softmax(q k^T * scale ⊙ keep + bias)`, `(b, h, n_q, n_k)`, of head-split detached tensors.
fn probabilities(q: &Tensor, k: &Tensor, scale: f64, mask: ScoreMask<'_>) -> Result<Tensor> {
    let mut scores = (q.contiguous()?.matmul(&k.t()?.contiguous()?)? * scale)?;
    if let Some(keep) = mask.keep {
        scores = scores.broadcast_mul(keep)?;
    }
    if let Some(bias) = mask.bias {
        scores = scores.broadcast_add(bias)?;
    }
    // The node's chunks run on detached f32 CPU tensors: gr1's softmax kernel.
    crate::elementwise::softmax_last_dim(&scores)
}

/// Score elements `(heads * n_q * n_k)` of one chunk of the batch that the recomputed
/// attention materialises at a time (16 MiB of f32).
const CHUNK_SCORES: usize = 1 << 22;

/// Attention on packed `(b, n, heads * d)` projections as one autograd node. The forward pass
/// runs on detached inputs (the fused kernel without dropout, else the composition over chunks
/// of the batch), so nothing of it is kept. The node keeps q, k, v (views of the projections,
/// not head-split copies) and the dropout mask as bytes; its backward pass recomputes the
/// probabilities `P` chunk by chunk of the batch and applies, with `D` the dropout mask and
/// `G` the output's gradient: `dV = (P D)^T G`, `dP = (G V^T) D`, `dS = P (dP - rowsum(dP P))`,
/// `dQ = dS ⊙ keep * scale K`, `dK = (dS ⊙ keep * scale)^T Q`. The composition keeps about
/// eight `(b, h, n_q, n_k)` tensors per attention and head-split copies of q, k, v and of the
/// output.
///
/// As a [`CustomOp3`] it takes q, k and v; as a [`CustomOp1`] it takes the packed `(b, n, 3 c)`
/// projection of self-attention (GPT-2's `c_attn`, timm's `qkv`), whose gradient it then
/// returns in one piece.
pub(crate) struct RecomputedAttention {
    heads: usize,
    scale: f64,
    keep: Option<Tensor>,
    bias: Option<Tensor>,
    /// The dropout mask as 0/1 bytes `(b, h, n_q, n_k)` and the factor of the kept elements
    /// (`1 / (1 - p)`), drawn where the composition would draw its f32 mask.
    drop: Option<(Tensor, f64)>,
    /// The forward result, computed before the op is applied and handed over once.
    out: Pending,
    /// [`CHUNK_SCORES`], smaller in tests.
    chunk_scores: usize,
    /// Whether the fused kernels may run (the composition over chunks otherwise; tests).
    fused: bool,
    /// The keys no query sees, dropped ([`LiveKeys`]): then `keep` and `bias` are restricted
    /// to the live keys, and so is the dropout mask.
    live: Option<LiveKeys>,
}

/// `t` restricted to batch elements `[start, start + len)` when it has a batch dimension of
/// `b` (rank 4), else `t` itself (it broadcasts over the batch).
fn batch_chunk(t: &Tensor, b: usize, start: usize, len: usize) -> Result<Tensor> {
    if t.rank() == 4 && t.dim(0)? == b {
        t.narrow(0, start, len)
    } else {
        Ok(t.clone())
    }
}

/// The two `(b, n, c)` halves of a packed `(b, n, 2 c)` key|value projection.
fn halves(kv: &Tensor) -> Result<(Tensor, Tensor)> {
    let c = kv.dim(D::Minus1)? / 2;
    Ok((kv.narrow(2, 0, c)?, kv.narrow(2, c, c)?))
}

/// The signature of [`fused::attention_backward`] and its packed form.
type BackwardKernel<R> = fn(
    (&Tensor, &Tensor, &Tensor),
    &Tensor,
    usize,
    f64,
    (Option<&Tensor>, Option<&Tensor>),
    Option<fused::DropMask<'_>>,
) -> Option<Result<R>>;

/// The three `(b, n, c)` thirds of a packed `(b, n, 3 c)` projection.
fn thirds(qkv: &Tensor) -> Result<(Tensor, Tensor, Tensor)> {
    let c = qkv.dim(D::Minus1)? / 3;
    Ok((
        qkv.narrow(2, 0, c)?,
        qkv.narrow(2, c, c)?,
        qkv.narrow(2, 2 * c, c)?,
    ))
}

impl RecomputedAttention {
    fn new(heads: usize, scale: f64, mask: ScoreMask<'_>) -> Self {
        Self {
            heads,
            scale,
            keep: mask.keep.cloned(),
            bias: mask.bias.cloned(),
            drop: None,
            out: Pending::none(),
            chunk_scores: CHUNK_SCORES,
            fused: true,
            live: None,
        }
    }

    /// The node over `q`, `k`, `v`.
    fn apply3(
        mut self,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        dropout: Option<Dropout<'_>>,
    ) -> Result<Tensor> {
        self.prepare(&q.detach(), &k.detach(), &v.detach(), dropout)?;
        q.apply_op3_arc(k, v, Arc::new(Box::new(self)))
    }

    /// The node over `q` and a packed `(b, n_k, 2 c)` key|value projection.
    fn apply_q_kv(
        mut self,
        q: &Tensor,
        kv: &Tensor,
        dropout: Option<Dropout<'_>>,
    ) -> Result<Tensor> {
        let (k, v) = halves(&kv.detach())?;
        self.prepare(&q.detach(), &k, &v, dropout)?;
        q.apply_op2_arc(kv, Arc::new(Box::new(self)))
    }

    /// Self-attention on a packed `(b, n, 3 c)` projection for an op that records its own
    /// backward pass ([`crate::fused_block`]): the result for the detached `qkv` (the dropout
    /// mask drawn as [`multi_head_self_attention`] draws it), and the state that
    /// [`Self::packed_grads`] takes.
    pub(crate) fn prepared_self(
        qkv: &Tensor,
        heads: usize,
        scale: f64,
        mask: ScoreMask<'_>,
        dropout: Option<Dropout<'_>>,
    ) -> Result<(Self, Tensor)> {
        let mut op = Self::new(heads, scale, mask);
        op.prepare_self(qkv, dropout.filter(|d| d.p > 0.0))?;
        let out = op.out.take_tensor("attention", qkv.device())?;
        Ok((op, out))
    }

    /// [`Self::prepare`] for a self-attention on the packed `qkv`, on its live keys only where
    /// some keys are masked for every query ([`LiveKeys`]).
    fn prepare_self(&mut self, qkv: &Tensor, dropout: Option<Dropout<'_>>) -> Result<()> {
        let (q, k, v) = thirds(&qkv.detach())?;
        let live = if self.drops_keys(&q) {
            let masks = (self.keep.as_ref(), self.bias.as_ref());
            LiveKeys::find(&q, &k, self.heads, self.scale, masks)?
        } else {
            None
        };
        match live {
            Some(live) => {
                let (k, v) = (live.select(&k)?, live.select(&v)?);
                (self.keep, self.bias) = (live.keep.clone(), live.bias.clone());
                self.live = Some(live);
                self.prepare(&q, &k, &v, dropout)
            }
            None => self.prepare(&q, &k, &v, dropout),
        }
    }

    /// Whether keys no query sees are dropped: with gr1's kernels on f32 CPU tensors (the
    /// fused kernels' domain; not in the tests that compare against the full keys).
    fn drops_keys(&self, q: &Tensor) -> bool {
        #[cfg(test)]
        if tests::KEEP_ALL_KEYS.with(|c| c.get()) {
            return false;
        }
        self.fused && q.dtype() == candle_core::DType::F32 && q.device().is_cpu()
    }

    /// The gradient of the packed projection `qkv` for the output's gradient `grad`.
    pub(crate) fn packed_grads(&self, qkv: &Tensor, grad: &Tensor) -> Result<Tensor> {
        let (q, k, v) = thirds(&qkv.detach())?;
        let g = grad.detach();
        if let Some(live) = &self.live {
            // The dropped keys' probabilities are exactly 0, and so are their gradients.
            let [dq, dk, dv] = self.grads(&q, &live.select(&k)?, &live.select(&v)?, &g)?;
            return live.packed_grad(&dq, &dk, &dv);
        }
        let fused = self.fused_backward(fused::attention_backward_packed, (&q, &k, &v), &g);
        if let Some(packed) = fused {
            return packed;
        }
        let [dq, dk, dv] = self.grads(&q, &k, &v, &g)?;
        Tensor::cat(&[dq, dk, dv], 2)
    }

    /// The node over a packed `(b, n, 3 c)` self-attention projection.
    fn apply1(mut self, qkv: &Tensor, dropout: Option<Dropout<'_>>) -> Result<Tensor> {
        self.prepare_self(qkv, dropout)?;
        qkv.apply_op1_arc(Arc::new(Box::new(self)))
    }

    /// Draws the dropout mask and computes the result for the detached `q`, `k`, `v`.
    fn prepare(
        &mut self,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        dropout: Option<Dropout<'_>>,
    ) -> Result<()> {
        let (b, nq, _) = q.dims3()?;
        let nk = k.dim(1)?;
        if let Some(d) = dropout {
            let shape = candle_core::Shape::from((b, self.heads, nq, nk));
            self.drop = d.stream.mask_bytes(&shape, d.p, q.device())?;
        }
        let fused = self.with_drop_bytes(|drop| {
            fused::attention_with_dropout(
                q,
                k,
                v,
                self.heads,
                self.scale,
                (self.keep.as_ref(), self.bias.as_ref()),
                drop,
            )
        });
        let out = match fused {
            Some(out) => out?,
            None => self
                .over_chunks(q, k, v, None, |c, qs, ks, vs, _| {
                    let mut p = c.probabilities(qs, ks)?;
                    if let Some(d) = c.drop_mask()? {
                        p = p.mul(&d)?;
                    }
                    Ok(vec![merge_heads(&p.matmul(vs)?)?])
                })?
                .remove(0),
        };
        self.out = Pending::tensor(out);
        Ok(())
    }

    /// Runs `f` on head-split copies of consecutive chunks of the batch (and `self` restricted
    /// to that chunk: masks and dropout), concatenating each of its results over the chunks.
    #[allow(clippy::type_complexity)]
    fn over_chunks(
        &self,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        g: Option<&Tensor>,
        f: impl Fn(&Self, &Tensor, &Tensor, &Tensor, Option<&Tensor>) -> Result<Vec<Tensor>>,
    ) -> Result<Vec<Tensor>> {
        let (b, nq, _) = q.dims3()?;
        let nk = k.dim(1)?;
        let per_item = (self.heads * nq * nk).max(1);
        let chunk = (self.chunk_scores / per_item).clamp(1, b.max(1));
        let split = |t: &Tensor, s: usize, len: usize| -> Result<Tensor> {
            split_heads(&t.narrow(0, s, len)?, self.heads)?.contiguous()
        };
        let mut parts: Vec<Vec<Tensor>> = Vec::new();
        for s in (0..b).step_by(chunk) {
            let len = chunk.min(b - s);
            let part = Self {
                heads: self.heads,
                scale: self.scale,
                keep: self
                    .keep
                    .as_ref()
                    .map(|t| batch_chunk(t, b, s, len))
                    .transpose()?,
                bias: self
                    .bias
                    .as_ref()
                    .map(|t| batch_chunk(t, b, s, len))
                    .transpose()?,
                drop: match &self.drop {
                    Some((m, factor)) => Some((m.narrow(0, s, len)?, *factor)),
                    None => None,
                },
                out: Pending::none(),
                chunk_scores: self.chunk_scores,
                fused: false,
                live: None,
            };
            let gs = g.map(|g| split(g, s, len)).transpose()?;
            let out = f(
                &part,
                &split(q, s, len)?,
                &split(k, s, len)?,
                &split(v, s, len)?,
                gs.as_ref(),
            )?;
            for (i, t) in out.into_iter().enumerate() {
                if parts.len() <= i {
                    parts.push(Vec::new());
                }
                parts[i].push(t);
            }
        }
        parts
            .into_iter()
            .map(|p| {
                if p.len() == 1 {
                    Ok(p[0].clone())
                } else {
                    Tensor::cat(&p, 0)
                }
            })
            .collect()
    }

    fn probabilities(&self, q: &Tensor, k: &Tensor) -> Result<Tensor> {
        let mask = ScoreMask {
            keep: self.keep.as_ref(),
            bias: self.bias.as_ref(),
        };
        probabilities(q, k, self.scale, mask)
    }

    /// The f32 dropout mask (0 or `1 / (1 - p)`).
    fn drop_mask(&self) -> Result<Option<Tensor>> {
        self.drop
            .as_ref()
            .map(|(m, factor)| m.to_dtype(candle_core::DType::F32)?.affine(*factor, 0.0))
            .transpose()
    }

    /// Runs a fused kernel with the dropout mask's bytes; None (the caller then composes) when
    /// the fast kernels are off or the mask is not a contiguous CPU byte tensor.
    fn with_drop_bytes<R>(
        &self,
        f: impl FnOnce(Option<fused::DropMask<'_>>) -> Option<R>,
    ) -> Option<R> {
        use fused::{u8_data, u8_slice};
        if !self.fused {
            return None;
        }
        match &self.drop {
            None => f(None),
            Some((m, factor)) => {
                let (s, a, b) = u8_data(m)?;
                f(Some((u8_slice(&s, a, b), *factor as f32)))
            }
        }
    }

    /// One of the fused backward kernels on this node's heads, masks and dropout mask; None
    /// where they do not apply.
    fn fused_backward<R>(
        &self,
        kernel: BackwardKernel<R>,
        qkv: (&Tensor, &Tensor, &Tensor),
        g: &Tensor,
    ) -> Option<Result<R>> {
        let masks = (self.keep.as_ref(), self.bias.as_ref());
        self.with_drop_bytes(|drop| kernel(qkv, g, self.heads, self.scale, masks, drop))
    }

    /// `(dq, dk, dv)`, each in the packed `(b, n, c)` layout of its input: the fused kernel
    /// where it applies, else the composition over chunks of the batch.
    fn grads(&self, q: &Tensor, k: &Tensor, v: &Tensor, grad: &Tensor) -> Result<[Tensor; 3]> {
        let (q, k, v, g) = (q.detach(), k.detach(), v.detach(), grad.detach());
        let fused = self.fused_backward(fused::attention_backward, (&q, &k, &v), &g);
        if let Some(grads) = fused {
            return grads;
        }
        let mut out = self.over_chunks(&q, &k, &v, Some(&g), |c, q, k, v, g| {
            let g = g.expect("the output's gradient");
            let p = c.probabilities(q, k)?;
            let (dv, dp) = match c.drop_mask()? {
                Some(d) => (p.mul(&d)?.t()?.matmul(g)?, g.matmul(&v.t()?)?.mul(&d)?),
                None => (p.t()?.matmul(g)?, g.matmul(&v.t()?)?),
            };
            let row = dp.mul(&p)?.sum_keepdim(D::Minus1)?;
            let mut ds = p.mul(&dp.broadcast_sub(&row)?)?;
            if let Some(keep) = &c.keep {
                ds = ds.broadcast_mul(keep)?;
            }
            let ds = (ds * c.scale)?;
            let dq = ds.matmul(k)?;
            let dk = ds.t()?.matmul(q)?;
            Ok(vec![
                merge_heads(&dq)?,
                merge_heads(&dk)?,
                merge_heads(&dv)?,
            ])
        })?;
        let dv = out.pop().expect("three gradients");
        let dk = out.pop().expect("three gradients");
        let dq = out.pop().expect("three gradients");
        Ok([dq, dk, dv])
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
        self.out.take("attention")
    }

    fn bwd(
        &self,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let [dq, dk, dv] = self.grads(q, k, v, grad)?;
        Ok((Some(dq), Some(dk), Some(dv)))
    }
}

impl CustomOp1 for RecomputedAttention {
    fn name(&self) -> &'static str {
        "gr1-recomputed-self-attention"
    }

    fn cpu_fwd(&self, _: &CpuStorage, _: &Layout) -> Result<(CpuStorage, Shape)> {
        self.out.take("attention")
    }

    fn bwd(&self, qkv: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(self.packed_grads(qkv, grad)?))
    }
}

impl CustomOp2 for RecomputedAttention {
    fn name(&self) -> &'static str {
        "gr1-recomputed-cross-attention"
    }

    fn cpu_fwd(
        &self,
        _: &CpuStorage,
        _: &Layout,
        _: &CpuStorage,
        _: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        self.out.take("attention")
    }

    fn bwd(
        &self,
        q: &Tensor,
        kv: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (k, v) = halves(&kv.detach())?;
        let (q, g) = (q.detach(), grad.detach());
        let fused = self.fused_backward(fused::attention_backward_kv, (&q, &k, &v), &g);
        if let Some(grads) = fused {
            let [dq, dkv] = grads?;
            return Ok((Some(dq), Some(dkv)));
        }
        let [dq, dk, dv] = self.grads(&q, &k, &v, &g)?;
        Ok((Some(dq), Some(Tensor::cat(&[dk, dv], 2)?)))
    }
}

/// `(b, n, heads * d)` -> `(b, heads, n, d)`, the head-major channel split.
fn split_heads(xs: &Tensor, heads: usize) -> Result<Tensor> {
    let (b, n, c) = xs.dims3()?;
    xs.reshape((b, n, heads, c / heads))?.transpose(1, 2)
}

/// `(b, heads, n, d)` -> `(b, n, heads * d)`, the inverse of [`split_heads`].
fn merge_heads(xs: &Tensor) -> Result<Tensor> {
    let (b, h, n, d) = xs.dims4()?;
    xs.transpose(1, 2)?.reshape((b, n, h * d))
}

/// Whether attention over these inputs runs as [`RecomputedAttention`]: f32 CPU tensors with
/// gr1's kernels, some of q, k, v tracking gradients, the masks constant.
fn recompute(k: Kernels, inputs: &[&Tensor], mask: ScoreMask<'_>) -> bool {
    k.apply_to(inputs)
        && inputs.iter().any(|t| t.track_op())
        && ![mask.keep, mask.bias]
            .iter()
            .flatten()
            .any(|t| t.track_op())
}

/// [`crate::attention`]: the fused kernel for f32 CPU inference without dropout, one
/// [`RecomputedAttention`] node in training, None otherwise.
#[allow(clippy::too_many_arguments)]
pub(crate) fn attention(
    k: Kernels,
    q: &Tensor,
    keys: &Tensor,
    v: &Tensor,
    heads: usize,
    scale: f64,
    mask: ScoreMask<'_>,
    dropout: Option<Dropout<'_>>,
) -> Option<Result<Tensor>> {
    let dropout = dropout.filter(|d| d.p > 0.0);
    let tracked = [Some(q), Some(keys), Some(v), mask.keep, mask.bias]
        .iter()
        .flatten()
        .any(|t| t.track_op());
    if dropout.is_none() && !tracked && k.set == crate::KernelSet::Fast {
        if let Some(out) = fused::attention(q, keys, v, heads, scale, mask.keep, mask.bias) {
            return Some(out);
        }
    }
    recompute(k, &[q, keys, v], mask)
        .then(|| RecomputedAttention::new(heads, scale, mask).apply3(q, keys, v, dropout))
}

/// [`crate::self_attention`].
pub(crate) fn self_attention(
    k: Kernels,
    qkv: &Tensor,
    heads: usize,
    scale: f64,
    mask: ScoreMask<'_>,
    dropout: Option<Dropout<'_>>,
) -> Option<Result<Tensor>> {
    if recompute(k, &[qkv], mask) {
        let op = RecomputedAttention::new(heads, scale, mask);
        return Some(op.apply1(qkv, dropout.filter(|d| d.p > 0.0)));
    }
    match thirds(qkv) {
        Ok((q, keys, v)) => attention(k, &q, &keys, &v, heads, scale, mask, dropout),
        Err(e) => Some(Err(e)),
    }
}

/// [`crate::attention_kv`].
pub(crate) fn attention_kv(
    k: Kernels,
    q: &Tensor,
    kv: &Tensor,
    heads: usize,
    scale: f64,
    mask: ScoreMask<'_>,
    dropout: Option<Dropout<'_>>,
) -> Option<Result<Tensor>> {
    if recompute(k, &[q, kv], mask) {
        let op = RecomputedAttention::new(heads, scale, mask);
        return Some(op.apply_q_kv(q, kv, dropout.filter(|d| d.p > 0.0)));
    }
    match halves(kv) {
        Ok((keys, v)) => attention(k, q, &keys, &v, heads, scale, mask, dropout),
        Err(e) => Some(Err(e)),
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::DropoutStream;
    use candle_core::Device;
    use gr1_testkit::max_abs_diff;

    thread_local! {
        /// Set: self-attention keeps every key (to compare against dropping the dead ones).
        /// A test knob only, per thread so that the tests beside it keep dropping them.
        pub(crate) static KEEP_ALL_KEYS: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
    }

    fn rand(shape: &[usize], seed: usize) -> Tensor {
        let n: usize = shape.iter().product();
        let v: Vec<f32> = (0..n)
            .map(|i| (((i + seed * 7919) * 2654435761 % 1000) as f32 / 500.0 - 1.0) * 1.5)
            .collect();
        Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
    }

    /// The reference: candle's differentiable composition over head-split tensors, the
    /// dropout mask the f32 one drawn from the same stream.
    fn composed(
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        h: usize,
        scale: f64,
        mask: ScoreMask<'_>,
        dropout: Option<Dropout<'_>>,
    ) -> Result<Tensor> {
        let (q, k, v) = (split_heads(q, h)?, split_heads(k, h)?, split_heads(v, h)?);
        let mut scores = (q.contiguous()?.matmul(&k.t()?.contiguous()?)? * scale)?;
        if let Some(keep) = mask.keep {
            scores = scores.broadcast_mul(keep)?;
        }
        if let Some(bias) = mask.bias {
            scores = scores.broadcast_add(bias)?;
        }
        let mut probs = candle_nn::ops::softmax(&scores, D::Minus1)?;
        if let Some(d) = dropout {
            probs = d.stream.dropout(&probs, d.p)?;
        }
        merge_heads(&probs.matmul(&v.contiguous()?)?)
    }

    /// Sum of `out * w` for a fixed weighting `w`, so every output element gets its own gradient.
    fn weighted_sum(out: &Tensor) -> Tensor {
        let w = rand(out.dims(), 11);
        out.mul(&w).unwrap().sum_all().unwrap()
    }

    #[test]
    fn recomputed_attention_matches_the_composition_and_its_gradients() {
        use candle_core::Var;
        let (b, h, n, nk, d) = (2, 3, 7, 11, 5);
        let c = h * d;
        // A causal-style keep for self-attention (n x n) and one for cross-attention (n x nk).
        let keep_of = |nk: usize| {
            Tensor::from_vec(
                (0..n * nk)
                    .map(|i| if i % nk <= i / nk + 4 { 1f32 } else { 0.0 })
                    .collect(),
                (n, nk),
                &Device::Cpu,
            )
            .unwrap()
        };
        let (keep_self, keep_cross) = (keep_of(n), keep_of(nk));
        let (bias_self, bias_cross) = (rand(&[b, 1, n, n], 5), rand(&[b, 1, n, nk], 6));
        let scale = 1.0 / (d as f64).sqrt();
        // Dropout on and off; the fused kernels, and the composition with all the batch in one
        // chunk and with one item per chunk.
        let cases = [(true, CHUNK_SCORES), (false, CHUNK_SCORES), (false, 1)];
        for (p, (fused, chunk_scores)) in [None, Some(0.3f32)]
            .into_iter()
            .flat_map(|d| cases.map(|c| (d, c)))
        {
            let what = format!("dropout {p:?}, fused {fused}, chunk {chunk_scores}");
            // The node and the reference each draw from a stream of the same seed.
            let (node_stream, reference_stream) = (DropoutStream::new(9), DropoutStream::new(9));
            let node_drop = p.map(|p| Dropout::new(p, &node_stream));
            let reference_drop = p.map(|p| Dropout::new(p, &reference_stream));
            // Self-attention on one packed projection (the CustomOp1 node).
            let qkv = Var::from_tensor(&rand(&[b, n, 3 * c], 1)).unwrap();
            let mask = ScoreMask {
                keep: Some(&keep_self),
                bias: Some(&bias_self),
            };
            let mut op = RecomputedAttention::new(h, scale, mask);
            op.chunk_scores = chunk_scores;
            op.fused = fused;
            let node = op.apply1(qkv.as_tensor(), node_drop).unwrap();
            let (q, k, v) = thirds(qkv.as_tensor()).unwrap();
            let reference = composed(&q, &k, &v, h, scale, mask, reference_drop).unwrap();
            check(&node, &reference, &[("qkv", &qkv)], &what);
            // Cross-attention from separate q and a packed kv (the CustomOp3 node).
            let q = Var::from_tensor(&rand(&[b, n, c], 2)).unwrap();
            let kv = Var::from_tensor(&rand(&[b, nk, 2 * c], 3)).unwrap();
            let (k, v) = (kv.narrow(2, 0, c).unwrap(), kv.narrow(2, c, c).unwrap());
            let mask = ScoreMask {
                keep: Some(&keep_cross),
                bias: Some(&bias_cross),
            };
            let mut op = RecomputedAttention::new(h, scale, mask);
            op.chunk_scores = chunk_scores;
            op.fused = fused;
            let (node_stream, reference_stream) = (DropoutStream::new(9), DropoutStream::new(9));
            let node_drop = p.map(|p| Dropout::new(p, &node_stream));
            let reference_drop = p.map(|p| Dropout::new(p, &reference_stream));
            let node = op.apply3(q.as_tensor(), &k, &v, node_drop).unwrap();
            let reference =
                composed(q.as_tensor(), &k, &v, h, scale, mask, reference_drop).unwrap();
            check(&node, &reference, &[("q", &q), ("kv", &kv)], &what);
            // The same from the packed kv itself (the CustomOp2 node): the CustomOp3 node's
            // output and gradients, bit for bit.
            let mut op = RecomputedAttention::new(h, scale, mask);
            op.chunk_scores = chunk_scores;
            op.fused = fused;
            let packed_stream = DropoutStream::new(9);
            let packed = op
                .apply_q_kv(
                    q.as_tensor(),
                    kv.as_tensor(),
                    p.map(|p| Dropout::new(p, &packed_stream)),
                )
                .unwrap();
            check(&packed, &reference, &[("q", &q), ("kv", &kv)], &what);
            let flat = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            assert_eq!(flat(&packed), flat(&node), "{what}: packed kv output");
            let (gp, gn) = (
                weighted_sum(&packed).backward().unwrap(),
                weighted_sum(&node).backward().unwrap(),
            );
            for var in [&q, &kv] {
                let (a, b) = (gp.get(var).unwrap(), gn.get(var).unwrap());
                assert_eq!(flat(a), flat(b), "{what}: packed kv gradients");
            }
        }
    }

    /// The node's output and its variables' gradients agree with the composition's.
    fn check(node: &Tensor, reference: &Tensor, vars: &[(&str, &candle_core::Var)], what: &str) {
        assert!(max_abs_diff(node, reference) < 1e-5, "{what}: output");
        let gn = weighted_sum(node).backward().unwrap();
        let gr = weighted_sum(reference).backward().unwrap();
        for (name, var) in vars {
            let (a, c) = (gn.get(var).unwrap(), gr.get(var).unwrap());
            let size = max_abs_diff(c, &c.zeros_like().unwrap());
            assert!(
                size > 1e-3,
                "{what} {name}: the gradient is not trivially zero"
            );
            let diff = max_abs_diff(a, c);
            assert!(diff < 1e-5, "{what} {name}: {diff}");
        }
    }
}
