//! A process-wide count of the floating-point operations in gr1's matrix products, so that a
//! benchmark can say how much arithmetic a step holds and at what rate it ran.
//!
//! Every product gr1's kernels run adds `2 m n k`: the linear layers' GEMMs
//! (the GEMM of `linear`, either backend, and MKL's bf16 products), the attention's head products
//! and the `gemm` crate's per-head products where AVX-512 is missing. candle's own `matmul`
//! (the `--kernels candle` path, other devices, a few small products) is not counted, nor is
//! element-wise work. The count is exact for what it covers and costs one relaxed atomic
//! addition per product call. It is process-wide state, but it only counts: no result depends
//! on it.

use std::sync::atomic::{AtomicU64, Ordering};

// A process-wide counter: products run on any thread of the pool, and it changes no result.
static PRODUCT_FLOPS: AtomicU64 = AtomicU64::new(0);

/// Floating-point operations (a multiply-add counts 2) of the products counted so far in this
/// process.
pub fn product_flops() -> u64 {
    PRODUCT_FLOPS.load(Ordering::Relaxed)
}

/// Counts one `(m x k) (k x n)` product.
pub(crate) fn count(m: usize, n: usize, k: usize) {
    let f = 2 * (m as u64) * (n as u64) * (k as u64);
    PRODUCT_FLOPS.fetch_add(f, Ordering::Relaxed);
}
