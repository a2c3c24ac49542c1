//! Fast CPU kernels for what GR-1 runs, next to candle's own as the reference.
//!
//! candle 0.11's CPU kernels for GELU (erf), softmax and LayerNorm run 3-16x slower than
//! PyTorch's on GR-1's shapes (see docs/PERFORMANCE.md). This module provides vectorised,
//! multi-threaded f32 replacements ([`math`]) behind the same functions the model calls:
//! [`gelu`], [`quick_gelu`], [`softmax_last_dim`], [`layer_norm`]. They are used for f32 CPU
//! tensors that take part in no gradient graph (inference and the frozen encoders); otherwise
//! the differentiable candle composition runs, so training keeps its gradients.
//!
//! [`set_kernel_set`] switches the whole process back to candle's kernels, which is how
//! `gr1 bench` measures both side by side.

pub mod math;

use std::mem::MaybeUninit;
use std::sync::atomic::{AtomicU8, Ordering};

use candle_core::{CpuStorage, CustomOp1, CustomOp3, DType, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

/// Which kernels the model's element-wise and row operations use.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum KernelSet {
    /// candle's own CPU kernels.
    Candle,
    /// gr1's vectorised kernels ([`math`]).
    Fast,
}

static KERNELS: AtomicU8 = AtomicU8::new(1);

/// Selects the kernels for the whole process (default [`KernelSet::Fast`]).
pub fn set_kernel_set(k: KernelSet) {
    KERNELS.store(matches!(k, KernelSet::Fast) as u8, Ordering::Relaxed);
}

#[cfg(test)]
thread_local! {
    /// A kernel set for this thread only, so that a unit test comparing the two sets does not
    /// switch the kernels of the tests running beside it.
    pub(crate) static THREAD_KERNELS: std::cell::Cell<Option<KernelSet>> =
        const { std::cell::Cell::new(None) };
}

/// The kernels in use.
pub fn kernel_set() -> KernelSet {
    #[cfg(test)]
    if let Some(k) = THREAD_KERNELS.with(|k| k.get()) {
        return k;
    }
    if KERNELS.load(Ordering::Relaxed) == 1 {
        KernelSet::Fast
    } else {
        KernelSet::Candle
    }
}

/// `f` on the values of `t` where it is a contiguous f32 CPU tensor, borrowed without a copy;
/// None for any other tensor (so that a caller falls back to candle's ops).
pub fn with_f32_values<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> R) -> Option<R> {
    let (storage, layout) = t.storage_and_layout();
    let (a, b) = layout.contiguous_offsets()?;
    match &*storage {
        candle_core::Storage::Cpu(CpuStorage::F32(v)) => Some(f(&v[a..b])),
        _ => None,
    }
}

/// gr1's kernels are selected and every one of `xs` is an f32 CPU tensor (tracked or not).
pub(crate) fn fast_f32_cpu(xs: &[&Tensor]) -> bool {
    kernel_set() == KernelSet::Fast
        && xs
            .iter()
            .all(|x| x.dtype() == DType::F32 && x.device().is_cpu())
}

/// [`fast_f32_cpu`], and none of `xs` takes part in a gradient graph (the inference kernels).
fn fast_ok(xs: &[&Tensor]) -> bool {
    fast_f32_cpu(xs) && !xs.iter().any(|x| x.track_op())
}

/// Work below this many elements runs on the calling thread.
const PAR_MIN: usize = 1 << 15;

fn contiguous_f32<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    let data = match s {
        CpuStorage::F32(v) => v.as_slice(),
        _ => candle_core::bail!("{what}: f32 only"),
    };
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&data[a..b]),
        None => candle_core::bail!("{what}: contiguous input only"),
    }
}

/// A result that an op computed on detached inputs before it was applied, so that the op's
/// `cpu_fwd` only hands it over, once. Values computed straight into a vector are handed over
/// as they are; a tensor's storage is shared, so it is copied (on the calling thread: keep
/// those small).
pub(crate) struct Pending(std::sync::Mutex<Option<PendingResult>>);

enum PendingResult {
    Values(Vec<f32>, Shape),
    Tensor(Tensor),
}

