//! Linear layers as one matrix product with the bias folded in: `y = bias + x * op(W)`, the
//! output initialised with the bias rows and accumulated into by the GEMM (`beta = 1`), as
//! PyTorch's `addmm` does. This saves the zero fill of the output and a separate pass for the
//! bias that candle's `matmul` + `broadcast_add` make. The GEMM is Intel MKL's `cblas_sgemm`
//! with the `mkl` feature, otherwise the `gemm` crate (candle's own).

use candle_core::{CpuStorage, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor};

use crate::bf16::Precision;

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
pub(crate) struct Operand<'a> {
    data: &'a [f32],
    transposed: bool,
}

impl<'a> Operand<'a> {
    pub(crate) fn plain(data: &'a [f32]) -> Self {
        Self {
            data,
            transposed: false,
        }
    }

    pub(crate) fn t(data: &'a [f32]) -> Self {
        Self {
            data,
            transposed: true,
        }
    }
}

/// `c (m x n) = [c +] op(a) (m x k) * op(b) (k x n)`, row-major; an operand stored transposed
/// is `(k x m)` or `(n x k)`. With `accumulate` false, `c` is only written, never read. The
/// `gemm` crate runs it on up to `threads` threads (MKL on its own).
///
/// # Safety
/// `c` must point to `m * n` writable f32, initialised when `accumulate`.
unsafe fn sgemm(
    a: Operand<'_>,
    b: Operand<'_>,
    c: *mut f32,
    (m, n, k): (usize, usize, usize),
    accumulate: bool,
    threads: usize,
) {
    assert!(
        a.data.len() >= m * k && b.data.len() >= n * k,
        "sgemm: buffer sizes"
    );
    crate::flops::count(m, n, k);
    #[cfg(feature = "mkl")]
    let _ = threads;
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
        let big = m * n * k > 1 << 20 && threads > 1;
        // One call of the gemm crate over the rows `rows` of `op(a)` and `c`, on `par`.
        let rows_on =
            |rows: std::ops::Range<usize>, c: crate::util::SyncPtr, par: gemm::Parallelism| {
                // SAFETY: operand sizes checked above, c's by the caller; row `r` of `op(a)` starts
                // `r * lhs_rs` elements in, of c `r * n`; strides describe row-major buffers. With
                // read_dst false, gemm does not read c.
                unsafe {
                    gemm::gemm(
                        rows.len(),
                        n,
                        k,
                        c.at(rows.start * n),
                        1,
                        n as isize,
                        accumulate,
                        a.data.as_ptr().offset(rows.start as isize * lhs_rs),
                        lhs_cs,
                        lhs_rs,
                        b.data.as_ptr(),
                        rhs_cs,
                        rhs_rs,
                        1.0,
                        1.0,
                        false,
                        false,
                        false,
                        par,
                    );
                }
            };
        let c = crate::util::SyncPtr(c);
        if big && m >= SPLIT_MIN_ROWS * threads {
            // Each thread its own block of rows: on GR-1's shapes 5-7% faster (sums over all
            // its shapes, interleaved) than the gemm crate's own split. Each output is the same
            // dot product in the same order either way (the k blocking depends on k alone), so
            // the values are too (tested).
            let per = m.div_ceil(threads).next_multiple_of(64);
            rayon::scope(|s| {
                for start in (per..m).step_by(per) {
                    s.spawn(move |_| {
                        rows_on(start..m.min(start + per), c, gemm::Parallelism::None)
                    });
                }
                rows_on(0..per.min(m), c, gemm::Parallelism::None);
            });
        } else if big {
            rows_on(0..m, c, gemm::Parallelism::Rayon(threads));
        } else {
            rows_on(0..m, c, gemm::Parallelism::None);
        }
    }
}

/// Products with at least this many rows a thread split their rows between the threads
/// themselves (see [`sgemm`]).
#[cfg(not(feature = "mkl"))]
const SPLIT_MIN_ROWS: usize = 256;

