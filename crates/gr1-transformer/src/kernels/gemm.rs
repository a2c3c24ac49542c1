//! Linear layers as one matrix product with the bias folded in: `y = bias + x * op(W)`, the
//! output initialised with the bias rows and accumulated into by the GEMM (`beta = 1`), as
//! PyTorch's `addmm` does. This saves the zero fill of the output and a separate pass for the
//! bias that candle's `matmul` + `broadcast_add` make. The GEMM is Intel MKL's `cblas_sgemm`
//! with the `mkl` feature, otherwise the `gemm` crate (candle's own), its rows split into one
//! band per thread (see `ROW_BAND_ALIGN`).

use candle_core::{CpuStorage, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor};

#[cfg(feature = "mkl")]
mod ffi {
    extern "C" {
        pub fn cblas_sgemm(
            layout: i32,
            transa: i32,
            transb: i32,
            m: i32,
            n: i32,
            k: i32,
            alpha: f32,
            a: *const f32,
            lda: i32,
            b: *const f32,
            ldb: i32,
            beta: f32,
            c: *mut f32,
            ldc: i32,
        );
    }
}

/// A row-major matrix operand of a product: `(rows x cols)` as stored, used as is or
/// transposed.
#[derive(Clone, Copy)]
struct Operand<'a> {
    data: &'a [f32],
    transposed: bool,
}

impl<'a> Operand<'a> {
    fn plain(data: &'a [f32]) -> Self {
        Self {
            data,
            transposed: false,
        }
    }

    fn t(data: &'a [f32]) -> Self {
        Self {
            data,
            transposed: true,
        }
    }
}

/// `c (m x n) = [c +] op(a) (m x k) * op(b) (k x n)`, row-major; an operand stored transposed
/// is `(k x m)` or `(n x k)`. With `accumulate` false, `c` is only written, never read.
///
/// # Safety
/// `c` must point to `m * n` writable f32, initialised when `accumulate`.
unsafe fn sgemm(
    a: Operand<'_>,
    b: Operand<'_>,
    c: *mut f32,
    m: usize,
    n: usize,
    k: usize,
    accumulate: bool,
) {
    assert!(
        a.data.len() >= m * k && b.data.len() >= n * k,
        "sgemm: buffer sizes"
    );
    #[cfg(feature = "mkl")]
    {
        let (transa, lda) = if a.transposed { (112, m) } else { (111, k) };
        let (transb, ldb) = if b.transposed { (112, k) } else { (111, n) };
        // SAFETY: operand sizes checked above, c's by the caller. With beta = 0, MKL does not
        // read c.
        unsafe {
            ffi::cblas_sgemm(
                101,
                transa,
                transb,
                m as i32,
                n as i32,
                k as i32,
                1.0,
                a.data.as_ptr(),
                lda as i32,
                b.data.as_ptr(),
                ldb as i32,
                if accumulate { 1.0 } else { 0.0 },
                c,
                n as i32,
            );
        }
    }
    #[cfg(not(feature = "mkl"))]
    {
        // (column stride, row stride) of each operand as an (m x k) / (k x n) matrix.
        let (lhs_cs, lhs_rs) = if a.transposed {
            (m as isize, 1)
        } else {
            (1, k as isize)
        };
        let (rhs_cs, rhs_rs) = if b.transposed {
            (k as isize, 1)
        } else {
            (1, n as isize)
        };
        let threads = rayon::current_num_threads();
        let bands = if m * n * k > 1 << 20 && threads > 1 {
            threads.min(m.div_ceil(ROW_BAND_ALIGN))
        } else {
            1
        };
        let band = m.div_ceil(bands).next_multiple_of(ROW_BAND_ALIGN);
        let (a_ptr, b_ptr, c_addr) = (
            a.data.as_ptr() as usize,
            b.data.as_ptr() as usize,
            c as usize,
        );
        let one_band = |i: usize| {
            let (r0, r1) = (i * band, ((i + 1) * band).min(m));
            if r0 >= r1 {
                return;
            }
            // SAFETY: operand sizes checked above, c's by the caller; strides describe
            // row-major buffers, and rows r0..r1 of op(a) and c lie within them. With
            // read_dst false, gemm does not read c. Bands write disjoint rows of c.
            unsafe {
                gemm::gemm(
                    r1 - r0,
                    n,
                    k,
                    (c_addr as *mut f32).add(r0 * n),
                    1,
                    n as isize,
                    accumulate,
                    (a_ptr as *const f32).offset(r0 as isize * lhs_rs),
                    lhs_cs,
                    lhs_rs,
                    b_ptr as *const f32,
                    rhs_cs,
                    rhs_rs,
                    1.0,
                    1.0,
                    false,
                    false,
                    false,
                    gemm::Parallelism::None,
                );
            }
        };
        if bands == 1 {
            one_band(0);
        } else {
            use rayon::prelude::*;
            (0..bands).into_par_iter().for_each(one_band);
        }
    }
}

