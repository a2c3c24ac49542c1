//! Register-blocked AVX-512 products for attention heads of up to 64 channels.
//!
//! Attention runs thousands of small products per call: the decoders' heads are 206 x 24, the
//! trunk's 430 x 32, the MAE's 197 x 64. Handed to a general GEMM one at a time, each pays for
//! packing, blocking and dispatch sized for large matrices, and the inner dimension 24 or 32
//! leaves its micro-kernel mostly loading and storing: measured on the decoders' shapes, the
//! per-head products of the `gemm` crate ran at about 50 GFLOP/s on two cores.
//!
//! Every product attention needs has one form here, `out[r][l] = alpha * sum_t a(r, t) * y[t][l]`
//! with `a` read as scalars at any strides (a row-major matrix, or a transposed one) and `y` as
//! rows of 16-lane vectors. A block of up to 8 output rows by up to 4 vectors (64 lanes) stays in
//! the 32 vector registers across the whole sum; each step loads the `y` vectors once and
//! broadcasts one `a` value per row. The sum runs over `t` in order, one fused multiply-add at a
//! time, so the result does not depend on the threads.

/// [`softmax_row`]'s exponential is exactly 0 for arguments below this (and only for
/// them): a score this far under its row's maximum has probability 0.
pub(crate) const EXP_ZERO_BELOW: f32 = -87.336_54;

/// The row and vector blocks [`product`] uses when the caller has no reason to choose.
pub(crate) const WIDE: (usize, usize) = (4, 4);

/// Whether this CPU runs [`product`].
pub(crate) fn available() -> bool {
    crate::math::simd_level() == crate::math::SimdLevel::Avx512
}

/// `a(r, t)` at `ptr + r * rs + t * cs`.
#[derive(Clone, Copy)]
pub(crate) struct Scalars {
    pub(crate) ptr: *const f32,
    pub(crate) rs: usize,
    pub(crate) cs: usize,
}

impl Scalars {
    /// A row-major matrix: `a(r, t)` at `ptr + r * rs + t`.
    pub(crate) fn rows(ptr: *const f32, rs: usize) -> Self {
        Self { ptr, rs, cs: 1 }
    }

    /// The transpose of a row-major matrix with row stride `cs`: `a(r, t)` at `ptr + t * cs + r`.
    pub(crate) fn transposed(ptr: *const f32, cs: usize) -> Self {
        Self { ptr, rs: 1, cs }
    }
}

/// Rows of `y`: row `t` at `ptr + t * rs`, read 16 lanes at a time (so every row must have
/// `width` rounded up to 16 readable values).
#[derive(Clone, Copy)]
pub(crate) struct Rows {
    pub(crate) ptr: *const f32,
    pub(crate) rs: usize,
}