impl Pending {
    /// Nothing yet.
    pub(crate) fn none() -> Self {
        Self(std::sync::Mutex::new(None))
    }

    /// `values` of `shape`, handed over without a copy.
    pub(crate) fn values(values: Vec<f32>, shape: impl Into<Shape>) -> Self {
        Self(std::sync::Mutex::new(Some(PendingResult::Values(
            values,
            shape.into(),
        ))))
    }

    /// A tensor, copied when handed over.
    pub(crate) fn tensor(t: Tensor) -> Self {
        Self(std::sync::Mutex::new(Some(PendingResult::Tensor(t))))
    }

    /// The result as the storage of the op's output, taken once (`what` names the op).
    pub(crate) fn take(&self, what: &str) -> Result<(CpuStorage, Shape)> {
        let out = self.0.lock().expect("unpoisoned").take();
        match out {
            None => candle_core::bail!("{what}: applied twice"),
            Some(PendingResult::Values(v, shape)) => {
                if v.len() != shape.elem_count() {
                    candle_core::bail!("{what}: {} values for {shape:?}", v.len())
                }
                Ok((CpuStorage::F32(v), shape))
            }
            Some(PendingResult::Tensor(out)) => {
                let out = out.contiguous()?;
                let (storage, layout) = out.storage_and_layout();
                match &*storage {
                    candle_core::Storage::Cpu(s) if layout.start_offset() == 0 => {
                        Ok((s.clone(), layout.shape().clone()))
                    }
                    _ => candle_core::bail!("{what}: expected a contiguous CPU result"),
                }
            }
        }
    }

    /// The result as a tensor on `dev`, taken once.
    pub(crate) fn take_tensor(&self, what: &str, dev: &candle_core::Device) -> Result<Tensor> {
        match self.0.lock().expect("unpoisoned").take() {
            None => candle_core::bail!("{what}: taken twice"),
            Some(PendingResult::Values(v, shape)) => Tensor::from_vec(v, shape, dev),
            Some(PendingResult::Tensor(t)) => Ok(t),
        }
    }
}

/// `x + f ⊙ mask` (`x + f` without a mask) for f32 CPU tensors of one shape, as one parallel
/// pass into a fresh vector: a pre-norm block's residual connection with its dropout. The
/// product is rounded before the sum, as candle's `x + f * mask` rounds it, so the values are
/// the same bit for bit.
pub(crate) fn residual(x: &Tensor, f: &Tensor, mask: Option<&Tensor>) -> Result<Vec<f32>> {
    let (x, f) = (x.contiguous()?, f.contiguous()?);
    let mask = mask.map(|m| m.contiguous()).transpose()?;
    if x.shape() != f.shape() || mask.as_ref().is_some_and(|m| m.shape() != x.shape()) {
        candle_core::bail!(
            "residual: {:?} + {:?} * {:?}",
            x.dims(),
            f.dims(),
            mask.as_ref().map(|m| m.dims().to_vec())
        )
    }
    fn data(t: &Tensor) -> Result<(candle_core::StorageRef<'_>, usize, usize)> {
        gemm::f32_data(t).ok_or_else(|| {
            candle_core::Error::Msg("residual: contiguous f32 CPU tensors expected".into())
        })
    }
    let (xs, xa, xb) = data(&x)?;
    let (fs, fa, fb) = data(&f)?;
    let (xd, fd) = (gemm::slice(&xs, xa, xb), gemm::slice(&fs, fa, fb));
    let md = match &mask {
        Some(m) => Some(data(m)?),
        None => None,
    };
    let md = md.as_ref().map(|(s, a, b)| gemm::slice(s, *a, *b));
    Ok(filled(xd.len(), |out| {
        out.par_chunks_mut(PAR_MIN).enumerate().for_each(|(i, o)| {
            let at = i * PAR_MIN;
            let (xc, fc) = (&xd[at..at + o.len()], &fd[at..at + o.len()]);
            match md {
                Some(md) => {
                    let mc = &md[at..at + o.len()];
                    for (((o, &x), &f), &m) in o.iter_mut().zip(xc).zip(fc).zip(mc) {
                        o.write(x + f * m);
                    }
                }
                None => {
                    for ((o, &x), &f) in o.iter_mut().zip(xc).zip(fc) {
                        o.write(x + f);
                    }
                }
            }
        })
    }))
}