/// Rows of the output per thread are a multiple of this. The `gemm` crate's result for an
/// element depends only on `k` (its depth blocking), not on which rows or columns one call
/// covers, so splitting the rows over the threads gives the single call's bits (a test checks
/// it). On the shapes of training (16,400 x 384 <-> 1536, and the weight gradients' 16,400-long
/// sums) this banding ran 0-12% faster than the crate's own threading on 2 cores, and a
/// fine-tuning step of the official configuration 10-12% faster (docs/PERFORMANCE.md).
#[cfg(not(feature = "mkl"))]
const ROW_BAND_ALIGN: usize = 16;

/// `op(a) * op(b)` into a fresh `(m x n)` vector, without zero-filling it first.
fn product(a: Operand<'_>, b: Operand<'_>, m: usize, n: usize, k: usize) -> Vec<f32> {
    if k == 0 {
        return vec![0.0; m * n];
    }
    super::filled(m * n, |c| {
        // SAFETY: c holds m * n elements; sgemm with accumulate = false writes every one of
        // them and reads none.
        unsafe { sgemm(a, b, c.as_mut_ptr() as *mut f32, m, n, k, false) }
    })
}

fn f32_data(t: &Tensor) -> Option<(candle_core::StorageRef<'_>, usize, usize)> {
    let (s, l) = t.storage_and_layout();
    let (start, end) = l.contiguous_offsets()?;
    match &*s {
        candle_core::Storage::Cpu(candle_core::CpuStorage::F32(_)) => Some((s, start, end)),
        _ => None,
    }
}

fn slice<'a>(s: &'a candle_core::StorageRef<'_>, start: usize, end: usize) -> &'a [f32] {
    match &**s {
        candle_core::Storage::Cpu(candle_core::CpuStorage::F32(v)) => &v[start..end],
        _ => unreachable!("checked by f32_data"),
    }
}

/// `rows` copies of `bias`, the initial value of a linear layer's output.
fn bias_rows(bias: &[f32], rows: usize) -> Vec<f32> {
    super::filled(rows * bias.len(), |y| {
        if bias.is_empty() {
            return;
        }
        for row in y.chunks_exact_mut(bias.len()) {
            for (o, &b) in row.iter_mut().zip(bias) {
                o.write(b);
            }
        }
    })
}

/// `bias + x * op(W)` on row-major slices: `x` `(rows x in)`, `w` `(out x in)` when
/// `transposed`, else `(in x out)`; returns `(rows x out)`.
fn linear_f32(
    x: &[f32],
    w: &[f32],
    bias: Option<&[f32]>,
    rows: usize,
    in_dim: usize,
    out_dim: usize,
    transposed: bool,
) -> Vec<f32> {
    let w = Operand {
        data: w,
        transposed,
    };
    match bias {
        Some(bias) => {
            let mut y = bias_rows(bias, rows);
            if in_dim > 0 {
                // SAFETY: y holds rows * out_dim initialised elements.
                unsafe {
                    sgemm(
                        Operand::plain(x),
                        w,
                        y.as_mut_ptr(),
                        rows,
                        out_dim,
                        in_dim,
                        true,
                    )
                };
            }
            y
        }
        None => product(Operand::plain(x), w, rows, out_dim, in_dim),
    }
}