/// `out[r * out_rs + l] = alpha * sum_{t < k} a(r, t) * y[t][l]` for `r < rows`, `l < width`,
/// in blocks of `block.0` rows and `block.1` vectors (each 1 to 8 and 1 to 4). Lanes at and
/// past `width` are not written.
///
/// # Safety
/// [`available`] must be true; `a` must be readable at every `(r, t)` and `y` at 16-lane
/// vectors covering `width` in each of its first `k` rows; `out` writable at `rows` rows of
/// `width` values.
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn product(
    (rows, width, k): (usize, usize, usize),
    a: Scalars,
    y: Rows,
    out: *mut f32,
    out_rs: usize,
    alpha: f32,
    block: (usize, usize),
) {
    crate::flops::count(rows, width, k);
    #[cfg(target_arch = "x86_64")]
    // SAFETY: the caller's contract.
    unsafe {
        avx512::product((rows, width, k), a, y, out, out_rs, alpha, block)
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = ((rows, width, k), a, y, out, out_rs, alpha, block);
        unreachable!("head_products::available is false off x86-64")
    }
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use std::arch::x86_64::*;

    use super::{Rows, Scalars};

    /// One block: `R` rows by `V` vectors, the last vector's lanes limited by `mask`.
    #[target_feature(enable = "avx512f")]
    #[allow(clippy::too_many_arguments)]
    unsafe fn block<const R: usize, const V: usize>(
        k: usize,
        a: Scalars,
        y: Rows,
        out: *mut f32,
        out_rs: usize,
        alpha: f32,
        mask: __mmask16,
    ) {
        let mut acc = [[_mm512_setzero_ps(); V]; R];
        // SAFETY (every pointer below): within the extents the caller of `product` vouches for.
        unsafe {
            for t in 0..k {
                let yt = y.ptr.add(t * y.rs);
                let mut yv = [_mm512_setzero_ps(); V];
                for (v, yv) in yv.iter_mut().enumerate() {
                    *yv = _mm512_loadu_ps(yt.add(16 * v));
                }
                let at = a.ptr.add(t * a.cs);
                for (r, acc) in acc.iter_mut().enumerate() {
                    let av = _mm512_set1_ps(*at.add(r * a.rs));
                    for (acc, yv) in acc.iter_mut().zip(&yv) {
                        *acc = _mm512_fmadd_ps(av, *yv, *acc);
                    }
                }
            }
            let scale = _mm512_set1_ps(alpha);
            for (r, acc) in acc.iter().enumerate() {
                let o = out.add(r * out_rs);
                for (v, acc) in acc.iter().enumerate() {
                    let x = _mm512_mul_ps(*acc, scale);
                    if v + 1 < V {
                        _mm512_storeu_ps(o.add(16 * v), x);
                    } else {
                        _mm512_mask_storeu_ps(o.add(16 * v), mask, x);
                    }
                }
            }
        }
    }

    type Block = unsafe fn(usize, Scalars, Rows, *mut f32, usize, f32, __mmask16);

    macro_rules! table {
        ($($r:literal),*) => {
            [$([block::<$r, 1> as Block, block::<$r, 2>, block::<$r, 3>, block::<$r, 4>]),*]
        };
    }

    /// `BLOCKS[r - 1][v - 1]` computes `r` rows by `v` vectors.
    static BLOCKS: [[Block; 4]; 8] = table!(1, 2, 3, 4, 5, 6, 7, 8);

    /// `exp(x)` per lane as `crate::math::exp_lane` computes it, with fused
    /// multiply-adds; exactly 0 below -87.34.
    #[target_feature(enable = "avx512f")]
    #[inline]
    unsafe fn exp(x: __m512) -> __m512 {
        const LOW: f32 = super::EXP_ZERO_BELOW;
        let keep = _mm512_cmp_ps_mask(x, _mm512_set1_ps(LOW), _CMP_NLT_UQ);
        let xc = _mm512_min_ps(
            _mm512_max_ps(x, _mm512_set1_ps(LOW)),
            _mm512_set1_ps(88.376_26),
        );
        let n = _mm512_roundscale_ps(
            _mm512_mul_ps(xc, _mm512_set1_ps(std::f32::consts::LOG2_E)),
            _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC,
        );
        let r = _mm512_fnmadd_ps(n, _mm512_set1_ps(0.693_145_75), xc);
        let r = _mm512_fnmadd_ps(n, _mm512_set1_ps(1.428_606_8e-6), r);
        let mut p = _mm512_set1_ps(0.001_388_731);
        for c in [0.008_333_383, 0.041_666_668, 0.166_666_67, 0.5, 1.0, 1.0] {
            p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(c));
        }
        let bits = _mm512_slli_epi32(
            _mm512_add_epi32(_mm512_cvtps_epi32(n), _mm512_set1_epi32(127)),
            23,
        );
        _mm512_maskz_mul_ps(keep, p, _mm512_castsi512_ps(bits))
    }

    /// Softmax of one row of whole vectors (see [`super::softmax_row`]); returns the
    /// row's maximum and the sum of its exponentials.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn softmax_row(x: &[f32], out: &mut [f32]) -> (f32, f32) {
        let n = x.len() / 16;
        let (xp, op) = (x.as_ptr(), out.as_mut_ptr());
        // SAFETY: both rows hold n vectors.
        unsafe {
            let mut m = [_mm512_set1_ps(f32::NEG_INFINITY); 4];
            for i in 0..n {
                m[i % 4] = _mm512_max_ps(m[i % 4], _mm512_loadu_ps(xp.add(16 * i)));
            }
            let max = _mm512_reduce_max_ps(_mm512_max_ps(
                _mm512_max_ps(m[0], m[1]),
                _mm512_max_ps(m[2], m[3]),
            ));
            let row_max = max;
            let max = _mm512_set1_ps(max);
            let mut s = [_mm512_setzero_ps(); 4];
            for i in 0..n {
                let e = exp(_mm512_sub_ps(_mm512_loadu_ps(xp.add(16 * i)), max));
                _mm512_storeu_ps(op.add(16 * i), e);
                s[i % 4] = _mm512_add_ps(s[i % 4], e);
            }
            let sum = _mm512_reduce_add_ps(_mm512_add_ps(
                _mm512_add_ps(s[0], s[1]),
                _mm512_add_ps(s[2], s[3]),
            ));
            let inv = _mm512_set1_ps(1.0 / sum);
            for i in 0..n {
                _mm512_storeu_ps(
                    op.add(16 * i),
                    _mm512_mul_ps(_mm512_loadu_ps(op.add(16 * i)), inv),
                );
            }
            (row_max, sum)
        }
    }

    /// See [`super::product`].
    #[allow(clippy::too_many_arguments)]
    pub(super) unsafe fn product(
        (rows, width, k): (usize, usize, usize),
        a: Scalars,
        y: Rows,
        out: *mut f32,
        out_rs: usize,
        alpha: f32,
        (rb, vb): (usize, usize),
    ) {
        let (rb, vb) = (rb.clamp(1, 8), vb.clamp(1, 4));
        let mut l0 = 0;
        while l0 < width {
            let lanes = (width - l0).min(16 * vb);
            let v = lanes.div_ceil(16);
            let last = lanes - 16 * (v - 1);
            let mask: __mmask16 = if last == 16 {
                0xffff
            } else {
                (1u16 << last) - 1
            };
            let mut r0 = 0;
            while r0 < rows {
                let r = (rows - r0).min(rb);
                let shifted = Scalars {
                    ptr: a.ptr.wrapping_add(r0 * a.rs),
                    ..a
                };
                let ys = Rows {
                    ptr: y.ptr.wrapping_add(l0),
                    ..y
                };
                // SAFETY: the block lies within the extents of the caller's contract, and the
                // CPU has AVX-512F (`available`).
                unsafe {
                    BLOCKS[r - 1][v - 1](
                        k,
                        shifted,
                        ys,
                        out.add(r0 * out_rs + l0),
                        out_rs,
                        alpha,
                        mask,
                    )
                };
                r0 += r;
            }
            l0 += lanes;
        }
    }
}

