//! A pre-norm transformer block, `x1 = x + attn(ln_1(x))`, `y = x1 + mlp(ln_2(x1))`, as one
//! autograd node for training on the CPU in f32.
//!
//! Built from per-layer nodes (LayerNorm, linear, attention, activation, residual additions),
//! the block's backward pass makes candle's gradient store allocate a zero-filled tensor and
//! add into it for every input of every node: about nineteen activation-sized tensors per
//! block, zeroed, added and freed. Here the forward pass runs on detached tensors, keeping the
//! intermediates the backward pass needs; one node over `x` and the block's parameters (packed
//! into one vector) then hands the result over, and its backward pass chains the layers'
//! backward kernels directly. The kernels and their order are those of the per-layer nodes,
//! so outputs and gradients are the same bit for bit (the model crates' tests say so).

use std::sync::Arc;

use candle_core::{CpuStorage, CustomOp1, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor};

use crate::attention::shared_tail::{self, SharedTailAttention};
use crate::attention::{RecomputedAttention, ScoreMask};
use crate::dropout::{Dropout, DropoutStream};
use crate::elementwise;
use crate::gemm::{linear_backward, linear_forward};
use crate::util::Pending;
use crate::Kernels;

/// One linear layer of a block: its weight (`(out, in)` when the block's `transposed`, as
/// `torch.nn.Linear` stores it, else `(in, out)`, as GPT-2's `Conv1D`) and optional bias.
#[derive(Debug, Clone, Copy)]
pub struct LinearRef<'a> {
    /// The weight.
    pub weight: &'a Tensor,
    /// The bias, if the layer has one.
    pub bias: Option<&'a Tensor>,
}

/// One LayerNorm of a block: weight, bias and epsilon.
#[derive(Debug, Clone, Copy)]
pub struct Norm<'a> {
    /// The affine weight.
    pub weight: &'a Tensor,
    /// The affine bias.
    pub bias: &'a Tensor,
    /// The epsilon added to the variance.
    pub eps: f64,
}

/// The activations of the MLP that the block node differentiates.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BlockActivation {
    /// Exact-erf GELU (timm's ViT blocks).
    Gelu,
    /// ReLU (GR-1's GPT-2 trunk).
    Relu,
}

thread_local! {
    // Counts only (tests read it to see which path ran); it changes no result.
    static APPLIED: std::cell::Cell<usize> = const { std::cell::Cell::new(0) };
}

/// How many block nodes ([`crate::block`], [`crate::block_shared_tail`]) this thread has
/// built: a diagnostic, for tests that check which path a model took.
pub fn blocks_applied() -> usize {
    APPLIED.with(|c| c.get())
}

/// What a block is made of, as [`crate::block`] takes it.
#[derive(Debug, Clone, Copy)]
pub struct Block<'a> {
    /// `ln_1` / `norm1`.
    pub ln_1: Norm<'a>,
    /// `ln_2` / `norm2`.
    pub ln_2: Norm<'a>,
    /// The packed q|k|v projection.
    pub qkv: LinearRef<'a>,
    /// The attention output projection.
    pub proj: LinearRef<'a>,
    /// The MLP's first layer.
    pub fc1: LinearRef<'a>,
    /// The MLP's second layer.
    pub fc2: LinearRef<'a>,
    /// Weights stored `(out, in)`.
    pub transposed: bool,
    /// The MLP activation; None for one the node does not differentiate (the layers run).
    pub activation: Option<BlockActivation>,
    /// Attention heads.
    pub heads: usize,
    /// Score scale.
    pub scale: f64,
    /// Constant masks of the attention scores.
    pub mask: ScoreMask<'a>,
    /// Dropout probability on the attention probabilities (in training).
    pub attn_dropout: f32,
    /// Dropout probability on the attention branch and the MLP branch, after each output
    /// projection (in training).
    pub resid_dropout: (f32, f32),
}

/// Where each parameter sits in the packing order: weight and bias of `ln_1`, `qkv`, `proj`,
/// `ln_2`, `fc1`, `fc2` (absent biases left out).
struct Slots {
    ln_1: (usize, usize),
    qkv: (usize, Option<usize>),
    proj: (usize, Option<usize>),
    ln_2: (usize, usize),
    fc1: (usize, Option<usize>),
    fc2: (usize, Option<usize>),
}

