//! Vectorisable f32 math: `exp`, GELU (erf), QuickGELU, and the row reductions of softmax and
//! LayerNorm, written as branch-free lane-parallel loops that LLVM turns into AVX-512 / AVX2
//! code. Each public entry point dispatches at run time to a copy compiled for the widest
//! instruction set the CPU has ([`simd_level`]).
//!
//! Accuracy (tested against f64 references in `tests`):
//! * `exp`: relative error below 4e-7 for x in [-87, 88]; exactly 0 below -87.3, as f32
//!   underflow gives (masked attention scores of -1e4 must contribute exactly nothing).
//! * GELU via Abramowitz & Stegun 7.1.26 for erfc (absolute error 1.5e-7 in erf, no
//!   cancellation for negative inputs): absolute error below 2e-6 for |x| <= 10.

/// The instruction sets the kernels are compiled for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SimdLevel {
    /// AVX-512F.
    Avx512,
    /// AVX2 + FMA.
    Avx2,
    /// Whatever the build target has (SSE2 on x86-64).
    Baseline,
}

/// The best level this CPU supports.
pub fn simd_level() -> SimdLevel {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            return SimdLevel::Avx512;
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            return SimdLevel::Avx2;
        }
    }
    SimdLevel::Baseline
}

const LANES: usize = 16;

use std::mem::MaybeUninit;

/// Views an output row whose every element has been written as initialised f32.
///
/// # Safety
/// Every element of `row` must have been written.
#[inline(always)]
unsafe fn assume_init(row: &mut [MaybeUninit<f32>]) -> &mut [f32] {
    // SAFETY: MaybeUninit<f32> has f32's layout; the caller guarantees initialisation.
    unsafe { &mut *(row as *mut [MaybeUninit<f32>] as *mut [f32]) }
}

#[inline(always)]
fn exp_lane(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    let xc = x.clamp(-87.336_54, 88.376_26);
    let n = (xc * LOG2E).round();
    let r = (xc - n * LN2_HI) - n * LN2_LO;
    // exp(r) on [-ln2/2, ln2/2], degree-6 Taylor/minimax.
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (0.166_666_67
                    + r * (0.041_666_668 + r * (0.008_333_383 + r * 0.001_388_731)))));
    // n is in [-126, 127] after the clamp, so the exponent field 1..=254 is a normal number.
    // `to_int_unchecked` avoids the saturating `as` cast, which LLVM does not vectorise.
    // SAFETY: n is finite and within i32 range.
    let bits = ((unsafe { n.to_int_unchecked::<i32>() } + 127) as u32) << 23;
    let y = p * f32::from_bits(bits);
    if x < -87.336_54 {
        0.0
    } else {
        y
    }
}

/// `(Phi(x), exp(-x^2 / 2))`, with `Phi(x) = 0.5 erfc(-x / sqrt 2)` from Abramowitz & Stegun
/// 7.1.26 (no cancellation for negative inputs).
#[inline(always)]
fn phi_and_gauss(x: f32) -> (f32, f32) {
    const P: f32 = 0.327_591_1;
    const A: [f32; 5] = [
        0.254_829_6,
        -0.284_496_74,
        1.421_413_8,
        -1.453_152_1,
        1.061_405_4,
    ];
    let z = (x * std::f32::consts::FRAC_1_SQRT_2).abs();
    let t = 1.0 / (1.0 + P * z);
    let poly = t * (A[0] + t * (A[1] + t * (A[2] + t * (A[3] + t * A[4]))));
    let gauss = exp_lane(-z * z);
    let erfc = poly * gauss; // erfc(|x| / sqrt 2)
    let phi = if x >= 0.0 {
        1.0 - 0.5 * erfc
    } else {
        0.5 * erfc
    };
    (phi, gauss)
}

#[inline(always)]
fn gelu_lane(x: f32) -> f32 {
    // x * Phi(x)
    x * phi_and_gauss(x).0
}