/// Softmax of the first `valid` values of the row `x` (whole 16-lane vectors) into `out`, whole
/// vectors at a time: `x`'s padding is first set to minus infinity, so `out`'s padding comes
/// out 0. The exponential is [`crate::math`]'s polynomial (the same clamp, the same
/// coefficients, the same exact 0 below [`EXP_ZERO_BELOW`]) evaluated with fused multiply-adds;
/// the row maximum and sum take four accumulators each. Returns the maximum of the scores.
///
/// # Panics
/// When `x.len()` is not a multiple of 16 or differs from `out`'s, or `valid` exceeds it.
pub(crate) fn softmax_row(x: &mut [f32], out: &mut [f32], valid: usize) -> f32 {
    softmax_row_stats(x, out, valid).0
}

/// [`softmax_row`], returning the row's maximum and the sum of the exponentials it divided by.
pub(crate) fn softmax_row_stats(x: &mut [f32], out: &mut [f32], valid: usize) -> (f32, f32) {
    assert!(x.len().is_multiple_of(16) && valid <= x.len() && x.len() == out.len());
    assert!(available(), "head_products::softmax_row needs AVX-512");
    x[valid..].fill(f32::NEG_INFINITY);
    #[cfg(target_arch = "x86_64")]
    // SAFETY: AVX-512F is available (asserted); both rows hold whole vectors.
    unsafe {
        avx512::softmax_row(x, out)
    }
    #[cfg(not(target_arch = "x86_64"))]
    unreachable!("head_products::available is false off x86-64")
}

/// Copies an `(n, d)` matrix at `src` (row stride `rs`) into `dst` as `n` rows of `dp` values
/// (`d` rounded up to 16), the padding zeroed.
///
/// # Safety
/// `src` must be readable at `n` rows of `d` values.
pub(crate) unsafe fn pack_rows(
    src: *const f32,
    rs: usize,
    (n, d): (usize, usize),
    dst: &mut Vec<f32>,
) -> usize {
    let dp = d.div_ceil(16) * 16;
    dst.clear();
    dst.resize(n * dp, 0.0);
    for (i, row) in dst.chunks_exact_mut(dp).enumerate() {
        // SAFETY: the caller's contract.
        let s = unsafe { std::slice::from_raw_parts(src.add(i * rs), d) };
        row[..d].copy_from_slice(s);
    }
    dp
}