/// An output pointer that parallel tasks share, each writing a disjoint part of the buffer
/// behind it (the tasks' own contract).
#[derive(Clone, Copy)]
pub(crate) struct SyncPtr(pub(crate) *mut f32);
// SAFETY: each task writes a disjoint part of the buffer (the users' contract).
unsafe impl Send for SyncPtr {}
unsafe impl Sync for SyncPtr {}

impl SyncPtr {
    /// The pointer (a method, so closures capture the whole `Sync` wrapper).
    pub(crate) fn get(self) -> *mut f32 {
        self.0
    }

    /// The pointer `offset` values on; the caller stays within the buffer.
    pub(crate) fn at(self, offset: usize) -> *mut f32 {
        self.0.wrapping_add(offset)
    }
}

/// Runs `fill(out)` on a fresh vector of `n` f32 that `fill` must write entirely, without
/// zeroing it first (the zero fill costs as much as a cheap element-wise kernel itself).
pub(crate) fn filled(n: usize, fill: impl FnOnce(&mut [MaybeUninit<f32>])) -> Vec<f32> {
    let mut v = unwritten(n);
    fill(&mut v);
    // SAFETY: `fill` wrote every element (the contract of every caller).
    unsafe { assume_written(v) }
}

/// A vector of `n` f32 not yet written (for outputs that parallel tasks write through
/// pointers; [`assume_written`] turns it into values).
pub(crate) fn unwritten(n: usize) -> Vec<MaybeUninit<f32>> {
    let mut v: Vec<MaybeUninit<f32>> = Vec::with_capacity(n);
    // SAFETY: MaybeUninit needs no initialisation.
    unsafe { v.set_len(n) };
    v
}

/// The values of a vector from [`unwritten`].
///
/// # Safety
/// Every element must have been written.
pub(crate) unsafe fn assume_written(v: Vec<MaybeUninit<f32>>) -> Vec<f32> {
    let mut v = std::mem::ManuallyDrop::new(v);
    // SAFETY: every element is initialised (the caller's contract), and MaybeUninit<f32> has
    // the layout of f32.
    unsafe { Vec::from_raw_parts(v.as_mut_ptr() as *mut f32, v.len(), v.capacity()) }
}

/// Runs `f(chunk_in, chunk_out)` over row-aligned chunks, in parallel when large; `f` writes
/// every element of its output chunk.
fn par_rows(x: &[f32], dim: usize, f: impl Fn(&[f32], &mut [MaybeUninit<f32>]) + Sync) -> Vec<f32> {
    if dim == 0 || x.is_empty() {
        return filled(x.len(), |o| o.fill(MaybeUninit::new(0.0)));
    }
    let rows_per_task = (PAR_MIN / dim).max(1);
    filled(x.len(), |out| {
        if x.len() < 2 * PAR_MIN {
            f(x, out);
        } else {
            x.par_chunks(rows_per_task * dim)
                .zip(out.par_chunks_mut(rows_per_task * dim))
                .for_each(|(a, b)| f(a, b));
        }
    })
}

struct Elementwise(&'static str, fn(&[f32], &mut [MaybeUninit<f32>]));

impl CustomOp1 for Elementwise {
    fn name(&self) -> &'static str {
        self.0
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(s, l, self.0)?;
        let out = par_rows(x, 1024.min(x.len().max(1)), |a, b| (self.1)(a, b));
        Ok((CpuStorage::F32(out), l.shape().clone()))
    }
}

struct Softmax;

impl CustomOp1 for Softmax {
    fn name(&self) -> &'static str {
        "gr1-softmax"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(s, l, "softmax")?;
        let dim = l.dims().last().copied().unwrap_or(1);
        let out = par_rows(x, dim, |a, b| math::softmax_rows(a, b, dim));
        Ok((CpuStorage::F32(out), l.shape().clone()))
    }
}

