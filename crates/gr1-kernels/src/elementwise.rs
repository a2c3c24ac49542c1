//! Element-wise and row kernels on f32 CPU tensors: GELU, QuickGELU, ReLU, softmax,
//! LayerNorm and the residual sum, with the backward passes the training nodes chain.
//!
//! candle 0.11's CPU kernels for GELU (erf), softmax and LayerNorm run 3-16x slower than
//! PyTorch's on GR-1's shapes (docs/PERFORMANCE.md). These run the vectorised math of
//! [`crate::math`] over rows in parallel and write each output once, without a zero fill. The
//! callers ([`crate::gelu`] and its siblings) have checked that the inputs are f32 CPU tensors.

use std::mem::MaybeUninit;

use candle_core::{CpuStorage, CustomOp1, CustomOp3, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use crate::math;
use crate::util::{contiguous_f32, filled, PAR_MIN};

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
        crate::gemm::f32_data(t).ok_or_else(|| {
            candle_core::Error::Msg("residual: contiguous f32 CPU tensors expected".into())
        })
    }
    let (xs, xa, xb) = data(&x)?;
    let (fs, fa, fb) = data(&f)?;
    let (xd, fd) = (
        crate::gemm::slice(&xs, xa, xb),
        crate::gemm::slice(&fs, fa, fb),
    );
    let md = match &mask {
        Some(m) => Some(data(m)?),
        None => None,
    };
    let md = md.as_ref().map(|(s, a, b)| crate::gemm::slice(s, *a, *b));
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

/// Exact-erf GELU of an f32 CPU tensor. Where `x` tracks gradients the op records its own
/// backward pass ([`GeluOp`]); candle's `gelu_erf` backward composes about ten element-wise
/// passes of `x`'s size.
pub(crate) fn gelu(x: &Tensor) -> Result<Tensor> {
    if x.track_op() {
        x.contiguous()?
            .apply_op1_arc(std::sync::Arc::new(Box::new(GeluOp)))
    } else {
        x.contiguous()?
            .apply_op1_no_bwd(&Elementwise("gr1-gelu", math::gelu_slice))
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

/// ReLU, `max(x, 0)`, of an f32 CPU tensor in parallel chunks, with candle's bits (`relu()`):
/// for inference and the fused blocks' forward pass.
pub(crate) fn relu(x: &Tensor) -> Result<Tensor> {
    x.contiguous()?
        .apply_op1_no_bwd(&Elementwise("gr1-relu", math::relu_slice))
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

/// CLIP's QuickGELU, `x * sigmoid(1.702 x)`, of an untracked f32 CPU tensor.
pub(crate) fn quick_gelu(x: &Tensor) -> Result<Tensor> {
    x.contiguous()?
        .apply_op1_no_bwd(&Elementwise("gr1-quick-gelu", math::quick_gelu_slice))
}

/// Softmax over the last dimension of an untracked f32 CPU tensor.
pub(crate) fn softmax_last_dim(x: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op1_no_bwd(&Softmax)
}

/// LayerNorm over the last dimension of f32 CPU tensors. Where `x`, `weight` or `bias` track
/// gradients the op records its own backward pass, which keeps only its inputs (the
/// composition keeps about five tensors of `x`'s size).
pub(crate) fn layer_norm(x: &Tensor, weight: &Tensor, bias: &Tensor, eps: f64) -> Result<Tensor> {
    let tracked = [x, weight, bias].iter().any(|t| t.track_op());
    let (x, w, b) = (x.contiguous()?, weight.contiguous()?, bias.contiguous()?);
    let op = LayerNormOp(eps as f32);
    if tracked {
        x.apply_op3_arc(&w, &b, std::sync::Arc::new(Box::new(op)))
    } else {
        x.apply_op3_no_bwd(&w, &b, &op)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    /// ReLU in parallel chunks gives candle's bits: signed zeros, NaN, infinities, odd sizes
    /// across the chunk boundary; a tracked tensor is left to candle's differentiable `relu`.
    #[test]
    fn relu_gives_candles_bits() -> Result<()> {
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
        assert!(crate::relu(crate::Kernels::FAST, x.as_tensor()).is_none());
        Ok(())
    }

    #[test]
    fn trainable_gelu_matches_candles_gelu_and_its_gradient() -> Result<()> {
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
