//! The optimiser's element-wise work on the CPU as in-place passes over f32 buffers.
//!
//! Written as candle tensor ops, one AdamW update allocates about a dozen temporaries the size
//! of the parameter (the moments' affine maps, the square, the bias corrections, the
//! denominator...); over GR-1's 46M trainable parameters that is a second of allocation and
//! memory traffic per step. Here the first moment, the second moment and the parameter are each
//! updated in place in one parallel pass, with the same f32 operations in the same order as the
//! composition, so the result is bit for bit the same (a test says so). Other devices and
//! dtypes take the composition.

use candle_core::{
    CpuStorage, DType, Device, InplaceOp1, InplaceOp2, InplaceOp3, Layout, Result, Tensor,
};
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

/// `moment = beta * moment + (1 - beta) * g` (or `g * g` for the second moment), in place.
struct MomentUpdate {
    beta: f32,
    one_minus_beta: f32,
    square: bool,
}

impl InplaceOp2 for MomentUpdate {
    fn name(&self) -> &'static str {
        "adamw-moment"
    }

    fn cpu_fwd(
        &self,
        s1: &mut CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<()> {
        let m = f32_slice_mut(s1, l1, "AdamW moment")?;
        let g = f32_slice(s2, l2, "AdamW gradient")?;
        if m.len() != g.len() {
            candle_core::bail!(
                "AdamW: moment of {} elements, gradient of {}",
                m.len(),
                g.len()
            )
        }
        let (b, ob, square) = (self.beta, self.one_minus_beta, self.square);
        m.par_chunks_mut(CHUNK)
            .zip(g.par_chunks(CHUNK))
            .for_each(|(m, g)| {
                for (m, &g) in m.iter_mut().zip(g) {
                    // The composition's order: affine(beta) + affine(sq(g), 1 - beta).
                    let g = if square { g * g } else { g };
                    *m = *m * b + g * ob;
                }
            });
        Ok(())
    }
}

/// `p = p * keep - lr * (m / c1) / (sqrt(v / c2) + eps)`, in place.
struct ParamUpdate {
    keep: Option<f32>,
    inv_c1: f32,
    inv_c2: f32,
    eps: f32,
    lr: f32,
}

impl InplaceOp3 for ParamUpdate {
    fn name(&self) -> &'static str {
        "adamw-param"
    }

    fn cpu_fwd(
        &self,
        s1: &mut CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<()> {
        let p = f32_slice_mut(s1, l1, "AdamW parameter")?;
        let m = f32_slice(s2, l2, "AdamW first moment")?;
        let v = f32_slice(s3, l3, "AdamW second moment")?;
        if p.len() != m.len() || p.len() != v.len() {
            candle_core::bail!(
                "AdamW: parameter of {} elements, moments of {} and {}",
                p.len(),
                m.len(),
                v.len()
            )
        }
        let ParamUpdate {
            keep,
            inv_c1,
            inv_c2,
            eps,
            lr,
        } = *self;
        p.par_chunks_mut(CHUNK)
            .zip(m.par_chunks(CHUNK).zip(v.par_chunks(CHUNK)))
            .for_each(|(p, (m, v))| {
                for ((p, &m), &v) in p.iter_mut().zip(m).zip(v) {
                    let decayed = match keep {
                        Some(k) => *p * k,
                        None => *p,
                    };
                    let denom = (v * inv_c2).sqrt() + eps;
                    *p = decayed - (m * inv_c1) / denom * lr;
                }
            });
        Ok(())
    }
}

/// One AdamW update of `p` with gradient `g`, moments `m` and `v` updated in place. `keep` is
/// the decoupled decay factor `1 - lr * weight_decay` where the parameter decays; `c1`, `c2`
/// are the bias corrections `1 - beta^t`. All four tensors must be f32 CPU tensors of one size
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
) -> Result<()> {
    let g = g.contiguous()?;
    m.inplace_op2(
        &g,
        &MomentUpdate {
            beta: b1 as f32,
            one_minus_beta: (1.0 - b1) as f32,
            square: false,
        },
    )?;
    v.inplace_op2(
        &g,
        &MomentUpdate {
            beta: b2 as f32,
            one_minus_beta: (1.0 - b2) as f32,
            square: true,
        },
    )?;
    p.inplace_op3(
        m,
        v,
        &ParamUpdate {
            keep: keep.map(|k| k as f32),
            inv_c1: (1.0 / c1) as f32,
            inv_c2: (1.0 / c2) as f32,
            eps: eps as f32,
            lr: lr as f32,
        },
    )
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