/// `op(a) * op(b)` into a fresh `(m x n)` vector, without zero-filling it first.
pub(crate) fn product(a: Operand<'_>, b: Operand<'_>, m: usize, n: usize, k: usize) -> Vec<f32> {
    product_on(a, b, (m, n, k), rayon::current_num_threads())
}

/// [`product`] on up to `threads` threads.
pub(crate) fn product_on(
    a: Operand<'_>,
    b: Operand<'_>,
    (m, n, k): (usize, usize, usize),
    threads: usize,
) -> Vec<f32> {
    if k == 0 {
        return vec![0.0; m * n];
    }
    crate::util::filled(m * n, |c| {
        // SAFETY: c holds m * n elements; sgemm with accumulate = false writes every one of
        // them and reads none.
        unsafe { sgemm(a, b, c.as_mut_ptr() as *mut f32, (m, n, k), false, threads) }
    })
}

/// Sums over at least this many rows run as two halves (see [`row_sum_product`]).
const SPLIT_ROWS: usize = 2048;

/// `aᵀ b` `(m x n)` for `a` `(k x m)` and `b` `(k x n)`, row-major: a weight gradient, whose
/// sum runs over the `k` rows of the batch (8,240 for a decoder layer at batch 4). The `gemm`
/// crate splits such a product over its output, where each thread then streams all `k` rows;
/// timed alone on the decoders' shapes it ran at 145-185 GFLOP/s on two cores against
/// 180-260 for the forward products. Here a long sum runs as two halves of the rows, each on
/// half the threads, added in order: 160-220 GFLOP/s on the same shapes. The halves do not
/// depend on the thread count, so neither do the values.
pub(crate) fn row_sum_product(a: &[f32], b: &[f32], (m, n, k): (usize, usize, usize)) -> Vec<f32> {
    use rayon::prelude::*;
    if k < SPLIT_ROWS {
        return product(Operand::t(a), Operand::plain(b), m, n, k);
    }
    let h = k / 2;
    let threads = rayon::current_num_threads();
    let first_threads = (threads / 2).max(1);
    let ((a1, a2), (b1, b2)) = (a.split_at(h * m), b.split_at(h * n));
    let (mut first, second) = rayon::join(
        || product_on(Operand::t(a1), Operand::plain(b1), (m, n, h), first_threads),
        || {
            let rest = threads.saturating_sub(first_threads).max(1);
            product_on(Operand::t(a2), Operand::plain(b2), (m, n, k - h), rest)
        },
    );
    first
        .par_chunks_mut(crate::util::PAR_MIN)
        .zip(second.par_chunks(crate::util::PAR_MIN))
        .for_each(|(f, s)| f.iter_mut().zip(s).for_each(|(f, s)| *f += s));
    first
}

pub(crate) fn f32_data(t: &Tensor) -> Option<(candle_core::StorageRef<'_>, usize, usize)> {
    let (s, l) = t.storage_and_layout();
    let (start, end) = l.contiguous_offsets()?;
    match &*s {
        candle_core::Storage::Cpu(candle_core::CpuStorage::F32(_)) => Some((s, start, end)),
        _ => None,
    }
}

pub(crate) fn slice<'a>(s: &'a candle_core::StorageRef<'_>, start: usize, end: usize) -> &'a [f32] {
    match &**s {
        candle_core::Storage::Cpu(candle_core::CpuStorage::F32(v)) => &v[start..end],
        _ => unreachable!("checked by f32_data"),
    }
}

