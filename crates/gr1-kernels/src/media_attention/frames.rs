//! The node's products on AVX-512 CPUs, one task per frame: each product of a frame is small
//! (9 latents times 4 heads against 205 rows for GR-1), so packing operands for a general GEMM
//! costs a third of the work. Here they run as the attention kernels' head products
//! ([`crate::kernels::head_products`]), which read one operand as scalars at any strides and
//! the other as rows of 16-lane vectors where they lie: the per-head slices of `q`, `W` and
//! the output need no copies, and only `Q'`, `dZ` (36 x 768 a frame) and two score matrices
//! are transposed. Every sum runs in a fixed order, whatever the thread count.

use rayon::prelude::*;

use super::{softmax_rows, Dims, Forward, NormSums};
use crate::head_products::{self as hp, Rows, Scalars};
use crate::util::SyncPtr;

/// Whether this path applies: AVX-512 and rows of whole vectors.
pub(super) fn applies(d: usize) -> bool {
    hp::available() && d.is_multiple_of(16) && d > 0
}

/// Row and vector blocks for outputs `width` wide.
fn block(width: usize) -> (usize, usize) {
    let v = width.div_ceil(16).min(4);
    (if v <= 2 { 8 } else { 4 }, v)
}

/// `out (rows x width, row stride out_rs) = alpha * a (rows x k) y (k x width)`.
///
/// # Safety
/// As [`hp::product`]: `a` readable at every `(r, t)`, `y` at 16-lane vectors covering `width`
/// in each of its `k` rows, `out` writable at `rows` rows of `width` values.
unsafe fn product(
    (rows, width, k): (usize, usize, usize),
    a: Scalars,
    y: Rows,
    (out, out_rs): (*mut f32, usize),
    alpha: f32,
) {
    // SAFETY: the caller's contract; `applies` checked AVX-512.
    unsafe { hp::product((rows, width, k), a, y, out, out_rs, alpha, block(width)) }
}

/// `x (rows x cols)` transposed into `(cols x stride)`, `rows` rounded up to 16 (the padding
/// zero), plus one zero vector past the end, so that 16-lane reads that start inside the last
/// row stay in the buffer: `(transpose, stride)`.
fn transposed(x: &[f32], (rows, cols): (usize, usize)) -> (Vec<f32>, usize) {
    let mut t = Vec::new();
    // SAFETY: x holds rows rows of cols values.
    let stride = unsafe { hp::pack_transposed(x.as_ptr(), cols, (rows, cols), &mut t) };
    t.resize(t.len() + 16, 0.0);
    (t, stride)
}

/// `W_k^T` (`values` false) or `W_v^T` (true), `(d x inner)`: `(transpose, row stride)`.
fn weight_transposed(w: &[f32], dims: &Dims, values: bool) -> (Vec<f32>, usize) {
    let (inner, d) = (dims.inner(), dims.d);
    let half = &w[values as usize * inner * d..(values as usize + 1) * inner * d];
    transposed(half, (inner, d))
}