struct LayerNormOp(f32);

impl CustomOp3 for LayerNormOp {
    fn name(&self) -> &'static str {
        "gr1-layer-norm"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(s1, l1, "layer_norm")?;
        let w = contiguous_f32(s2, l2, "layer_norm weight")?;
        let b = contiguous_f32(s3, l3, "layer_norm bias")?;
        let dim = w.len();
        if l1.dims().last() != Some(&dim) || b.len() != dim {
            candle_core::bail!(
                "layer_norm: input {:?}, weight {dim}, bias {}",
                l1.dims(),
                b.len()
            )
        }
        let out = par_rows(x, dim, |a, o| math::layer_norm_rows(a, w, b, o, self.0));
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    /// With `x̂ = (x - mean) * rstd` recomputed from `x` and `G` the output's gradient:
    /// `dW = Σ_rows G x̂`, `dB = Σ_rows G`, `dX = rstd (G W - mean(G W) - x̂ mean(G W x̂))`, in one
    /// pass over blocks of rows ([`math::layer_norm_backward_rows`]); the blocks' partial `dW`
    /// and `dB` are added in block order, so the result does not depend on the threads.
    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (dx, dw, db) = layer_norm_backward(x, w, self.0 as f64, grad)?;
        Ok((Some(dx), Some(dw), Some(db)))
    }
}

/// The backward pass of [`layer_norm`] (see [`LayerNormOp`]'s): `(dX, dW, dB)`.
pub(crate) fn layer_norm_backward(
    x: &Tensor,
    w: &Tensor,
    eps: f64,
    grad: &Tensor,
) -> Result<(Tensor, Tensor, Tensor)> {
    let eps = eps as f32;
    const BLOCK_ROWS: usize = 64;
    let g = grad.detach().contiguous()?;
    let (xs, xl) = x.storage_and_layout();
    let (ws, wl) = w.storage_and_layout();
    let (gs, gl) = g.storage_and_layout();
    let (xd, wd, gd) = match (&*xs, &*ws, &*gs) {
        (
            candle_core::Storage::Cpu(xs),
            candle_core::Storage::Cpu(ws),
            candle_core::Storage::Cpu(gs),
        ) => (
            contiguous_f32(xs, xl, "layer_norm backward")?,
            contiguous_f32(ws, wl, "layer_norm backward")?,
            contiguous_f32(gs, gl, "layer_norm backward")?,
        ),
        _ => candle_core::bail!("layer_norm backward: CPU tensors only"),
    };
    let dim = wd.len();
    let mut dw = vec![0f32; dim];
    let mut db = vec![0f32; dim];
    let dx = filled(xd.len(), |dx| {
        if dim == 0 {
            return;
        }
        let block = BLOCK_ROWS * dim;
        let partial: Vec<(Vec<f32>, Vec<f32>)> = dx
            .par_chunks_mut(block)
            .zip(xd.par_chunks(block).zip(gd.par_chunks(block)))
            .map(|(o, (x, g))| {
                let (mut pw, mut pb) = (vec![0f32; dim], vec![0f32; dim]);
                math::layer_norm_backward_rows(x, g, wd, o, &mut pw, &mut pb, eps);
                (pw, pb)
            })
            .collect();
        for (pw, pb) in partial {
            dw.iter_mut().zip(pw).for_each(|(a, v)| *a += v);
            db.iter_mut().zip(pb).for_each(|(a, v)| *a += v);
        }
    });
    let dev = x.device();
    Ok((
        Tensor::from_vec(dx, x.shape(), dev)?,
        Tensor::from_vec(dw, dim, dev)?,
        Tensor::from_vec(db, dim, dev)?,
    ))
}

/// Exact-erf GELU. Where `x` tracks gradients, the fast kernel runs forward and the op records
/// its own backward pass ([`GeluOp`]); candle's `gelu_erf` backward composes about ten
/// element-wise passes of `x`'s size.
pub fn gelu(x: &Tensor) -> Result<Tensor> {
    if fast_ok(&[x]) {
        x.contiguous()?
            .apply_op1_no_bwd(&Elementwise("gr1-gelu", math::gelu_slice))
    } else if fast_f32_cpu(&[x]) {
        x.contiguous()?
            .apply_op1_arc(std::sync::Arc::new(Box::new(GeluOp)))
    } else {
        x.gelu_erf()
    }
}