/// `d/dx gelu(x) = Phi(x) + x phi(x)`, `phi(x) = exp(-x^2 / 2) / sqrt(2 pi)`.
#[inline(always)]
fn gelu_grad_lane(x: f32) -> f32 {
    const INV_SQRT_2PI: f32 = 0.398_942_3;
    let (phi, gauss) = phi_and_gauss(x);
    phi + x * gauss * INV_SQRT_2PI
}

#[inline(always)]
fn quick_gelu_lane(x: f32) -> f32 {
    x / (1.0 + exp_lane(-1.702 * x))
}

macro_rules! multiversion {
    ($(#[$doc:meta])* pub fn $name:ident($($arg:ident: $ty:ty),*) $(-> $ret:ty)? $body:block) => {
        $(#[$doc])*
        pub fn $name($($arg: $ty),*) $(-> $ret)? {
            #[inline(always)]
            fn imp($($arg: $ty),*) $(-> $ret)? $body
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx2,fma")]
                unsafe fn avx512($($arg: $ty),*) $(-> $ret)? { imp($($arg),*) }
                #[target_feature(enable = "avx2,fma")]
                unsafe fn avx2($($arg: $ty),*) $(-> $ret)? { imp($($arg),*) }
                match simd_level() {
                    // SAFETY: the CPU supports the features the copy was compiled for.
                    SimdLevel::Avx512 => return unsafe { avx512($($arg),*) },
                    SimdLevel::Avx2 => return unsafe { avx2($($arg),*) },
                    SimdLevel::Baseline => {}
                }
            }
            imp($($arg),*)
        }
    };
}

multiversion! {
    /// `out[i] = exp(x[i])`.
    pub fn exp_slice(x: &[f32], out: &mut [MaybeUninit<f32>]) {
        for (o, &v) in out.iter_mut().zip(x) {
            o.write(exp_lane(v));
        }
    }
}

multiversion! {
    /// `out[i] = gelu(x[i])` (exact-erf GELU).
    pub fn gelu_slice(x: &[f32], out: &mut [MaybeUninit<f32>]) {
        for (o, &v) in out.iter_mut().zip(x) {
            o.write(gelu_lane(v));
        }
    }
}

multiversion! {
    /// `out[i] = g[i] * gelu'(x[i])`, the exact-erf GELU's backward pass.
    pub fn gelu_backward_slice(x: &[f32], g: &[f32], out: &mut [MaybeUninit<f32>]) {
        for ((o, &v), &g) in out.iter_mut().zip(x).zip(g) {
            o.write(g * gelu_grad_lane(v));
        }
    }
}

multiversion! {
    /// `out[i] = max(x[i], 0)`, ReLU as candle computes it (`f32::max`, so NaN comes out 0 and
    /// the sign of a zero as candle's).
    pub fn relu_slice(x: &[f32], out: &mut [MaybeUninit<f32>]) {
        for (o, &v) in out.iter_mut().zip(x) {
            o.write(v.max(0.0));
        }
    }
}

multiversion! {
    /// `out[i] = g[i] * (x[i] >= 0)`, ReLU's backward pass as candle computes it (a product
    /// with 1 or 0, so the sign of a zero and NaN gradients come out the same).
    pub fn relu_backward_slice(x: &[f32], g: &[f32], out: &mut [MaybeUninit<f32>]) {
        for ((o, &v), &g) in out.iter_mut().zip(x).zip(g) {
            o.write(g * if v >= 0.0 { 1.0 } else { 0.0 });
        }
    }
}

multiversion! {
    /// `out[i] = x[i] * sigmoid(1.702 x[i])` (CLIP's QuickGELU).
    pub fn quick_gelu_slice(x: &[f32], out: &mut [MaybeUninit<f32>]) {
        for (o, &v) in out.iter_mut().zip(x) {
            o.write(quick_gelu_lane(v));
        }
    }
}

#[inline(always)]
fn lane_sum(x: &[f32]) -> f32 {
    let mut acc = [0f32; LANES];
    let mut chunks = x.chunks_exact(LANES);
    for c in &mut chunks {
        for i in 0..LANES {
            acc[i] += c[i];
        }
    }
    acc.iter().sum::<f32>() + chunks.remainder().iter().sum::<f32>()
}

#[inline(always)]
fn lane_max(x: &[f32]) -> f32 {
    let mut acc = [f32::NEG_INFINITY; LANES];
    let mut chunks = x.chunks_exact(LANES);
    for c in &mut chunks {
        for i in 0..LANES {
            acc[i] = acc[i].max(c[i]);
        }
    }
    let m = acc.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    chunks.remainder().iter().copied().fold(m, f32::max)
}

multiversion! {
    /// Softmax of each row of `x` (rows of `dim` values) into `out`.
    pub fn softmax_rows(x: &[f32], out: &mut [MaybeUninit<f32>], dim: usize) {
        for (row, o) in x.chunks_exact(dim).zip(out.chunks_exact_mut(dim)) {
            let max = lane_max(row);
            for (oi, &v) in o.iter_mut().zip(row) {
                oi.write(exp_lane(v - max));
            }
            // SAFETY: every element of the row was written just above.
            let o = unsafe { assume_init(o) };
            let inv = 1.0 / lane_sum(o);
            for oi in o.iter_mut() {
                *oi *= inv;
            }
        }
    }
}

/// Writes `row - mean(row)` into `out` and returns it with `1 / sqrt(var + eps)` (biased
/// variance): the first half of LayerNorm, forward and backward.
#[inline(always)]
fn centre_row<'a>(row: &[f32], out: &'a mut [MaybeUninit<f32>], eps: f32) -> (&'a mut [f32], f32) {
    let dim = row.len();
    let mean = lane_sum(row) / dim as f32;
    for (oi, &v) in out.iter_mut().zip(row) {
        oi.write(v - mean);
    }
    // SAFETY: every element of the row was written just above.
    let o = unsafe { assume_init(out) };
    let mut acc = [0f32; LANES];
    let mut chunks = o.chunks_exact(LANES);
    for c in &mut chunks {
        for i in 0..LANES {
            acc[i] += c[i] * c[i];
        }
    }
    let var = (acc.iter().sum::<f32>() + chunks.remainder().iter().map(|v| v * v).sum::<f32>())
        / dim as f32;
    (o, 1.0 / (var + eps).sqrt())
}