/// `bias + x * W^T` (`weight` `(out, in)`, `transposed`) or `bias + x * W` (`weight`
/// `(in, out)`), over the last dimension of `x`. None when not an f32 CPU case.
///
/// Where `x`, `weight` or `bias` track gradients, the layer is one autograd node ([`LinearOp`])
/// that keeps only its inputs; candle's `matmul` + `broadcast_add` composition also keeps the
/// product before the bias, and its backward pass makes several passes of the output's size.
///
/// With the bf16 precision selected ([`super::bf16`]), the inference product runs as bf16 x
/// bf16 -> f32 on AMX; `bf16_weight` caches the rounded weight between calls.
#[cfg_attr(not(feature = "mkl"), allow(unused_variables))]
pub fn linear(
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    transposed: bool,
    bf16_weight: &std::sync::OnceLock<Vec<u16>>,
) -> Option<Result<Tensor>> {
    let mut inputs = vec![x, weight];
    inputs.extend(bias);
    if !super::fast_f32_cpu(&inputs) {
        return None;
    }
    let (wd0, wd1) = weight.dims2().ok()?;
    let (out_dim, in_dim) = if transposed { (wd0, wd1) } else { (wd1, wd0) };
    if x.dims().last() != Some(&in_dim) || bias.is_some_and(|b| b.dims() != [out_dim]) {
        return None;
    }
    if inputs.iter().any(|t| t.track_op()) {
        return Some(LinearOp { transposed }.apply(x, weight, bias));
    }
    let x = match x.contiguous() {
        Ok(x) => x,
        Err(e) => return Some(Err(e)),
    };
    let rows = x.elem_count() / in_dim.max(1);
    let (xs, xa, xb) = f32_data(&x)?;
    let (ws, wa, wb) = f32_data(weight)?;
    let bias_data = match bias {
        Some(b) => Some(f32_data(b)?),
        None => None,
    };
    let bias = bias_data.as_ref().map(|(bs, ba, bb)| slice(bs, *ba, *bb));
    let (xd, wd) = (slice(&xs, xa, xb), slice(&ws, wa, wb));
    let mut shape = x.dims().to_vec();
    *shape.last_mut().expect("rank >= 1") = out_dim;
    #[cfg(feature = "mkl")]
    if super::bf16::precision() == super::bf16::Precision::Bf16 {
        use rayon::prelude::*;
        let w16 = bf16_weight.get_or_init(|| super::bf16::to_bf16_vec(wd));
        let mut x16 = vec![0u16; xd.len()];
        x16.par_chunks_mut(1 << 14)
            .zip(xd.par_chunks(1 << 14))
            .for_each(|(o, i)| {
                o.iter_mut()
                    .zip(i)
                    .for_each(|(o, &v)| *o = super::bf16::to_bf16(v))
            });
        let mut y = match bias {
            Some(b) => bias_rows(b, rows),
            None => vec![0f32; rows * out_dim],
        };
        super::bf16::gemm_bf16_acc(&x16, w16, &mut y, rows, out_dim, in_dim, transposed);
        return Some(Tensor::from_vec(y, shape, x.device()));
    }
    let y = linear_f32(xd, wd, bias, rows, in_dim, out_dim, transposed);
    Some(Tensor::from_vec(y, shape, x.device()))
}

/// Column sums of a row-major `(rows x cols)` matrix, in a fixed order (partial sums over
/// blocks of rows, added in block order), so that runs and resumes agree bit for bit.
fn column_sums(g: &[f32], cols: usize) -> Vec<f32> {
    use rayon::prelude::*;
    const BLOCK_ROWS: usize = 256;
    let mut out = vec![0f32; cols];
    if cols == 0 || g.is_empty() {
        return out;
    }
    let partial: Vec<Vec<f32>> = g
        .par_chunks(BLOCK_ROWS * cols)
        .map(|block| {
            let mut s = vec![0f32; cols];
            for row in block.chunks_exact(cols) {
                s.iter_mut().zip(row).for_each(|(a, &v)| *a += v);
            }
            s
        })
        .collect();
    for p in partial {
        out.iter_mut().zip(p).for_each(|(a, v)| *a += v);
    }
    out
}

/// A linear layer as one autograd node, for training: `y = bias + x * op(W)` forward with the
/// bias-initialised GEMM, and a backward pass of two GEMMs and a column sum, `dX = G op(W)^T`,
/// `dW = G^T X` (`X^T G` in the `(in, out)` orientation), `dB = Σ_rows G`, each computed only
/// for an input that tracks gradients. It keeps `x`, `W` and the bias, nothing else.
struct LinearOp {
    /// `W` is `(out, in)` (`torch.nn.Linear`), else `(in, out)` (GPT-2's `Conv1D`).
    transposed: bool,
}

impl LinearOp {
    fn apply(self, x: &Tensor, weight: &Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
        let (x, w) = (x.contiguous()?, weight.contiguous()?);
        match bias {
            Some(b) => x.apply_op3_arc(&w, &b.contiguous()?, std::sync::Arc::new(Box::new(self))),
            None => x.apply_op2_arc(&w, std::sync::Arc::new(Box::new(self))),
        }
    }

