//! The optimiser's element-wise work on the CPU as in-place passes over f32 buffers.
//!
//! Written as candle tensor ops, one AdamW update allocates about a dozen temporaries the size
//! of the parameter (the moments' affine maps, the square, the bias corrections, the
//! denominator...); over GR-1's 46M trainable parameters that is a second of allocation and
//! memory traffic per step. Here the first moment, the second moment and the parameter are
//! updated in place together in one parallel pass (clipping's rescale of the gradient folded
//! in), with the same f32 operations in the same order as the composition, so the result is bit
//! for bit the same (a test says so). Other devices and dtypes take the composition.

use std::cell::RefCell;

use candle_core::{CpuStorage, DType, Device, InplaceOp1, Layout, Result, Tensor};
use rayon::prelude::*;

/// Elements per parallel task: large enough that a task outweighs its scheduling.
const CHUNK: usize = 1 << 15;

/// Whether `t` can be updated by these kernels: f32 on the CPU.
pub fn applies(t: &Tensor) -> bool {
    matches!(t.device(), Device::Cpu) && t.dtype() == DType::F32
}

fn f32_slice<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    match (s, l.contiguous_offsets()) {
        (CpuStorage::F32(v), Some((a, b))) => Ok(&v[a..b]),
        _ => candle_core::bail!("{what}: expected a contiguous f32 CPU tensor"),
    }
}

fn f32_slice_mut<'a>(s: &'a mut CpuStorage, l: &Layout, what: &str) -> Result<&'a mut [f32]> {
    match (s, l.contiguous_offsets()) {
        (CpuStorage::F32(v), Some((a, b))) => Ok(&mut v[a..b]),
        _ => candle_core::bail!("{what}: expected a contiguous f32 CPU tensor"),
    }
}

/// A closure over a tensor's values.
type ValuesFn<'a> = dyn FnMut(&mut [f32]) -> Result<()> + 'a;

/// Runs a closure on the values of a contiguous f32 CPU tensor, in place: an in-place op whose
/// work is the closure, so that the update of several tensors can nest (each holds its own
/// tensor's write lock while the next one is taken).
struct WithValues<'a> {
    f: RefCell<&'a mut ValuesFn<'a>>,
    what: &'static str,
}

impl InplaceOp1 for WithValues<'_> {
    fn name(&self) -> &'static str {
        "adamw-update"
    }

    fn cpu_fwd(&self, s: &mut CpuStorage, l: &Layout) -> Result<()> {
        let x = f32_slice_mut(s, l, self.what)?;
        (self.f.borrow_mut())(x)
    }
}

fn with_values_mut(
    t: &Tensor,
    what: &'static str,
    mut f: impl FnMut(&mut [f32]) -> Result<()>,
) -> Result<()> {
    t.inplace_op1(&WithValues {
        f: RefCell::new(&mut f),
        what,
    })
}

/// The constants of one AdamW update, in f32 as the kernels use them.
#[derive(Clone, Copy)]
struct Update {
    /// Clipping's factor of the gradient, if it is rescaled.
    scale: Option<f32>,
    b1: f32,
    ob1: f32,
    b2: f32,
    ob2: f32,
    /// The decoupled decay factor, where the parameter decays.
    keep: Option<f32>,
    inv_c1: f32,
    inv_c2: f32,
    eps: f32,
    lr: f32,
}

impl Update {
    /// One element, in the composition's f32 operations and order: the rescaled gradient
    /// (`g * s + 0`, candle's affine), `m * b1 + g * (1 - b1)`, `v * b2 + g² * (1 - b2)`, then
    /// `p * keep - (m / c1) / (sqrt(v / c2) + eps) * lr`.
    #[inline(always)]
    fn apply(&self, p: &mut f32, m: &mut f32, v: &mut f32, g: f32) {
        let g = match self.scale {
            Some(s) => g * s + 0.0,
            None => g,
        };
        *m = *m * self.b1 + g * self.ob1;
        *v = *v * self.b2 + (g * g) * self.ob2;
        let decayed = match self.keep {
            Some(k) => *p * k,
            None => *p,
        };
        let denom = (*v * self.inv_c2).sqrt() + self.eps;
        *p = decayed - (*m * self.inv_c1) / denom * self.lr;
    }
}

