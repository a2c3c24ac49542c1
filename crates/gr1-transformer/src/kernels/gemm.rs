//! Linear layers as one matrix product with the bias folded in: `y = bias + x * op(W)`, the
//! output initialised with the bias rows and accumulated into by the GEMM (`beta = 1`), as
//! PyTorch's `addmm` does. This saves the zero fill of the output and a separate pass for the
//! bias that candle's `matmul` + `broadcast_add` make. The GEMM is Intel MKL's `cblas_sgemm`
//! with the `mkl` feature, otherwise the `gemm` crate (candle's own).

use candle_core::{Result, Tensor};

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

/// `c (m x n) += a (m x k) * op(b)`, row-major; `b` is `(n x k)` when `b_transposed`, else
/// `(k x n)`.
fn sgemm_acc(
    a: &[f32],
    b: &[f32],
    c: &mut [f32],
    m: usize,
    n: usize,
    k: usize,
    b_transposed: bool,
) {
    assert!(
        a.len() >= m * k && b.len() >= n * k && c.len() >= m * n,
        "sgemm: buffer sizes"
    );
    #[cfg(feature = "mkl")]
    {
        let (transb, ldb) = if b_transposed { (112, k) } else { (111, n) };
        // SAFETY: sizes checked above.
        unsafe {
            ffi::cblas_sgemm(
                101,
                111,
                transb,
                m as i32,
                n as i32,
                k as i32,
                1.0,
                a.as_ptr(),
                k as i32,
                b.as_ptr(),
                ldb as i32,
                1.0,
                c.as_mut_ptr(),
                n as i32,
            );
        }
    }
    #[cfg(not(feature = "mkl"))]
    {
        let (rhs_cs, rhs_rs) = if b_transposed {
            (k as isize, 1)
        } else {
            (1, n as isize)
        };
        let threads = rayon::current_num_threads();
        let par = if m * n * k > 1 << 20 && threads > 1 {
            gemm::Parallelism::Rayon(threads)
        } else {
            gemm::Parallelism::None
        };
        // SAFETY: sizes checked above; strides describe row-major buffers.
        unsafe {
            gemm::gemm(
                m,
                n,
                k,
                c.as_mut_ptr(),
                1,
                n as isize,
                true,
                a.as_ptr(),
                1,
                k as isize,
                b.as_ptr(),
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
    }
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

/// `bias + x * W^T` (`weight` `(out, in)`, `transposed`) or `bias + x * W` (`weight`
/// `(in, out)`), over the last dimension of `x`. None when not an f32 CPU inference case.
///
/// With the bf16 precision selected ([`super::bf16`]), the product runs as bf16 x bf16 -> f32
/// on AMX; `bf16_weight` caches the rounded weight between calls.
#[cfg_attr(not(feature = "mkl"), allow(unused_variables))]
pub fn linear(
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    transposed: bool,
    bf16_weight: &std::sync::OnceLock<Vec<u16>>,
) -> Option<Result<Tensor>> {
    if !super::fast_ok(&[x, weight]) || bias.is_some_and(|b| !super::fast_ok(&[b])) {
        return None;
    }
    let x = match x.contiguous() {
        Ok(x) => x,
        Err(e) => return Some(Err(e)),
    };
    let (wd0, wd1) = weight.dims2().ok()?;
    let (out_dim, in_dim) = if transposed { (wd0, wd1) } else { (wd1, wd0) };
    if x.dims().last() != Some(&in_dim) {
        return None;
    }
    let rows = x.elem_count() / in_dim.max(1);
    let (xs, xa, xb) = f32_data(&x)?;
    let (ws, wa, wb) = f32_data(weight)?;
    let mut y = match bias {
        Some(b) => {
            let (bs, ba, bb) = f32_data(b)?;
            let bias = slice(&bs, ba, bb);
            if bias.len() != out_dim {
                return None;
            }
            super::filled(rows * out_dim, |y| {
                for row in y.chunks_exact_mut(out_dim) {
                    for (o, &b) in row.iter_mut().zip(bias) {
                        o.write(b);
                    }
                }
            })
        }
        None => vec![0f32; rows * out_dim],
    };
    let (xd, wd) = (slice(&xs, xa, xb), slice(&ws, wa, wb));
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
        super::bf16::gemm_bf16_acc(&x16, w16, &mut y, rows, out_dim, in_dim, transposed);
        let mut shape = x.dims().to_vec();
        *shape.last_mut().expect("rank >= 1") = out_dim;
        return Some(Tensor::from_vec(y, shape, x.device()));
    }
    sgemm_acc(xd, wd, &mut y, rows, out_dim, in_dim, transposed);
    let mut shape = x.dims().to_vec();
    *shape.last_mut().expect("rank >= 1") = out_dim;
    Some(Tensor::from_vec(y, shape, x.device()))
}