    /// `(out, in)` of the weight.
    fn dims(&self, w: &Layout) -> Result<(usize, usize)> {
        let (d0, d1) = w.shape().dims2()?;
        Ok(if self.transposed { (d0, d1) } else { (d1, d0) })
    }

    fn forward(
        &self,
        x: (&CpuStorage, &Layout),
        w: (&CpuStorage, &Layout),
        b: Option<(&CpuStorage, &Layout)>,
    ) -> Result<(CpuStorage, Shape)> {
        let xd = super::contiguous_f32(x.0, x.1, "linear input")?;
        let wd = super::contiguous_f32(w.0, w.1, "linear weight")?;
        let bd = match b {
            Some((s, l)) => Some(super::contiguous_f32(s, l, "linear bias")?),
            None => None,
        };
        let (out_dim, in_dim) = self.dims(w.1)?;
        if x.1.dims().last() != Some(&in_dim) || bd.is_some_and(|b| b.len() != out_dim) {
            candle_core::bail!(
                "linear: input {:?}, weight {:?}, bias {:?}",
                x.1.dims(),
                w.1.dims(),
                bd.map(|b| b.len())
            )
        }
        let rows = xd.len() / in_dim.max(1);
        let y = linear_f32(xd, wd, bd, rows, in_dim, out_dim, self.transposed);
        let mut shape = x.1.dims().to_vec();
        *shape.last_mut().expect("rank >= 1") = out_dim;
        Ok((CpuStorage::F32(y), shape.into()))
    }

    fn backward(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: Option<&Tensor>,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let need = (x.track_op(), w.track_op(), b.is_some_and(|b| b.track_op()));
        linear_backward(x, w, b.is_some(), self.transposed, grad, need)
    }
}

/// `bias + x * op(W)` for f32 CPU tensors with no autograd node and no bf16 rounding: the
/// forward pass of [`LinearOp`], for fused ops that record their own backward pass.
pub(crate) fn linear_forward(
    x: &Tensor,
    w: &Tensor,
    b: Option<&Tensor>,
    transposed: bool,
) -> Result<Tensor> {
    let (x, w) = (x.detach().contiguous()?, w.detach().contiguous()?);
    let b = b.map(|b| b.detach().contiguous()).transpose()?;
    let op = LinearOp { transposed };
    match &b {
        Some(b) => x.apply_op3_no_bwd(&w, b, &op),
        None => x.apply_op2_no_bwd(&w, &op),
    }
}

/// The backward pass of a linear layer `bias + x * op(W)` for the output's gradient `grad`:
/// `(dX, dW, dB)`, each computed only where `need` asks (`dB` also needs `has_bias`).
pub(crate) fn linear_backward(
    x: &Tensor,
    w: &Tensor,
    has_bias: bool,
    transposed: bool,
    grad: &Tensor,
    (need_x, need_w, need_b): (bool, bool, bool),
) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
    let g = grad.detach().contiguous()?;
    let (x, w) = (x.contiguous()?, w.contiguous()?);
    let (out_dim, in_dim) = LinearOp { transposed }.dims(w.layout())?;
    let rows = x.elem_count() / in_dim.max(1);
    let dev = x.device();
    let (xs, xa, xb) = f32_data(&x).ok_or_else(|| candle_core::Error::Msg("linear: x".into()))?;
    let (ws, wa, wb) = f32_data(&w).ok_or_else(|| candle_core::Error::Msg("linear: W".into()))?;
    let (gs, ga, gb) = f32_data(&g).ok_or_else(|| candle_core::Error::Msg("linear: G".into()))?;
    let (xd, wd, gd) = (slice(&xs, xa, xb), slice(&ws, wa, wb), slice(&gs, ga, gb));
    if gd.len() != rows * out_dim {
        candle_core::bail!(
            "linear backward: gradient {:?} for input {:?}, weight {:?}",
            g.dims(),
            x.dims(),
            w.dims()
        )
    }
    let dx = if need_x {
        // (rows x out) * (out x in): W as stored when (out, in), transposed when (in, out).
        let w_out_in = Operand {
            data: wd,
            transposed: !transposed,
        };
        let dx = product(Operand::plain(gd), w_out_in, rows, in_dim, out_dim);
        Some(Tensor::from_vec(dx, x.shape(), dev)?)
    } else {
        None
    };
    let dw = if need_w {
        let dw = if transposed {
            product(Operand::t(gd), Operand::plain(xd), out_dim, in_dim, rows)
        } else {
            product(Operand::t(xd), Operand::plain(gd), in_dim, out_dim, rows)
        };
        Some(Tensor::from_vec(dw, w.shape(), dev)?)
    } else {
        None
    };
    let db = if need_b && has_bias {
        Some(Tensor::from_vec(column_sums(gd, out_dim), out_dim, dev)?)
    } else {
        None
    };
    Ok((dx, dw, db))
}