/// Exact-erf GELU with its backward pass, `dX = G (Phi(x) + x phi(x))` in one kernel.
struct GeluOp;

impl CustomOp1 for GeluOp {
    fn name(&self) -> &'static str {
        "gr1-gelu-trainable"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        Elementwise("gr1-gelu", math::gelu_slice).cpu_fwd(s, l)
    }

    fn bwd(&self, x: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(gelu_backward(x, grad)?))
    }
}

/// ReLU, `max(x, 0)`, in parallel chunks with candle's bits (`relu()`), for inference and
/// the fused blocks' forward pass; candle's differentiable `relu` on tracked tensors.
pub fn relu(x: &Tensor) -> Result<Tensor> {
    if fast_ok(&[x]) {
        x.contiguous()?
            .apply_op1_no_bwd(&Elementwise("gr1-relu", math::relu_slice))
    } else {
        x.relu()
    }
}

/// The backward pass of the exact GELU at `x` for the output's gradient `grad`.
pub(crate) fn gelu_backward(x: &Tensor, grad: &Tensor) -> Result<Tensor> {
    activation_backward(x, grad, "gelu backward", math::gelu_backward_slice)
}

/// The backward pass of ReLU at `x` for the output's gradient `grad`, candle's derivative
/// (`grad * (x >= 0)`, the same bits) in one pass.
pub(crate) fn relu_backward(x: &Tensor, grad: &Tensor) -> Result<Tensor> {
    activation_backward(x, grad, "relu backward", math::relu_backward_slice)
}

/// `f(x, grad)` chunk by chunk in parallel, for element-wise backward passes.
fn activation_backward(
    x: &Tensor,
    grad: &Tensor,
    what: &str,
    f: fn(&[f32], &[f32], &mut [MaybeUninit<f32>]),
) -> Result<Tensor> {
    let x = x.contiguous()?;
    let g = grad.detach().contiguous()?;
    let (xs, xl) = x.storage_and_layout();
    let (gs, gl) = g.storage_and_layout();
    let (xd, gd) = match (&*xs, &*gs) {
        (candle_core::Storage::Cpu(xs), candle_core::Storage::Cpu(gs)) => {
            (contiguous_f32(xs, xl, what)?, contiguous_f32(gs, gl, what)?)
        }
        _ => candle_core::bail!("{what}: CPU tensors only"),
    };
    if xd.len() != gd.len() {
        candle_core::bail!("{what}: {} values and a gradient of {}", xd.len(), gd.len())
    }
    const CHUNK: usize = 1 << 14;
    let dx = filled(xd.len(), |out| {
        out.par_chunks_mut(CHUNK)
            .zip(xd.par_chunks(CHUNK).zip(gd.par_chunks(CHUNK)))
            .for_each(|(o, (x, g))| f(x, g, o))
    });
    Tensor::from_vec(dx, x.shape(), x.device())
}

/// CLIP's QuickGELU, `x * sigmoid(1.702 x)`.
pub fn quick_gelu(x: &Tensor) -> Result<Tensor> {
    if fast_ok(&[x]) {
        x.contiguous()?
            .apply_op1_no_bwd(&Elementwise("gr1-quick-gelu", math::quick_gelu_slice))
    } else {
        x.mul(&candle_nn::ops::sigmoid(&(x * 1.702)?)?)
    }
}

/// Softmax over the last dimension; differentiable when `x` tracks gradients.
pub fn softmax_last_dim(x: &Tensor) -> Result<Tensor> {
    if fast_ok(&[x]) {
        x.contiguous()?.apply_op1_no_bwd(&Softmax)
    } else if x.track_op() {
        candle_nn::ops::softmax(x, candle_core::D::Minus1)
    } else {
        candle_nn::ops::softmax_last_dim(&x.contiguous()?)
    }
}