impl Slots {
    fn new(has_bias: [bool; 4]) -> Self {
        let mut n = 0;
        let mut take = || {
            n += 1;
            n - 1
        };
        let ln_1 = (take(), take());
        let qkv = (take(), has_bias[0].then(&mut take));
        let proj = (take(), has_bias[1].then(&mut take));
        let ln_2 = (take(), take());
        let fc1 = (take(), has_bias[2].then(&mut take));
        let fc2 = (take(), has_bias[3].then(&mut take));
        Self {
            ln_1,
            qkv,
            proj,
            ln_2,
            fc1,
            fc2,
        }
    }
}

impl Block<'_> {
    fn has_bias(&self) -> [bool; 4] {
        [self.qkv, self.proj, self.fc1, self.fc2].map(|l| l.bias.is_some())
    }

    /// The parameters in packing order ([`Slots`]).
    fn params(&self) -> Vec<&Tensor> {
        let mut p = vec![self.ln_1.weight, self.ln_1.bias];
        for (i, l) in [self.qkv, self.proj, self.fc1, self.fc2].iter().enumerate() {
            if i == 2 {
                p.extend([self.ln_2.weight, self.ln_2.bias]);
            }
            p.push(l.weight);
            p.extend(l.bias);
        }
        p
    }
}

/// Whether the node applies: gr1's kernels, f32 CPU tensors, an activation the node
/// differentiates, one epsilon and one residual dropout for both halves, and something
/// tracking gradients (inference keeps the per-layer path).
pub(crate) fn applies(k: Kernels, spec: &Block<'_>, x: &Tensor, tail: Option<&Tensor>) -> bool {
    let mut all = spec.params();
    all.push(x);
    all.extend(tail);
    all.extend(spec.mask.keep);
    all.extend(spec.mask.bias);
    k.apply_to(&all)
        && spec.activation.is_some()
        && spec.ln_1.eps == spec.ln_2.eps
        && spec.resid_dropout.0 == spec.resid_dropout.1
        && all.iter().any(|t| t.track_op())
        && !spec.mask.keep.is_some_and(|t| t.track_op())
        && !spec.mask.bias.is_some_and(|t| t.track_op())
}

/// The intermediates of the forward pass that the backward pass reads.
struct Saved {
    /// `ln_1`'s output, the q|k|v projection, the attention output (the block input is the
    /// node's first input). With a shared tail, `a` covers the leading rows only.
    a: Tensor,
    /// With a shared tail ([`forward_shared_tail`]): `ln_1` of the tail's rows, once.
    tail_a: Option<Tensor>,
    /// The q|k|v projection; with [`BlockAttention::SharedTail`], of the leading rows only
    /// (the tail's is the variant's).
    qkv: Tensor,
    o: Tensor,
    /// After the first residual, `ln_2`'s output, the MLP's pre-activation and activation.
    x1: Tensor,
    c: Tensor,
    h: Tensor,
    g: Tensor,
    /// The two residual dropout masks (f32, 0 or `1 / (1 - p)`).
    drop_attn: Option<Tensor>,
    drop_mlp: Option<Tensor>,
}

struct BlockNode {
    /// Detached parameters, in packing order.
    params: Vec<Tensor>,
    /// The parameters as given, where their gradients are handed over
    /// ([`crate::param_grads`]) instead of going back through a packed input.
    vars: Option<Vec<Tensor>>,
    slots: Slots,
    eps: f64,
    transposed: bool,
    activation: BlockActivation,
    attention: BlockAttention,
    saved: Saved,
    out: Pending,
}

/// How a block's attention ran, for its backward pass.
enum BlockAttention {
    /// Over the rows as they are (with a shared tail: over the concatenation).
    Rows(RecomputedAttention),
    /// With a shared tail, no mask and no dropout, on AVX-512: the tail's rows among themselves
    /// once ([`crate::attention::shared_tail`]), with the tail's q|k|v projection.
    SharedTail(SharedTailAttention, Tensor),
}

/// The q|k|v gradient: of all rows, or split into the leading rows' and the shared tail's
/// (summed over the batch).
enum QkvGrad {
    Whole(Tensor),
    Split(Tensor, Tensor),
}

fn residual_dropout(stream: Option<&DropoutStream>, p: f32, t: &Tensor) -> Result<Option<Tensor>> {
    match stream.filter(|_| p > 0.0) {
        Some(stream) => stream.mask(t.shape(), p, t.device()),
        None => Ok(None),
    }
}