impl CustomOp2 for LinearOp {
    fn name(&self) -> &'static str {
        "gr1-linear"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        self.forward((s1, l1), (s2, l2), None)
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (dx, dw, _) = self.backward(x, w, None, grad)?;
        Ok((dx, dw))
    }
}

impl CustomOp3 for LinearOp {
    fn name(&self) -> &'static str {
        "gr1-linear"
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
        self.forward((s1, l1), (s2, l2), Some((s3, l3)))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        self.backward(x, w, Some(b), grad)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn data(len: usize, seed: usize) -> Vec<f32> {
        (0..len)
            .map(|i| ((i * 7919 + seed * 104_729) % 2001) as f32 / 1000.0 - 1.0)
            .collect()
    }

    /// The product in f64, from the operands as stored.
    fn reference(a: Operand<'_>, b: Operand<'_>, m: usize, n: usize, k: usize) -> Vec<f64> {
        let at = |i: usize, p: usize| {
            f64::from(if a.transposed {
                a.data[p * m + i]
            } else {
                a.data[i * k + p]
            })
        };
        let bt = |p: usize, j: usize| {
            f64::from(if b.transposed {
                b.data[j * k + p]
            } else {
                b.data[p * n + j]
            })
        };
        let mut c = vec![0f64; m * n];
        for i in 0..m {
            for j in 0..n {
                c[i * n + j] = (0..k).map(|p| at(i, p) * bt(p, j)).sum();
            }
        }
        c
    }

    /// Banding the rows over the threads gives the bits of one single-threaded call, for every
    /// orientation, with and without accumulating, on sizes that are not multiples of the band
    /// alignment, with 3 threads (so the last band is short).
    #[cfg(not(feature = "mkl"))]
    #[test]
    fn banded_products_equal_one_call_bit_for_bit() {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(3)
            .build()
            .unwrap();
        for (m, n, k) in [
            (203usize, 77usize, 300usize),
            (50, 1031, 65),
            (1, 2048, 600),
        ] {
            let (ad, bd) = (data(m * k, 1), data(k * n, 2));
            for (ta, tb) in [(false, false), (false, true), (true, false), (true, true)] {
                let (a, b) = (
                    Operand {
                        data: &ad,
                        transposed: ta,
                    },
                    Operand {
                        data: &bd,
                        transposed: tb,
                    },
                );
                for accumulate in [false, true] {
                    let start = data(m * n, 3);
                    let mut banded = start.clone();
                    pool.install(|| unsafe {
                        sgemm(a, b, banded.as_mut_ptr(), m, n, k, accumulate)
                    });
                    let mut single = start.clone();
                    let (lcs, lrs) = if ta { (m as isize, 1) } else { (1, k as isize) };
                    let (rcs, rrs) = if tb { (k as isize, 1) } else { (1, n as isize) };
                    unsafe {
                        gemm::gemm(
                            m,
                            n,
                            k,
                            single.as_mut_ptr(),
                            1,
                            n as isize,
                            accumulate,
                            ad.as_ptr(),
                            lcs,
                            lrs,
                            bd.as_ptr(),
                            rcs,
                            rrs,
                            1.0,
                            1.0,
                            false,
                            false,
                            false,
                            gemm::Parallelism::None,
                        )
                    };
                    let case = format!("{m}x{n}x{k} ta {ta} tb {tb} acc {accumulate}");
                    assert!(
                        banded
                            .iter()
                            .zip(&single)
                            .all(|(x, y)| x.to_bits() == y.to_bits()),
                        "{case}: banded differs from one call"
                    );
                    let r = reference(a, b, m, n, k);
                    for ((&got, &want), &s) in banded.iter().zip(&r).zip(&start) {
                        let want = want + if accumulate { f64::from(s) } else { 0.0 };
                        assert!(
                            (f64::from(got) - want).abs() < 1e-3,
                            "{case}: {got} vs {want}"
                        );
                    }
                }
            }
        }
    }
}