/// The forward pass: what the node keeps, and the output `(b, m, inner)`.
pub(super) fn forward(
    dims: &Dims,
    y: &[f32],
    q: &[f32],
    w: &[f32],
    scale: f32,
) -> (Forward, Vec<f32>) {
    let Dims {
        b, m, d, dh, heads, ..
    } = *dims;
    let (rows, hq, inner) = (dims.rows(), dims.hq(), dims.inner());
    let hqp = hq.div_ceil(16) * 16;
    let (wvt, wts) = weight_transposed(w, dims, true);
    let mut q_abs = vec![0f32; b * hq * d];
    let mut p = vec![0f32; b * hq * rows];
    let mut z = vec![0f32; b * hq * d];
    let mut out = vec![0f32; b * m * inner];
    let out_ptr = SyncPtr(out.as_mut_ptr());
    q_abs
        .par_chunks_mut(hq * d)
        .zip(p.par_chunks_mut(hq * rows))
        .zip(z.par_chunks_mut(hq * d))
        .enumerate()
        .for_each(|(bi, ((qa, pb), zb))| {
            let yb = &y[bi * rows * d..(bi + 1) * rows * d];
            let mut st = vec![0f32; rows * hqp];
            // SAFETY: every operand below is a slice of the sizes named (q (b m x inner), W
            // (2 inner x d), y and Q' rows of d, a multiple of 16, the transposed buffers
            // padded to whole vectors), and this task writes frame bi's rows only.
            unsafe {
                // Q'_h (m x d, rows i heads + h) = scale q_h W_k,h.
                for h in 0..heads {
                    product(
                        (m, d, dh),
                        Scalars::rows(q.as_ptr().add(bi * m * inner + h * dh), inner),
                        Rows {
                            ptr: w.as_ptr().add(h * dh * d),
                            rs: d,
                        },
                        (qa.as_mut_ptr().add(h * d), heads * d),
                        scale,
                    );
                }
                // S^T (rows x hq) = Y Q'^T, then P = softmax(S) by rows of S.
                let (qt, qts) = transposed(qa, (hq, d));
                product(
                    (rows, hq, d),
                    Scalars::rows(yb.as_ptr(), d),
                    Rows {
                        ptr: qt.as_ptr(),
                        rs: qts,
                    },
                    (st.as_mut_ptr(), hqp),
                    1.0,
                );
                for (j, pr) in pb.chunks_exact_mut(rows).enumerate() {
                    for (t, v) in pr.iter_mut().enumerate() {
                        *v = st[t * hqp + j];
                    }
                }
                softmax_rows(pb, rows);
                // Z = P Y.
                product(
                    (hq, d, rows),
                    Scalars::rows(pb.as_ptr(), rows),
                    Rows {
                        ptr: yb.as_ptr(),
                        rs: d,
                    },
                    (zb.as_mut_ptr(), d),
                    1.0,
                );
                // out_h = Z_h W_v,h^T.
                for h in 0..heads {
                    product(
                        (m, dh, d),
                        Scalars::rows(zb.as_ptr().add(h * d), heads * d),
                        Rows {
                            ptr: wvt.as_ptr().add(h * dh),
                            rs: wts,
                        },
                        (out_ptr.at(bi * m * inner + h * dh), inner),
                        1.0,
                    );
                }
            }
        });
    (Forward { q_abs, p, z }, out)
}

/// What the backward pass gives: the gradients of `W` `(2 inner x d)`, the latents `(b, m, d)`
/// and `q` `(b, m, inner)`, and LayerNorm's sums over the media rows.
pub(super) struct Grads {
    pub(super) dw: Vec<f32>,
    pub(super) dlat: Vec<f32>,
    pub(super) dq: Vec<f32>,
    pub(super) sums: NormSums,
}