/// Copies the transpose of an `(n, d)` matrix at `src` (row stride `rs`) into `dst` as `d` rows
/// of `np` values (`n` rounded up to 16), the padding zeroed.
///
/// # Safety
/// `src` must be readable at `n` rows of `d` values.
pub(crate) unsafe fn pack_transposed(
    src: *const f32,
    rs: usize,
    (n, d): (usize, usize),
    dst: &mut Vec<f32>,
) -> usize {
    let np = n.div_ceil(16) * 16;
    dst.clear();
    dst.resize(d * np, 0.0);
    for i in 0..n {
        // SAFETY: the caller's contract.
        let s = unsafe { std::slice::from_raw_parts(src.add(i * rs), d) };
        for (c, &v) in s.iter().enumerate() {
            dst[c * np + i] = v;
        }
    }
    np
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every block shape and remainder against an f64 product, with transposed and strided `a`.
    #[test]
    fn products_match_f64_for_every_block_and_remainder() {
        if !available() {
            eprintln!("no AVX-512: head products not tested");
            return;
        }
        let mut seed = 7u64;
        let mut next = || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((seed >> 40) as f32 / (1u64 << 24) as f32) - 0.5
        };
        for &(rows, width, k) in &[
            (1usize, 1usize, 1usize),
            (13, 70, 9),
            (9, 24, 31),
            (17, 64, 5),
            (3, 129, 2),
            (0, 5, 3),
            (4, 16, 0),
        ] {
            let wp = width.div_ceil(16) * 16;
            // a stored transposed with a row stride of k + 3: a(r, t) at t * (rows + 3) + r.
            let ars = rows + 3;
            let a: Vec<f32> = (0..(k.max(1)) * ars).map(|_| next()).collect();
            let y: Vec<f32> = (0..k.max(1) * wp).map(|_| next()).collect();
            for &block in &[(1, 1), (8, 1), (8, 2), (4, 4), (3, 3), (5, 2)] {
                let mut out = vec![f32::NAN; rows * (width + 1) + 1];
                // SAFETY: the extents match the buffers above.
                unsafe {
                    product(
                        (rows, width, k),
                        Scalars {
                            ptr: a.as_ptr(),
                            rs: 1,
                            cs: ars,
                        },
                        Rows {
                            ptr: y.as_ptr(),
                            rs: wp,
                        },
                        out.as_mut_ptr(),
                        width + 1,
                        0.5,
                        block,
                    );
                }
                for r in 0..rows {
                    for l in 0..width {
                        let want: f64 = (0..k)
                            .map(|t| a[t * ars + r] as f64 * y[t * wp + l] as f64)
                            .sum::<f64>()
                            * 0.5;
                        let got = out[r * (width + 1) + l];
                        assert!(
                            (got as f64 - want).abs() < 1e-5,
                            "{rows}x{width}x{k} {block:?} ({r},{l}): {got} vs {want}"
                        );
                    }
                    assert!(
                        out[r * (width + 1) + width].is_nan(),
                        "lane past the width written"
                    );
                }
            }
        }
    }

    /// Rows of odd lengths against an f64 softmax, the padding 0, -1e4 masks exactly 0.
    #[test]
    fn padded_softmax_matches_f64() {
        if !available() {
            return;
        }
        for &(valid, stride) in &[
            (1, 16),
            (13, 16),
            (16, 16),
            (206, 208),
            (430, 432),
            (40, 64),
        ] {
            let rows = 3;
            let mut x: Vec<f32> = (0..rows * stride)
                .map(|i| ((i * 7919) % 997) as f32 * 0.02 - 9.0)
                .collect();
            if valid > 1 {
                x[stride / 2 % valid] = -1e4;
            }
            let orig = x.clone();
            let mut out = vec![f32::NAN; x.len()];
            for (row, o) in x.chunks_exact_mut(stride).zip(out.chunks_exact_mut(stride)) {
                let max = softmax_row(row, o, valid);
                let want = row[..valid]
                    .iter()
                    .fold(f32::NEG_INFINITY, |m, &v| m.max(v));
                assert_eq!(max, want, "the row maximum");
            }
            for r in 0..rows {
                let row = &orig[r * stride..r * stride + valid];
                let max = row.iter().fold(f64::NEG_INFINITY, |m, &v| m.max(v as f64));
                let sum: f64 = row.iter().map(|&v| (v as f64 - max).exp()).sum();
                for (j, &v) in row.iter().enumerate() {
                    let want = (v as f64 - max).exp() / sum;
                    let got = out[r * stride + j] as f64;
                    assert!(
                        (got - want).abs() <= 1e-6 * want.max(1e-3),
                        "{valid}/{stride} ({r},{j}): {got} vs {want}"
                    );
                    if v == -1e4 {
                        assert_eq!(got, 0.0);
                    }
                }
                assert!(out[r * stride + valid..(r + 1) * stride]
                    .iter()
                    .all(|&v| v == 0.0));
            }
        }
    }

    #[test]
    fn packing_pads_with_zeros() {
        let src: Vec<f32> = (0..3 * 5).map(|v| v as f32).collect();
        let mut dst = vec![9.0; 3];
        // SAFETY: 3 rows of 2 values at row stride 5 lie within src.
        let dp = unsafe { pack_rows(src.as_ptr().add(1), 5, (3, 2), &mut dst) };
        assert_eq!(dp, 16);
        assert_eq!(&dst[..3], &[1.0, 2.0, 0.0]);
        assert_eq!(&dst[16..18], &[6.0, 7.0]);
        // SAFETY: as above.
        let np = unsafe { pack_transposed(src.as_ptr().add(1), 5, (3, 2), &mut dst) };
        assert_eq!(np, 16);
        assert_eq!(&dst[..4], &[1.0, 6.0, 11.0, 0.0]);
        assert_eq!(&dst[16..19], &[2.0, 7.0, 12.0]);
    }
}