multiversion! {
    /// LayerNorm of each row of `x` (biased variance, `eps` inside the square root), then
    /// `* weight + bias`.
    pub fn layer_norm_rows(x: &[f32], weight: &[f32], bias: &[f32], out: &mut [MaybeUninit<f32>], eps: f32) {
        let dim = weight.len();
        for (row, o) in x.chunks_exact(dim).zip(out.chunks_exact_mut(dim)) {
            let (o, rstd) = centre_row(row, o, eps);
            for ((oi, &w), &b) in o.iter_mut().zip(weight).zip(bias) {
                *oi = *oi * rstd * w + b;
            }
        }
    }
}

multiversion! {
    /// LayerNorm of each row of `features + pos` (one `pos` for every row), as
    /// [`layer_norm_rows`] computes it: the output `(x - mean) * rstd * weight + bias` into `y`,
    /// and `x̂ = (x - mean) * rstd` and `rstd` into `xhat` and `rstd` for a backward pass;
    /// `affine` is `(weight, bias)`.
    pub fn layer_norm_rows_shifted(features: &[f32], pos: &[f32], affine: (&[f32], &[f32]), y: &mut [MaybeUninit<f32>], xhat: &mut [MaybeUninit<f32>], rstd: &mut [MaybeUninit<f32>], eps: f32) {
        let (weight, bias) = affine;
        let dim = weight.len();
        for (((row, yr), xr), r) in features.chunks_exact(dim).zip(y.chunks_exact_mut(dim)).zip(xhat.chunks_exact_mut(dim)).zip(rstd.iter_mut()) {
            // The shifted row goes into y first, then y is overwritten with the output.
            for ((o, &f), &p) in yr.iter_mut().zip(row).zip(pos) {
                o.write(f + p);
            }
            // SAFETY: every element of the row was written just above.
            let shifted = unsafe { assume_init(yr) };
            let (xh, s) = centre_row(shifted, xr, eps);
            r.write(s);
            for ((o, v), (&w, &b)) in shifted.iter_mut().zip(xh.iter_mut()).zip(weight.iter().zip(bias)) {
                *v *= s;
                *o = *v * w + b;
            }
        }
    }
}