/// The backward pass for the output's gradient `g` `(b, m, inner)`: `y`, `xhat`, `rstd` and
/// `fwd` as the forward pass kept them.
#[allow(clippy::too_many_arguments)]
pub(super) fn backward(
    dims: &Dims,
    (y, xhat, rstd): (&[f32], &[f32], &[f32]),
    fwd: &Forward,
    (g, q): (&[f32], &[f32]),
    (w, gamma): (&[f32], &[f32]),
    scale: f32,
) -> Grads {
    let Dims {
        b,
        n,
        m,
        d,
        dh,
        heads,
    } = *dims;
    let (rows, hq, inner) = (dims.rows(), dims.hq(), dims.inner());
    let hqp = hq.div_ceil(16) * 16;
    let (wkt, wts) = weight_transposed(w, dims, false);
    let mut dq_abs = vec![0f32; b * hq * d];
    let mut dlat = vec![0f32; b * m * d];
    let mut dq = vec![0f32; b * m * inner];
    let dq_ptr = SyncPtr(dq.as_mut_ptr());
    let sums: Vec<NormSums> = dq_abs
        .par_chunks_mut(hq * d)
        .zip(dlat.par_chunks_mut(m * d))
        .enumerate()
        .map(|(bi, (dqa, dlb))| {
            let yb = &y[bi * rows * d..(bi + 1) * rows * d];
            let pb = &fwd.p[bi * hq * rows..(bi + 1) * hq * rows];
            let qab = &fwd.q_abs[bi * hq * d..(bi + 1) * hq * d];
            // [P; dS] (2 hq x rows) and [dZ; Q'] (2 hq x d): dY in one product.
            let mut lhs = vec![0f32; 2 * hq * rows];
            let mut rhs = vec![0f32; 2 * hq * d];
            lhs[..hq * rows].copy_from_slice(pb);
            rhs[hq * d..].copy_from_slice(qab);
            let mut dpt = vec![0f32; rows * hqp];
            let mut dy = vec![0f32; rows * d];
            // SAFETY: as in `forward`; this task writes frame bi's rows of dq only.
            unsafe {
                // dZ_h (m x d, rows i heads + h) = G_h W_v,h.
                for h in 0..heads {
                    product(
                        (m, d, dh),
                        Scalars::rows(g.as_ptr().add(bi * m * inner + h * dh), inner),
                        Rows {
                            ptr: w.as_ptr().add((inner + h * dh) * d),
                            rs: d,
                        },
                        (rhs.as_mut_ptr().add(h * d), heads * d),
                        1.0,
                    );
                }
                // dP^T (rows x hq) = Y dZ^T; dS = P (dP - rowsum(P dP)).
                let (dzt, dzts) = transposed(&rhs[..hq * d], (hq, d));
                product(
                    (rows, hq, d),
                    Scalars::rows(yb.as_ptr(), d),
                    Rows {
                        ptr: dzt.as_ptr(),
                        rs: dzts,
                    },
                    (dpt.as_mut_ptr(), hqp),
                    1.0,
                );
                let (pl, dsl) = lhs.split_at_mut(hq * rows);
                for (j, (ds, pr)) in dsl
                    .chunks_exact_mut(rows)
                    .zip(pl.chunks_exact(rows))
                    .enumerate()
                {
                    let dot: f32 = pr
                        .iter()
                        .enumerate()
                        .map(|(t, p)| p * dpt[t * hqp + j])
                        .sum();
                    for (t, (v, &p)) in ds.iter_mut().zip(pr).enumerate() {
                        *v = p * (dpt[t * hqp + j] - dot);
                    }
                }
                // dQ' = dS Y.
                product(
                    (hq, d, rows),
                    Scalars::rows(dsl.as_ptr(), rows),
                    Rows {
                        ptr: yb.as_ptr(),
                        rs: d,
                    },
                    (dqa.as_mut_ptr(), d),
                    1.0,
                );
                // dY = [P; dS]^T [dZ; Q'].
                product(
                    (rows, d, 2 * hq),
                    Scalars::transposed(lhs.as_ptr(), rows),
                    Rows {
                        ptr: rhs.as_ptr(),
                        rs: d,
                    },
                    (dy.as_mut_ptr(), d),
                    1.0,
                );
                // dq_h = scale dQ'_h W_k,h^T.
                for h in 0..heads {
                    product(
                        (m, dh, d),
                        Scalars::rows(dqa.as_ptr().add(h * d), heads * d),
                        Rows {
                            ptr: wkt.as_ptr().add(h * dh),
                            rs: wts,
                        },
                        (dq_ptr.at(bi * m * inner + h * dh), inner),
                        scale,
                    );
                }
            }
            dlb.copy_from_slice(&dy[n * d..]);
            let mut s = NormSums::zeros(d);
            for r in 0..n {
                let xr = &xhat[(bi * n + r) * d..(bi * n + r + 1) * d];
                s.add_row(&dy[r * d..(r + 1) * d], xr, gamma, rstd[bi * n + r]);
            }
            s
        })
        .collect();
    let mut total = NormSums::zeros(d);
    sums.iter().for_each(|s| total.add(s));
    // dW_v,h = Σ G_h^T Z_h and dW_k,h = scale Σ q_h^T dQ'_h over all frames' latents, one
    // task each.
    let mut dw = vec![0f32; 2 * inner * d];
    let dw_ptr = SyncPtr(dw.as_mut_ptr());
    let dq_abs = &dq_abs;
    (0..2 * heads).into_par_iter().for_each(|task| {
        let (h, values) = (task % heads, task >= heads);
        let (src, rhs, at, alpha) = if values {
            (g, &fwd.z, (inner + h * dh) * d, 1.0)
        } else {
            (q, dq_abs, h * dh * d, scale)
        };
        // SAFETY: g and q are (b m x inner), Z and dQ' (b m heads x d); task (h, values)
        // writes rows at..at + dh d of dW only.
        unsafe {
            product(
                (dh, d, b * m),
                Scalars::transposed(src.as_ptr().add(h * dh), inner),
                Rows {
                    ptr: rhs.as_ptr().add(h * d),
                    rs: heads * d,
                },
                (dw_ptr.at(at), d),
                alpha,
            );
        }
    });
    Grads {
        dw,
        dlat,
        dq,
        sums: total,
    }
}