/// `a + b` in one parallel pass (candle's `add` bits), for the activation-sized gradients.
fn sum(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    Tensor::from_vec(elementwise::residual(a, b, None)?, a.shape(), a.device())
}

fn times(t: Tensor, mask: &Option<Tensor>) -> Result<Tensor> {
    match mask {
        Some(m) => t.mul(m),
        None => Ok(t),
    }
}

fn layer_norm(x: &Tensor, (w, b): (&Tensor, &Tensor), eps: f64) -> Result<Tensor> {
    elementwise::layer_norm(x, w, b, eps)
}

/// The block applied to `x` `(b, n, dim)` as one node (see the module docs). The dropout masks
/// are drawn from `stream` in the per-layer path's order: attention probabilities, then the
/// attention branch, then the MLP branch.
pub(crate) fn forward(
    spec: &Block<'_>,
    x: &Tensor,
    stream: Option<&DropoutStream>,
) -> Result<Tensor> {
    match node(spec, x, None, stream)? {
        (node, Some(packed)) => x.apply_op2_arc(&packed, Arc::new(Box::new(node))),
        (node, None) => x.apply_op1_arc(Arc::new(Box::new(Sunk(node)))),
    }
}

/// The block applied to `[head; tail]` for `head` `(b, q, dim)` and one `tail` `(n, dim)`
/// shared by every batch element (the video decoders' mask tokens), as one node: `ln_1` and
/// the q|k|v projection of the tail's rows run once instead of `b` times, and their backward
/// pass on the gradient summed over the batch. The result is the block's on the concatenation
/// (to float rounding: the sums run in another order); the gradients of `head`, `tail` and the
/// parameters likewise.
pub(crate) fn forward_shared_tail(
    spec: &Block<'_>,
    head: &Tensor,
    tail: &Tensor,
) -> Result<Tensor> {
    match node(spec, head, Some(tail), None)? {
        (node, Some(packed)) => head.apply_op3_arc(tail, &packed, Arc::new(Box::new(node))),
        (node, None) => head.apply_op2_arc(tail, Arc::new(Box::new(Sunk(node)))),
    }
}

/// `tail` `(n, c)` repeated for each of `b` batch elements after `head` `(b, q, c)`.
fn with_tail(head: &Tensor, tail: &Tensor) -> Result<Tensor> {
    let (b, _, _) = head.dims3()?;
    let (n, c) = tail.dims2()?;
    Tensor::cat(&[head, &tail.unsqueeze(0)?.broadcast_as((b, n, c))?], 1)
}