/// `rows` copies of `bias`, the initial value of a linear layer's output, written in parallel
/// blocks of rows (on one thread, the copy of a decoder layer's 50 MB output held the other
/// core idle before its product).
fn bias_rows(bias: &[f32], rows: usize) -> Vec<f32> {
    use rayon::prelude::*;
    crate::util::filled(rows * bias.len(), |y| {
        if bias.is_empty() {
            return;
        }
        let rows_per_task = (crate::util::PAR_MIN / bias.len()).max(1);
        y.par_chunks_mut(rows_per_task * bias.len())
            .for_each(|block| {
                for row in block.chunks_exact_mut(bias.len()) {
                    for (o, &b) in row.iter_mut().zip(bias) {
                        o.write(b);
                    }
                }
            });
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
                        (rows, out_dim, in_dim),
                        true,
                        rayon::current_num_threads(),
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
/// With [`Precision::Bf16`] (the `mkl` build), the inference product runs as bf16 x bf16 ->
/// f32 on AMX; `bf16_weight` caches the rounded weight between calls. The caller has checked
/// that the tensors are f32 on the CPU ([`crate::linear`]).
#[cfg_attr(not(feature = "mkl"), allow(unused_variables))]
pub(crate) fn linear(
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    transposed: bool,
    precision: Precision,
    bf16_weight: &std::sync::OnceLock<Vec<u16>>,
) -> Option<Result<Tensor>> {
    let mut inputs = vec![x, weight];
    inputs.extend(bias);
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
    if precision == Precision::Bf16 {
        use rayon::prelude::*;
        let w16 = bf16_weight.get_or_init(|| crate::bf16::to_bf16_vec(wd));
        let mut x16 = vec![0u16; xd.len()];
        x16.par_chunks_mut(1 << 14)
            .zip(xd.par_chunks(1 << 14))
            .for_each(|(o, i)| {
                o.iter_mut()
                    .zip(i)
                    .for_each(|(o, &v)| *o = crate::bf16::to_bf16(v))
            });
        let mut y = match bias {
            Some(b) => bias_rows(b, rows),
            None => vec![0f32; rows * out_dim],
        };
        crate::bf16::gemm_bf16_acc(&x16, w16, &mut y, rows, out_dim, in_dim, transposed);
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
        let xd = crate::util::contiguous_f32(x.0, x.1, "linear input")?;
        let wd = crate::util::contiguous_f32(w.0, w.1, "linear weight")?;
        let bd = match b {
            Some((s, l)) => Some(crate::util::contiguous_f32(s, l, "linear bias")?),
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
    let (values, shape) = linear_values(x, w, b, transposed)?;
    Tensor::from_vec(values, shape, x.device())
}

/// [`linear_forward`]'s values and shape, for an op that hands them over as its own result.
pub(crate) fn linear_values(
    x: &Tensor,
    w: &Tensor,
    b: Option<&Tensor>,
    transposed: bool,
) -> Result<(Vec<f32>, Shape)> {
    let (x, w) = (x.detach().contiguous()?, w.detach().contiguous()?);
    let b = b.map(|b| b.detach().contiguous()).transpose()?;
    fn cpu<'a>(s: &'a candle_core::StorageRef<'_>, what: &str) -> Result<&'a CpuStorage> {
        match &**s {
            candle_core::Storage::Cpu(c) => Ok(c),
            _ => candle_core::bail!("linear: {what} is not a CPU tensor"),
        }
    }
    let (xs, xl) = x.storage_and_layout();
    let (ws, wl) = w.storage_and_layout();
    let bs = b.as_ref().map(|b| b.storage_and_layout());
    let bias = match &bs {
        Some((s, l)) => Some((cpu(s, "the bias")?, *l)),
        None => None,
    };
    let op = LinearOp { transposed };
    match op.forward(
        (cpu(&xs, "the input")?, xl),
        (cpu(&ws, "the weight")?, wl),
        bias,
    )? {
        (CpuStorage::F32(v), shape) => Ok((v, shape)),
        _ => candle_core::bail!("linear: f32 expected"),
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
            row_sum_product(gd, xd, (out_dim, in_dim, rows))
        } else {
            row_sum_product(xd, gd, (in_dim, out_dim, rows))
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

    fn sample(n: usize, seed: usize) -> Vec<f32> {
        (0..n)
            .map(|i| ((i * 7919 + seed * 104_729) % 2003) as f32 / 1001.5 - 1.0)
            .collect()
    }

    /// The bits of what `f` returns, run in a pool of `threads` threads.
    fn bits_on(threads: usize, f: &(dyn Fn() -> Vec<f32> + Sync)) -> Vec<u32> {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .expect("a pool");
        pool.install(f).iter().map(|v| v.to_bits()).collect()
    }

    /// Products split by rows between the threads (on 2 and 3 threads, a row count that is no
    /// multiple of the blocks) give the bits of one thread's product, with either operand
    /// transposed and when accumulating into bias rows; and they are the product (f64 sums).
    #[test]
    fn products_split_by_rows_give_one_threads_bits() {
        let (m, n, k) = (3 * 256 + 37, 33usize, 70usize);
        let (a, b) = (sample(m * k, 3), sample(k * n, 4));
        let bias = sample(n, 5);
        let at: Vec<f32> = (0..k * m).map(|o| a[(o % m) * k + o / m]).collect();
        let cases: [&(dyn Fn() -> Vec<f32> + Sync); 3] = [
            &|| product(Operand::plain(&a), Operand::plain(&b), m, n, k),
            &|| product(Operand::t(&at), Operand::t(&b), m, n, k),
            &|| linear_f32(&a, &b, Some(&bias), m, k, n, false),
        ];
        for (i, case) in cases.iter().enumerate() {
            let one = bits_on(1, case);
            assert_eq!(one, bits_on(2, case), "case {i}, 2 threads");
            assert_eq!(one, bits_on(3, case), "case {i}, 3 threads");
        }
        let split = bits_on(2, cases[2]);
        let err = (0..m * n)
            .map(|o| {
                let (i, j) = (o / n, o % n);
                let exact: f64 = bias[j] as f64
                    + (0..k)
                        .map(|p| a[i * k + p] as f64 * b[p * n + j] as f64)
                        .sum::<f64>();
                (f32::from_bits(split[o]) as f64 - exact).abs()
            })
            .fold(0f64, f64::max);
        assert!(err < 1e-4, "{err}");
    }

    /// The two-halves weight-gradient product against one product over all rows (to float
    /// rounding), with an odd row count above the split; and the same bits on one thread as on
    /// three, since the halves do not depend on the threads.
    #[test]
    fn row_sums_in_halves_match_one_product_on_any_thread_count() {
        let (m, n, k) = (37usize, 21usize, SPLIT_ROWS + 301);
        let (a, b) = (sample(k * m, 1), sample(k * n, 2));
        let whole = product(Operand::t(&a), Operand::plain(&b), m, n, k);
        let on = |threads: usize| bits_on(threads, &|| row_sum_product(&a, &b, (m, n, k)));
        let (one, three) = (on(1), on(3));
        assert_eq!(one, three);
        let one: Vec<f32> = one.into_iter().map(f32::from_bits).collect();
        // Against the sums in f64, the halves are as close as the single product.
        let exact: Vec<f64> = (0..m * n)
            .map(|o| {
                let (i, j) = (o / n, o % n);
                (0..k)
                    .map(|r| a[r * m + i] as f64 * b[r * n + j] as f64)
                    .sum()
            })
            .collect();
        let err = |v: &[f32]| {
            v.iter()
                .zip(&exact)
                .map(|(x, e)| (*x as f64 - e).abs())
                .fold(0f64, f64::max)
        };
        let (halves, single) = (err(&one), err(&whole));
        assert!(
            halves < 1e-4 && halves < 4.0 * single + 1e-6,
            "{halves} against {single}"
        );
        // Short sums take the single product.
        let short = row_sum_product(&a[..100 * m], &b[..100 * n], (m, n, 100));
        assert_eq!(
            short,
            product(
                Operand::t(&a[..100 * m]),
                Operand::plain(&b[..100 * n]),
                m,
                n,
                100
            )
        );
    }
}
