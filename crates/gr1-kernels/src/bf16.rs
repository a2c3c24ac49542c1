//! The bf16 inference path: linear layers as bf16 x bf16 -> f32 matrix products, which MKL runs
//! on AMX / AVX512-BF16 tiles (`cblas_gemm_bf16bf16f32`, f32 accumulation). Activations are
//! rounded to bf16 (round to nearest even) on the way in; outputs, biases, norms, softmax and
//! attention stay f32. Chosen with [`crate::Kernels::with_precision`]; available when gr1 is
//! built with the `mkl` feature ([`available`]).

/// Numeric precision of the linear layers at inference.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum Precision {
    /// f32 everywhere.
    #[default]
    F32,
    /// bf16 operands, f32 accumulation (MKL + AMX).
    Bf16,
}

/// Whether this build has the bf16 path (the `mkl` feature).
pub fn available() -> bool {
    cfg!(feature = "mkl")
}

/// f32 -> bf16 bits, round to nearest even (NaN stays NaN).
#[inline]
pub fn to_bf16(x: f32) -> u16 {
    let bits = x.to_bits();
    if x.is_nan() {
        return ((bits >> 16) | 0x40) as u16;
    }
    let round = 0x7fff + ((bits >> 16) & 1);
    ((bits + round) >> 16) as u16
}

/// Rounds a slice to bf16.
pub fn to_bf16_vec(x: &[f32]) -> Vec<u16> {
    x.iter().map(|&v| to_bf16(v)).collect()
}

#[cfg(feature = "mkl")]
mod ffi {
    // MKL's CBLAS, LP64 (MKL_INT = i32). Linked through candle's intel-mkl-src.
    extern "C" {
        pub fn cblas_gemm_bf16bf16f32(
            layout: i32,
            transa: i32,
            transb: i32,
            m: i32,
            n: i32,
            k: i32,
            alpha: f32,
            a: *const u16,
            lda: i32,
            b: *const u16,
            ldb: i32,
            beta: f32,
            c: *mut f32,
            ldc: i32,
        );
    }
}

/// `c (m x n) += a (m x k, bf16, row-major) * op(b)`, with `b` stored `(n x k)` when
/// `b_transposed` (a torch `Linear` weight) or `(k x n)` otherwise (a GPT-2 `Conv1D` weight).
#[cfg(feature = "mkl")]
pub fn gemm_bf16_acc(
    a: &[u16],
    b: &[u16],
    c: &mut [f32],
    m: usize,
    n: usize,
    k: usize,
    b_transposed: bool,
) {
    assert!(
        a.len() >= m * k && b.len() >= n * k && c.len() >= m * n,
        "gemm_bf16: buffer sizes"
    );
    crate::flops::count(m, n, k);
    const ROW_MAJOR: i32 = 101;
    const NO_TRANS: i32 = 111;
    const TRANS: i32 = 112;
    let (transb, ldb) = if b_transposed {
        (TRANS, k)
    } else {
        (NO_TRANS, n)
    };
    // SAFETY: sizes checked above; MKL reads a and b and writes c within those bounds.
    unsafe {
        ffi::cblas_gemm_bf16bf16f32(
            ROW_MAJOR,
            NO_TRANS,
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rounding_is_to_nearest_even() {
        assert_eq!(to_bf16(1.0), 0x3f80);
        // 1 + 2^-8 lies exactly between two bf16 values: ties go to even (1.0).
        assert_eq!(to_bf16(1.0 + 1.0 / 256.0), 0x3f80);
        assert_eq!(to_bf16(1.0 + 3.0 / 256.0), 0x3f82);
        assert_eq!(to_bf16(-2.5), 0xc020);
        assert!(f32::from_bits((to_bf16(f32::NAN) as u32) << 16).is_nan());
        if !available() {
            assert!(crate::Kernels::FAST
                .with_precision(Precision::Bf16)
                .is_err());
        }
    }
}