/// The forward pass on detached tensors: the node and the packed parameters it goes over, or
/// None where the node hands its parameters' gradients over ([`crate::param_grads`]).
fn node(
    spec: &Block<'_>,
    x: &Tensor,
    tail: Option<&Tensor>,
    stream: Option<&DropoutStream>,
) -> Result<(BlockNode, Option<Tensor>)> {
    APPLIED.with(|c| c.set(c.get() + 1));
    let originals = spec.params();
    let params: Vec<Tensor> = originals.iter().map(|t| t.detach()).collect();
    let slots = Slots::new(spec.has_bias());
    let linear = |x: &Tensor, (w, b): (usize, Option<usize>)| {
        linear_forward(x, &params[w], b.map(|b| &params[b]), spec.transposed)
    };
    let eps = spec.ln_1.eps;
    let norm = |x: &Tensor, (w, b): (usize, usize)| layer_norm(x, (&params[w], &params[b]), eps);
    let attn_dropout = stream
        .filter(|_| spec.attn_dropout > 0.0)
        .map(|s| Dropout::new(spec.attn_dropout, s));

    let shared_tail = shared_tail::available()
        && spec.mask.keep.is_none()
        && spec.mask.bias.is_none()
        && attn_dropout.is_none();
    let (xd, a, qkv, qkv_tail, tail_a) = match tail {
        None => {
            let xd = x.detach();
            let a = norm(&xd, slots.ln_1)?;
            let qkv = linear(&a, slots.qkv)?;
            (xd, a, qkv, None, None)
        }
        Some(tail) => {
            let (hd, td) = (x.detach(), tail.detach());
            let a = norm(&hd, slots.ln_1)?;
            let tail_a = norm(&td, slots.ln_1)?;
            let (qkv, qkv_tail) = (linear(&a, slots.qkv)?, linear(&tail_a, slots.qkv)?);
            let (qkv, qkv_tail) = if shared_tail {
                (qkv, Some(qkv_tail))
            } else {
                (with_tail(&qkv, &qkv_tail)?, None)
            };
            (with_tail(&hd, &td)?, a, qkv, qkv_tail, Some(tail_a))
        }
    };
    let (attention, o) = match qkv_tail {
        Some(qkv_tail) => {
            let (att, o) = SharedTailAttention::forward(&qkv, &qkv_tail, spec.heads, spec.scale)?;
            (BlockAttention::SharedTail(att, qkv_tail), o)
        }
        None => {
            let (att, o) = RecomputedAttention::prepared_self(
                &qkv,
                spec.heads,
                spec.scale,
                spec.mask,
                attn_dropout,
            )?;
            (BlockAttention::Rows(att), o)
        }
    };
    let p = linear(&o, slots.proj)?;
    let drop_attn = residual_dropout(stream, spec.resid_dropout.0, &p)?;
    let x1 = Tensor::from_vec(
        elementwise::residual(&xd, &p, drop_attn.as_ref())?,
        xd.shape(),
        xd.device(),
    )?;
    let c = norm(&x1, slots.ln_2)?;
    let h = linear(&c, slots.fc1)?;
    let activation = spec.activation.ok_or_else(|| {
        candle_core::Error::Msg("fused block: no activation it differentiates".into())
    })?;
    let g = match activation {
        BlockActivation::Relu => elementwise::relu(&h)?,
        BlockActivation::Gelu => elementwise::gelu(&h)?,
    };
    let f = linear(&g, slots.fc2)?;
    let drop_mlp = residual_dropout(stream, spec.resid_dropout.1, &f)?;
    let y = elementwise::residual(&x1, &f, drop_mlp.as_ref())?;
    let shape = x1.shape().clone();

    // Handing over needs the node in the graph through its other inputs.
    let sink = crate::param_grads::active()
        && originals.iter().all(|t| t.is_variable() || !t.track_op())
        && (x.track_op() || tail.is_some_and(|t| t.track_op()));
    let packed = if sink {
        None
    } else {
        let flat: Vec<Tensor> = originals
            .iter()
            .map(|t| t.flatten_all())
            .collect::<Result<_>>()?;
        Some(Tensor::cat(&flat, 0)?)
    };
    let node = BlockNode {
        vars: packed
            .is_none()
            .then(|| originals.iter().map(|&t| t.clone()).collect()),
        params,
        slots,
        eps,
        transposed: spec.transposed,
        activation,
        attention,
        saved: Saved {
            a,
            tail_a,
            qkv,
            o,
            x1,
            c,
            h,
            g,
            drop_attn,
            drop_mlp,
        },
        out: Pending::values(y, shape),
    };
    Ok((node, packed))
}

/// `t` `(b, m, c)` summed over its first dimension into `(m, c)`, batch element by batch
/// element in order, rows in parallel.
fn sum_over_batch(t: &Tensor) -> Result<Tensor> {
    let (b, m, c) = t.dims3()?;
    let t = t.contiguous()?;
    let (ts, ta, tb) = crate::gemm::f32_data(&t)
        .ok_or_else(|| candle_core::Error::Msg("fused block: f32 CPU gradient expected".into()))?;
    let data = crate::gemm::slice(&ts, ta, tb);
    let mut out = vec![0f32; m * c];
    {
        use rayon::prelude::*;
        out.par_chunks_mut(c.max(1))
            .enumerate()
            .for_each(|(r, row)| {
                for bi in 0..b {
                    let src = &data[(bi * m + r) * c..(bi * m + r + 1) * c];
                    for (o, &v) in row.iter_mut().zip(src) {
                        *o += v;
                    }
                }
            });
    }
    Tensor::from_vec(out, (m, c), t.device())
}