multiversion! {
    /// LayerNorm's backward pass over the rows of `x` with the output's gradient `g`:
    /// `x̂ = (x - mean) * rstd` recomputed as the forward pass computes it, then
    /// `dx = rstd (g w - mean(g w) - x̂ mean(g w x̂))` into `dx`, and each row's `g x̂` and `g`
    /// added to `dw` and `db`.
    pub fn layer_norm_backward_rows(x: &[f32], g: &[f32], weight: &[f32], dx: &mut [MaybeUninit<f32>], dw: &mut [f32], db: &mut [f32], eps: f32) {
        let dim = weight.len();
        let body = dim / LANES * LANES;
        for ((row, gr), o) in x.chunks_exact(dim).zip(g.chunks_exact(dim)).zip(dx.chunks_exact_mut(dim)) {
            let (o, rstd) = centre_row(row, o, eps);
            for v in o.iter_mut() {
                *v *= rstd;
            }
            let (mut a1, mut a2) = ([0f32; LANES], [0f32; LANES]);
            for base in (0..body).step_by(LANES) {
                for i in 0..LANES {
                    let gw = gr[base + i] * weight[base + i];
                    a1[i] += gw;
                    a2[i] += gw * o[base + i];
                }
            }
            let (mut s1, mut s2) = (a1.iter().sum::<f32>(), a2.iter().sum::<f32>());
            for j in body..dim {
                let gw = gr[j] * weight[j];
                s1 += gw;
                s2 += gw * o[j];
            }
            let (m1, m2) = (s1 / dim as f32, s2 / dim as f32);
            for ((((v, &gv), &w), dwj), dbj) in o.iter_mut().zip(gr).zip(weight).zip(dw.iter_mut()).zip(db.iter_mut()) {
                let xh = *v;
                *dwj += gv * xh;
                *dbj += gv;
                *v = rstd * (gv * w - m1 - xh * m2);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Runs a kernel into a fresh output vector.
    fn run(n: usize, f: impl FnOnce(&mut [MaybeUninit<f32>])) -> Vec<f32> {
        let mut out = vec![MaybeUninit::new(f32::NAN); n];
        f(&mut out);
        out.into_iter()
            .map(|v| unsafe { v.assume_init() })
            .collect()
    }

    fn erf64(x: f64) -> f64 {
        // High-precision erf by its Maclaurin series (|x| < 3) or continued fraction tail.
        if x.abs() < 3.0 {
            let mut sum = 0.0;
            let mut term = x;
            let mut n = 0.0;
            while term.abs() > 1e-17 {
                sum += term / (2.0 * n + 1.0);
                n += 1.0;
                term *= -x * x / n;
            }
            sum * 2.0 / std::f64::consts::PI.sqrt()
        } else {
            let z = x.abs();
            let mut f = 0.0;
            for k in (1..60).rev() {
                f = (k as f64 / 2.0) / (z + f);
            }
            let erfc = (-z * z).exp() / std::f64::consts::PI.sqrt() / (z + f);
            x.signum() * (1.0 - erfc)
        }
    }

    fn points() -> Vec<f32> {
        (0..4001)
            .map(|i| -20.0 + i as f32 * 0.01)
            .chain([-1e4, -100.0, 0.0, 1e-8, 87.0])
            .collect()
    }

    #[test]
    fn exp_is_accurate_and_underflows_to_zero() {
        let xs: Vec<f32> = (0..17501).map(|i| -87.0 + i as f32 * 0.01).collect();
        let out = run(xs.len(), |o| exp_slice(&xs, o));
        for (&x, &y) in xs.iter().zip(&out) {
            let want = (x as f64).exp();
            assert!(
                ((y as f64 - want) / want).abs() < 4e-7,
                "exp({x}) = {y}, want {want}"
            );
        }
        let z = run(3, |o| exp_slice(&[-1e4, -90.0, f32::NEG_INFINITY], o));
        assert_eq!(z, [0.0, 0.0, 0.0]);
    }

    #[test]
    fn gelu_backward_matches_the_derivative() {
        let xs = points();
        let gs: Vec<f32> = (0..xs.len()).map(|i| 0.5 + (i % 7) as f32 * 0.25).collect();
        let out = run(xs.len(), |o| gelu_backward_slice(&xs, &gs, o));
        for ((&x, &g), &y) in xs.iter().zip(&gs).zip(&out) {
            let x64 = x as f64;
            let phi = 0.5 * (1.0 + erf64(x64 / std::f64::consts::SQRT_2));
            let density = (-0.5 * x64 * x64).exp() / (2.0 * std::f64::consts::PI).sqrt();
            let want = g as f64 * (phi + x64 * density);
            assert!(
                (y as f64 - want).abs() <= 2e-6 * g as f64,
                "gelu'({x}) * {g} = {y}, want {want}"
            );
        }
    }

    #[test]
    fn gelu_matches_the_erf_definition() {
        let xs = points();
        let out = run(xs.len(), |o| gelu_slice(&xs, o));
        for (&x, &y) in xs.iter().zip(&out) {
            let x64 = x as f64;
            let want = 0.5 * x64 * (1.0 + erf64(x64 / std::f64::consts::SQRT_2));
            let tol = if x.abs() <= 10.0 {
                2e-6
            } else {
                1e-5 * x.abs() as f64
            };
            assert!(
                (y as f64 - want).abs() <= tol,
                "gelu({x}) = {y}, want {want}"
            );
        }
    }

    #[test]
    fn quick_gelu_matches_its_definition() {
        let xs = points();
        let out = run(xs.len(), |o| quick_gelu_slice(&xs, o));
        for (&x, &y) in xs.iter().zip(&out) {
            let x64 = x as f64;
            let want = x64 / (1.0 + (-1.702 * x64).exp());
            assert!(
                (y as f64 - want).abs() <= 1e-6 * (1.0 + x64.abs()),
                "{x}: {y} vs {want}"
            );
        }
    }

    #[test]
    fn row_kernels_on_odd_sizes() {
        for dim in [1usize, 3, 15, 16, 17, 33, 197, 768] {
            let rows = 3;
            let x: Vec<f32> = (0..rows * dim)
                .map(|i| ((i * 37 % 101) as f32 / 13.0).sin() * 4.0)
                .collect();
            let out = run(x.len(), |o| softmax_rows(&x, o, dim));
            for (r, o) in x.chunks(dim).zip(out.chunks(dim)) {
                let m = r.iter().copied().fold(f32::NEG_INFINITY, f32::max) as f64;
                let s: f64 = r.iter().map(|&v| (v as f64 - m).exp()).sum();
                for (&v, &p) in r.iter().zip(o) {
                    assert!((p as f64 - (v as f64 - m).exp() / s).abs() < 1e-6);
                }
            }
            let w: Vec<f32> = (0..dim).map(|i| 1.0 + i as f32 * 0.01).collect();
            let b: Vec<f32> = (0..dim).map(|i| i as f32 * -0.02).collect();
            let out = run(x.len(), |o| layer_norm_rows(&x, &w, &b, o, 1e-5));
            for (r, o) in x.chunks(dim).zip(out.chunks(dim)) {
                let mean = r.iter().map(|&v| v as f64).sum::<f64>() / dim as f64;
                let var = r.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / dim as f64;
                for i in 0..dim {
                    let want =
                        (r[i] as f64 - mean) / (var + 1e-5).sqrt() * w[i] as f64 + b[i] as f64;
                    assert!(
                        (o[i] as f64 - want).abs() < 2e-5,
                        "dim {dim}: {} vs {want}",
                        o[i]
                    );
                }
            }
        }
        // Empty input is a no-op.
        assert!(run(0, |o| softmax_rows(&[], o, 4)).is_empty());
    }
}