/// LayerNorm over the last dimension with the fast kernel, or None when it does not apply (the
/// caller then uses a reference form). Where `x`, `weight` or `bias` track gradients the op
/// records its own backward pass, which keeps only its inputs (the composition keeps about
/// five tensors of `x`'s size).
pub fn layer_norm(x: &Tensor, weight: &Tensor, bias: &Tensor, eps: f64) -> Option<Result<Tensor>> {
    let inputs = [x, weight, bias];
    fast_f32_cpu(&inputs).then(|| {
        let (x, w, b) = (x.contiguous()?, weight.contiguous()?, bias.contiguous()?);
        let op = LayerNormOp(eps as f32);
        if inputs.iter().any(|t| t.track_op()) {
            x.apply_op3_arc(&w, &b, std::sync::Arc::new(Box::new(op)))
        } else {
            x.apply_op3_no_bwd(&w, &b, &op)
        }
    })
}
pub mod attention;
pub mod bf16;
mod causal_tiles;
pub mod flops;
pub mod gemm;
pub(crate) mod head_products;

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    /// ReLU in parallel chunks gives candle's bits: signed zeros, NaN, infinities, odd sizes
    /// across the chunk boundary; on a tracked tensor it stays differentiable.
    #[test]
    fn relu_gives_candles_bits() -> Result<()> {
        set_kernel_set(KernelSet::Fast);
        let specials = [
            -0.0f32,
            0.0,
            f32::NAN,
            f32::INFINITY,
            f32::NEG_INFINITY,
            -1e-40,
        ];
        for n in [1usize, 6, 1025, (1 << 16) + 3] {
            let v: Vec<f32> = (0..n)
                .map(|i| specials.get(i).copied().unwrap_or((i % 13) as f32 - 6.5))
                .collect();
            let x = Tensor::from_vec(v, n, &Device::Cpu)?;
            let bits = |t: &Tensor| -> Result<Vec<u32>> {
                Ok(t.to_vec1::<f32>()?.iter().map(|x| x.to_bits()).collect())
            };
            assert_eq!(bits(&relu(&x)?)?, bits(&x.relu()?)?, "{n}");
        }
        let x = Var::from_vec(vec![-1f32, 2.0], 2, &Device::Cpu)?;
        let g = relu(x.as_tensor())?.sum_all()?.backward()?;
        assert_eq!(g.get(x.as_tensor()).unwrap().to_vec1::<f32>()?, [0.0, 1.0]);
        Ok(())
    }

    #[test]
    fn trainable_gelu_matches_candles_gelu_and_its_gradient() -> Result<()> {
        set_kernel_set(KernelSet::Fast);
        // Odd sizes, the tails of the erf approximation, and one chunk boundary crossed.
        for n in [1usize, 37, (1 << 14) + 5] {
            let v: Vec<f32> = (0..n)
                .map(|i| ((i * 7919) % 2001) as f32 / 100.0 - 10.0)
                .collect();
            let x = Var::from_vec(v, n, &Device::Cpu)?;
            let r = Tensor::arange(0f32, n as f32, &Device::Cpu)?.affine(0.001, 0.5)?;
            let y = gelu(x.as_tensor())?;
            let y_ref = x.as_tensor().gelu_erf()?;
            let g = y.mul(&r)?.sum_all()?.backward()?;
            let g_ref = y_ref.mul(&r)?.sum_all()?.backward()?;
            let diff = |a: &Tensor, b: &Tensor| -> Result<f32> {
                (a - b)?.abs()?.max(0)?.to_scalar::<f32>()
            };
            assert!(diff(&y, &y_ref)? < 1e-5, "{n}: output");
            let (dx, dx_ref) = (
                g.get(x.as_tensor()).unwrap(),
                g_ref.get(x.as_tensor()).unwrap(),
            );
            // candle's derivative rounds 1/sqrt(2 pi) to 0.398942, about 3e-7 relative.
            assert!(
                diff(dx, dx_ref)? < 2e-5,
                "{n}: gradient off by {}",
                diff(dx, dx_ref)?
            );
        }
        Ok(())
    }
}