impl BlockNode {
    /// `(dx, [dparam...])` for the block input `x` and the output's gradient `dy`; parameter
    /// gradients only when `need_params`.
    fn grads(
        &self,
        x: &Tensor,
        tail: Option<&Tensor>,
        dy: &Tensor,
        need_params: bool,
    ) -> Result<(Tensor, Option<Tensor>, Vec<Tensor>)> {
        let s = &self.saved;
        let Slots {
            ln_1,
            qkv,
            proj,
            ln_2,
            fc1,
            fc2,
        } = self.slots;
        let mut grads: Vec<Option<Tensor>> = vec![None; self.params.len()];
        let need = (true, need_params, need_params);
        let mut linear = |x: &Tensor, (w, b): (usize, Option<usize>), g: &Tensor| {
            let (dx, dw, db) =
                linear_backward(x, &self.params[w], b.is_some(), self.transposed, g, need)?;
            grads[w] = dw;
            if let Some(b) = b {
                grads[b] = db;
            }
            dx.ok_or_else(|| candle_core::Error::Msg("fused block: no input gradient".into()))
        };
        // MLP branch: y = x1 + drop(fc2(act(fc1(ln_2(x1))))).
        let df = times(dy.clone(), &s.drop_mlp)?;
        let dg = linear(&s.g, fc2, &df)?;
        let dh = match self.activation {
            BlockActivation::Relu => elementwise::relu_backward(&s.h, &dg)?,
            BlockActivation::Gelu => elementwise::gelu_backward(&s.h, &dg)?,
        };
        let dc = linear(&s.c, fc1, &dh)?;
        let (dx1_ln, dw2, db2) =
            elementwise::layer_norm_backward(&s.x1, &self.params[ln_2.0], self.eps, &dc)?;
        let dx1 = sum(dy, &dx1_ln)?;
        // Attention branch: x1 = x + drop(proj(attn(qkv(ln_1(x))))).
        let dp = times(dx1.clone(), &s.drop_attn)?;
        let d_o = linear(&s.o, proj, &dp)?;
        let dqkv = match &self.attention {
            BlockAttention::SharedTail(att, qkv_tail) => {
                let (head, tail) = att.grads(&s.qkv, qkv_tail, &s.o, &d_o.contiguous()?)?;
                QkvGrad::Split(head, tail)
            }
            BlockAttention::Rows(att) => QkvGrad::Whole(att.packed_grads(&s.qkv, &d_o)?),
        };
        let ln_1_backward = |x: &Tensor, da: &Tensor| {
            elementwise::layer_norm_backward(x, &self.params[ln_1.0], self.eps, da)
        };
        let (dx, dtail, dw1, db1) = match (tail, &s.tail_a) {
            (Some(tail), Some(tail_a)) => {
                // The head's rows as they are; the tail's rows summed over the batch first.
                let q = x.dim(1)?;
                let n = tail.dim(0)?;
                let (w, has_bias) = (&self.params[qkv.0], qkv.1.is_some());
                let (dqkv_head, dqkv_tail) = match dqkv {
                    QkvGrad::Split(head, tail) => (head, tail),
                    QkvGrad::Whole(dqkv) => (
                        dqkv.narrow(1, 0, q)?.contiguous()?,
                        sum_over_batch(&dqkv.narrow(1, q, n)?)?,
                    ),
                };
                let (da, dw_h, db_h) =
                    linear_backward(&s.a, w, has_bias, self.transposed, &dqkv_head, need)?;
                let (da_tail, dw_t, db_t) =
                    linear_backward(tail_a, w, has_bias, self.transposed, &dqkv_tail, need)?;
                let missing = || candle_core::Error::Msg("fused block: no input gradient".into());
                let (da, da_tail) = (da.ok_or_else(missing)?, da_tail.ok_or_else(missing)?);
                if let (Some(a), Some(b)) = (dw_h, dw_t) {
                    grads[qkv.0] = Some((a + b)?);
                }
                if let (Some(i), Some(a), Some(b)) = (qkv.1, db_h, db_t) {
                    grads[i] = Some((a + b)?);
                }
                let (dx_ln, dw_h, db_h) = ln_1_backward(x, &da)?;
                let (dt_ln, dw_t, db_t) = ln_1_backward(tail, &da_tail)?;
                let dx = sum(&dx1.narrow(1, 0, q)?, &dx_ln)?;
                let dtail = (sum_over_batch(&dx1.narrow(1, q, n)?)? + dt_ln)?;
                (dx, Some(dtail), (dw_h + dw_t)?, (db_h + db_t)?)
            }
            _ => {
                let QkvGrad::Whole(dqkv) = dqkv else {
                    candle_core::bail!("fused block: a split q|k|v gradient without a tail")
                };
                let da = linear(&s.a, qkv, &dqkv)?;
                let (dx_ln, dw1, db1) = ln_1_backward(x, &da)?;
                (sum(&dx1, &dx_ln)?, None, dw1, db1)
            }
        };
        if !need_params {
            return Ok((dx, dtail, Vec::new()));
        }
        grads[ln_1.0] = Some(dw1);
        grads[ln_1.1] = Some(db1);
        grads[ln_2.0] = Some(dw2);
        grads[ln_2.1] = Some(db2);
        let grads = grads
            .into_iter()
            .map(|g| g.ok_or_else(|| candle_core::Error::Msg("fused block: missing grad".into())))
            .collect::<Result<_>>()?;
        Ok((dx, dtail, grads))
    }