/// One AdamW update of `p` with gradient `g` (times `grad_scale` where clipping rescales it),
/// its moments `m` and `v` updated in place, all in one parallel pass. `keep` is the decoupled
/// decay factor `1 - lr * weight_decay` where the parameter decays; `c1`, `c2` are the bias
/// corrections `1 - beta^t`. All four tensors must be f32 CPU tensors of one size
/// ([`applies`]); `g` may be a view, the others must be contiguous.
#[allow(clippy::too_many_arguments)]
pub fn adamw_update(
    p: &Tensor,
    g: &Tensor,
    m: &Tensor,
    v: &Tensor,
    (b1, b2): (f64, f64),
    (c1, c2): (f64, f64),
    eps: f64,
    lr: f64,
    keep: Option<f64>,
    grad_scale: Option<f64>,
) -> Result<()> {
    let update = Update {
        scale: grad_scale.map(|s| s as f32),
        b1: b1 as f32,
        ob1: (1.0 - b1) as f32,
        b2: b2 as f32,
        ob2: (1.0 - b2) as f32,
        keep: keep.map(|k| k as f32),
        inv_c1: (1.0 / c1) as f32,
        inv_c2: (1.0 / c2) as f32,
        eps: eps as f32,
        lr: lr as f32,
    };
    let g = g.contiguous()?;
    let (gs, gl) = g.storage_and_layout();
    let candle_core::Storage::Cpu(gc) = &*gs else {
        candle_core::bail!("AdamW: expected a CPU gradient")
    };
    let g = f32_slice(gc, gl, "AdamW gradient")?;
    with_values_mut(m, "AdamW first moment", |m| {
        with_values_mut(v, "AdamW second moment", |v| {
            with_values_mut(p, "AdamW parameter", |p| {
                if [m.len(), v.len(), g.len()].iter().any(|&n| n != p.len()) {
                    candle_core::bail!(
                        "AdamW: parameter of {} elements, moments of {} and {}, gradient of {}",
                        p.len(),
                        m.len(),
                        v.len(),
                        g.len()
                    )
                }
                p.par_chunks_mut(CHUNK)
                    .zip(m.par_chunks_mut(CHUNK))
                    .zip(v.par_chunks_mut(CHUNK).zip(g.par_chunks(CHUNK)))
                    .for_each(|((p, m), (v, g))| {
                        for (((p, m), v), &g) in p.iter_mut().zip(m).zip(v).zip(g) {
                            update.apply(p, m, v, g);
                        }
                    });
                Ok(())
            })
        })
    })
}

/// `g = g * s`, in place.
struct Scale(f32);

impl InplaceOp1 for Scale {
    fn name(&self) -> &'static str {
        "gradient-scale"
    }

    fn cpu_fwd(&self, s: &mut CpuStorage, l: &Layout) -> Result<()> {
        let g = f32_slice_mut(s, l, "scaled gradient")?;
        let m = self.0;
        g.par_chunks_mut(CHUNK).for_each(|g| {
            for g in g {
                // candle's `g * s` is `affine(s, 0)`: the product, then + 0 (which turns -0
                // into +0), so the values are the same bit for bit.
                *g = *g * m + 0.0;
            }
        });
        Ok(())
    }
}

/// Multiplies the contiguous f32 CPU tensor `g` by `s` in place, in parallel: gradient
/// clipping's rescale without a new tensor per parameter.
pub fn scale_in_place(g: &Tensor, s: f64) -> Result<()> {
    g.inplace_op1(&Scale(s as f32))
}

/// The sum of squares of an f32 CPU tensor in f64, added in element order (as candle's
/// `to_dtype(F64)?.sqr()?.sum_all()` adds them, so the two agree bit for bit).
pub fn sum_of_squares(t: &Tensor) -> Result<f64> {
    let t = t.contiguous()?;
    let (s, l) = t.storage_and_layout();
    let candle_core::Storage::Cpu(cpu) = &*s else {
        candle_core::bail!("sum_of_squares: expected a CPU tensor")
    };
    let x = f32_slice(cpu, l, "gradient")?;
    let mut acc = 0f64;
    for &x in x {
        let x = x as f64;
        acc += x * x;
    }
    Ok(acc)
}

/// The sums of squares of many tensors, computed in parallel, each in element order.
pub fn sums_of_squares(ts: &[&Tensor]) -> Result<Vec<f64>> {
    ts.par_iter().map(|t| sum_of_squares(t)).collect()
}