    /// The packed parameters' gradient from the per-parameter ones.
    fn pack(&self, dparams: &[Tensor]) -> Result<Tensor> {
        let flat: Vec<Tensor> = dparams
            .iter()
            .map(|t| t.flatten_all())
            .collect::<Result<_>>()?;
        Tensor::cat(&flat, 0)
    }
}

impl BlockNode {
    /// [`Self::grads`] on detached, contiguous copies of the node's inputs and gradient.
    fn backward(
        &self,
        x: &Tensor,
        tail: Option<&Tensor>,
        grad: &Tensor,
        need_params: bool,
    ) -> Result<(Tensor, Option<Tensor>, Vec<Tensor>)> {
        let x = x.detach().contiguous()?;
        let tail = tail.map(|t| t.detach().contiguous()).transpose()?;
        self.grads(&x, tail.as_ref(), &grad.detach(), need_params)
    }

    /// Hands the parameters' gradients over, each variable's own ([`Sunk`]).
    fn hand_over(&self, dparams: Vec<Tensor>) -> Result<()> {
        let vars = self.vars.as_deref().unwrap_or_default();
        for (var, g) in vars.iter().zip(dparams) {
            if var.is_variable() {
                crate::param_grads::deposit(var, g)?;
            }
        }
        Ok(())
    }

    /// Whether any parameter is a variable (whose gradient [`Sunk`] hands over).
    fn has_variables(&self) -> bool {
        self.vars
            .as_deref()
            .is_some_and(|v| v.iter().any(|t| t.is_variable()))
    }
}

/// A block node that hands its parameters' gradients over ([`crate::param_grads`]): its only
/// inputs are the block's input, or the leading rows and the shared tail.
struct Sunk(BlockNode);

impl CustomOp1 for Sunk {
    fn name(&self) -> &'static str {
        "gr1-fused-block"
    }

    fn cpu_fwd(&self, _: &CpuStorage, _: &Layout) -> Result<(CpuStorage, Shape)> {
        self.0.out.take("fused block")
    }

    fn bwd(&self, x: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let (dx, _, dparams) = self.0.backward(x, None, grad, self.0.has_variables())?;
        self.0.hand_over(dparams)?;
        Ok(x.track_op().then_some(dx))
    }
}

impl CustomOp2 for Sunk {
    fn name(&self) -> &'static str {
        "gr1-fused-block-shared-tail"
    }

    fn cpu_fwd(
        &self,
        _: &CpuStorage,
        _: &Layout,
        _: &CpuStorage,
        _: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        self.0.out.take("fused block")
    }

    fn bwd(
        &self,
        head: &Tensor,
        tail: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (dh, dt, dparams) = self
            .0
            .backward(head, Some(tail), grad, self.0.has_variables())?;
        self.0.hand_over(dparams)?;
        Ok((
            head.track_op().then_some(dh),
            dt.filter(|_| tail.track_op()),
        ))
    }
}

impl CustomOp2 for BlockNode {
    fn name(&self) -> &'static str {
        "gr1-fused-block"
    }

    fn cpu_fwd(
        &self,
        _: &CpuStorage,
        _: &Layout,
        _: &CpuStorage,
        _: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        self.out.take("fused block")
    }

    fn bwd(
        &self,
        x: &Tensor,
        packed: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (dx, _, dparams) = self.backward(x, None, grad, packed.track_op())?;
        let dpacked = packed.track_op().then(|| self.pack(&dparams)).transpose()?;
        Ok((x.track_op().then_some(dx), dpacked))
    }
}

impl CustomOp3 for BlockNode {
    fn name(&self) -> &'static str {
        "gr1-fused-block-shared-tail"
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
        self.out.take("fused block")
    }

    fn bwd(
        &self,
        head: &Tensor,
        tail: &Tensor,
        packed: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (dh, dt, dparams) = self.backward(head, Some(tail), grad, packed.track_op())?;
        let dpacked = packed.track_op().then(|| self.pack(&dparams)).transpose()?;
        Ok((
            head.track_op().then_some(dh),
            dt.filter(|_| tail.track_op()),
            dpacked,
        ))
    }
}
