//! Self-attention over `[head_f; tail]` for frames `f`, where the `n` tail rows are the same in
//! every frame: the video decoders' first block, whose 196 mask tokens (`mask_token` plus the
//! fixed position table) meet the frame's 10 \[OBS\] rows only in the attention.
//!
//! The tail's queries and keys are the same in every frame, so their scores against each other
//! are one `n x n` matrix per head for the whole batch. With `P` its softmax over the tail's
//! keys and `L` the rows' log-sum-exp, a frame's tail rows need only their scores against its
//! own `q` head keys: with `m_f = max(L, s_f)`, `e_f = exp(s_f - m_f)`, `c_f = exp(L - m_f)`,
//! `Z_f = c_f + Σ e_f` and `w_f = c_f / Z_f`, the attention's probabilities over the tail's keys
//! are `w_f P` and the output is `w_f (P V) + (e_f / Z_f) V_head,f`. Backward, the tail's share
//! of every frame's gradient sums into `H = Σ_f w_f G_f` and `d = Σ_f w_f δ_f` (`δ_f` the rows'
//! `G · out`), and `D = P ⊙ (H V^T - d 1^T)` gives the tail's query, key and value gradients
//! once (`s D K`, `s D^T Q`, `P^T H`). The frames' head rows attend over all keys as usual.
//!
//! The results are the attention's on the concatenation to float rounding (the sums run in
//! another order; tested). It runs on the AVX-512 head products
//! ([`crate::head_products`]), one task per head, each going over the frames in order,
//! so the values do not depend on the threads.

use candle_core::{Result, Tensor};
use rayon::prelude::*;

use crate::head_products::{self as hp, Rows, Scalars};

/// Whether [`SharedTailAttention`] runs on this CPU.
pub(crate) fn available() -> bool {
    hp::available()
}

/// What one head keeps from the forward pass for its backward pass.
struct HeadState {
    /// Softmax of the tail rows' scores over the tail's keys, `(n, np)`.
    p_tail: Vec<f32>,
    /// Per frame and tail row, the weight of the tail's keys, `(b, n)`.
    w: Vec<f32>,
    /// Per frame, the tail rows' probabilities over the frame's head keys, `(b, n, qp)`.
    p_tail_head: Vec<f32>,
    /// Per frame, the head rows' probabilities over all keys, `(b, q, nap)` (head keys first).
    p_head: Vec<f32>,
}

/// The attention of [`SharedTailAttention::forward`]: sizes and what its backward pass needs.
pub(crate) struct SharedTailAttention {
    b: usize,
    q: usize,
    n: usize,
    heads: usize,
    d: usize,
    scale: f32,
    states: Vec<HeadState>,
}

/// `n` rounded up to whole 16-lane vectors.
fn padded(n: usize) -> usize {
    n.div_ceil(16) * 16
}

/// [`hp::product`] with the widest blocks.
///
/// # Safety
/// As [`hp::product`].
#[allow(clippy::too_many_arguments)]
unsafe fn product(
    dims: (usize, usize, usize),
    a: Scalars,
    y: *const f32,
    y_rs: usize,
    out: *mut f32,
    out_rs: usize,
    alpha: f32,
) {
    // SAFETY: the caller's contract.
    unsafe {
        hp::product(
            dims,
            a,
            Rows { ptr: y, rs: y_rs },
            out,
            out_rs,
            alpha,
            hp::WIDE,
        )
    }
}

/// `acc += x` over the first `len` values of rows of `stride` values, `rows` of them.
fn add_rows(acc: &mut [f32], x: &[f32], rows: usize, stride: usize, len: usize) {
    for r in 0..rows {
        let (a, x) = (&mut acc[r * stride..][..len], &x[r * stride..][..len]);
        a.iter_mut().zip(x).for_each(|(a, x)| *a += x);
    }
}

/// `out` `(q, nap)` = `alpha a [y_head^T | y_tail^T]`: a frame's `q` head rows against the
/// head's `q` keys, then the tail's `n`, with `y_head^T` `(d, qp)` and `y_tail^T` `(d, np)`
/// packed transposed; the padding is zeroed.
///
/// # Safety
/// `a` must be readable at `q` rows of `d` values, the packs as described; AVX-512 must be
/// available.
unsafe fn over_all_keys(
    a: Scalars,
    (q, n, nap, d): (usize, usize, usize, usize),
    (y_head_t, y_tail_t): (&[f32], &[f32]),
    out: &mut [f32],
    alpha: f32,
) {
    let (qp, np) = (padded(q), padded(n));
    assert!(out.len() >= q * nap && y_head_t.len() >= d * qp && y_tail_t.len() >= d * np);
    out.fill(0.0);
    let o = out.as_mut_ptr();
    // SAFETY: out holds q rows of nap >= q + n values; the packs as checked.
    unsafe {
        product((q, q, d), a, y_head_t.as_ptr(), qp, o, nap, alpha);
        product((q, n, d), a, y_tail_t.as_ptr(), np, o.add(q), nap, alpha);
    }
}

/// `out` `(q, dp)` = `alpha (x[:, ..q] y_head + x[:, q..q + n] y_tail)` for `x` `(q, nap)` as
/// [`over_all_keys`] lays it out and `y_head` `(q, dp)`, `y_tail` `(n, dp)` packed rows;
/// `scratch` holds `q * dp` values.
///
/// # Safety
/// The packs as described; AVX-512 must be available.
unsafe fn from_all_keys(
    x: &[f32],
    (q, n, nap, d, dp): (usize, usize, usize, usize, usize),
    (y_head, y_tail): (&[f32], &[f32]),
    alpha: f32,
    out: &mut [f32],
    scratch: &mut [f32],
) {
    assert!(x.len() >= q * nap && y_head.len() >= q * dp && y_tail.len() >= n * dp);
    let (xh, xt) = (
        Scalars::rows(x.as_ptr(), nap),
        Scalars::rows(x[q..].as_ptr(), nap),
    );
    // SAFETY: x holds q rows of nap >= q + n values; out and scratch q rows of dp.
    unsafe {
        product(
            (q, d, q),
            xh,
            y_head.as_ptr(),
            dp,
            out.as_mut_ptr(),
            dp,
            alpha,
        );
        product(
            (q, d, n),
            xt,
            y_tail.as_ptr(),
            dp,
            scratch.as_mut_ptr(),
            dp,
            alpha,
        );
    }
    add_rows(out, scratch, q, dp, d);
}

/// For `x` `(q, nap)`, a frame's head rows over the head's `q` keys and then the tail's `n`:
/// `head += alpha x[:, ..q]^T y` and `tail += alpha x[:, q..q + n]^T y`, with `y` the `q` rows
/// `(q, dp)` of a packed operand; `scratch` holds `q * dp` and `n * dp` values.
///
/// # Safety
/// `y` must hold `q` rows of `dp` values; AVX-512 must be available.
unsafe fn split_transposed(
    x: &[f32],
    (q, n, nap, d, dp): (usize, usize, usize, usize, usize),
    y: *const f32,
    alpha: f32,
    (head, tail): (&mut [f32], &mut [f32]),
    (tq, tn): (&mut [f32], &mut [f32]),
) {
    let x_head = Scalars::transposed(x.as_ptr(), nap);
    let x_tail = Scalars {
        ptr: x[q..].as_ptr(),
        rs: 1,
        cs: nap,
    };
    // SAFETY: x holds q rows of nap >= q + n values; the scratch buffers and y as documented.
    unsafe {
        product((q, d, q), x_head, y, dp, tq.as_mut_ptr(), dp, alpha);
        product((n, d, q), x_tail, y, dp, tn.as_mut_ptr(), dp, alpha);
    }
    add_rows(head, tq, q, dp, d);
    add_rows(tail, tn, n, dp, d);
}

/// Softmax's backward pass over rows of `stride` values: `ds = p ⊙ (ds - delta 1^T)` on the first
/// `width` values of each row, `ds` holding `dP` on entry.
fn softmax_grad_rows(ds: &mut [f32], p: &[f32], delta: &[f32], stride: usize, width: usize) {
    for (r, &dr) in delta.iter().enumerate() {
        let (ds, p) = (&mut ds[r * stride..][..width], &p[r * stride..][..width]);
        ds.iter_mut()
            .zip(p)
            .for_each(|(ds, p)| *ds = p * (*ds - dr));
    }
}

/// The values of a contiguous f32 CPU tensor.
fn values(t: &Tensor) -> Result<Vec<f32>> {
    t.flatten_all()?.to_vec1::<f32>()
}

impl SharedTailAttention {
    /// The attention of `[head_f; tail]` for `head` `(b, q, 3 D)` and `tail` `(n, 3 D)`, both
    /// packed q|k|v projections of `heads` heads: the output `(b, q + n, D)`. No mask, no
    /// dropout. [`available`] must be true.
    pub(crate) fn forward(
        head: &Tensor,
        tail: &Tensor,
        heads: usize,
        scale: f64,
    ) -> Result<(Self, Tensor)> {
        let (b, q, three_d) = head.dims3()?;
        let (n, tail_cols) = tail.dims2()?;
        if tail_cols != three_d || !three_d.is_multiple_of(3 * heads) || !available() {
            candle_core::bail!("shared-tail attention: shapes {head:?} and {tail:?}, or no AVX-512")
        }
        let d = three_d / (3 * heads);
        let mut op = Self {
            b,
            q,
            n,
            heads,
            d,
            scale: scale as f32,
            states: Vec::new(),
        };
        let (hv, tv) = (values(head)?, values(tail)?);
        let dm = heads * d;
        let mut out = vec![0f32; b * (q + n) * dm];
        let ptr = crate::util::SyncPtr(out.as_mut_ptr());
        op.states = (0..heads)
            .into_par_iter()
            .map(|h| {
                // SAFETY: head h writes only its own d columns of `out`.
                unsafe { op.head_forward(h, &hv, &tv, ptr) }
            })
            .collect();
        let out = Tensor::from_vec(out, (b, q + n, dm), head.device())?;
        Ok((op, out))
    }

    /// One head's forward pass; writes its columns of the output.
    ///
    /// # Safety
    /// `out` holds `b * (q + n) * D` values, of which this head writes only its own columns.
    unsafe fn head_forward(
        &self,
        h: usize,
        head: &[f32],
        tail: &[f32],
        out: crate::util::SyncPtr,
    ) -> HeadState {
        let Self { b, q, n, d, .. } = *self;
        let s = self.scale;
        let dm = self.heads * d;
        let r3 = 3 * dm;
        let (qo, ko, vo) = (h * d, dm + h * d, 2 * dm + h * d);
        let (np, qp, nap, dp) = (padded(n), padded(q), padded(q + n), padded(d));
        let tp = tail.as_ptr();
        // SAFETY (every product and pack below): operands are the q|k|v buffers at this head's
        // columns (`d` values of rows `r3` apart) and the padded buffers made here, each read
        // within the extents the call names.
        unsafe {
            let (mut k_tail_t, mut v_tail, mut tmp) = (Vec::new(), Vec::new(), vec![0f32; n * dp]);
            hp::pack_transposed(tp.add(ko), r3, (n, d), &mut k_tail_t);
            hp::pack_rows(tp.add(vo), r3, (n, d), &mut v_tail);
            // The tail rows against the tail's keys: softmax P and log-sum-exp L.
            let mut scores = vec![0f32; n * np];
            let q_tail = Scalars::rows(tp.add(qo), r3);
            product(
                (n, n, d),
                q_tail,
                k_tail_t.as_ptr(),
                np,
                scores.as_mut_ptr(),
                np,
                s,
            );
            let mut p_tail = vec![0f32; n * np];
            let mut lse = vec![0f32; n];
            for (r, l) in lse.iter_mut().enumerate() {
                let (x, p) = (&mut scores[r * np..][..np], &mut p_tail[r * np..][..np]);
                let (max, sum) = hp::softmax_row_stats(x, p, n);
                *l = max + sum.ln();
            }
            // P V, shared by every frame.
            let mut pv = vec![0f32; n * dp];
            let pa = Scalars::rows(p_tail.as_ptr(), np);
            product((n, d, n), pa, v_tail.as_ptr(), dp, pv.as_mut_ptr(), dp, 1.0);
            let mut w = vec![0f32; b * n];
            let mut p_tail_head = vec![0f32; b * n * qp];
            let mut p_head = vec![0f32; b * q * nap];
            let (mut k_head_t, mut v_head) = (Vec::new(), Vec::new());
            let mut head_scores = vec![0f32; q * nap];
            let mut t1 = vec![0f32; q * dp];
            for f in 0..b {
                let hb = head.as_ptr().add(f * q * r3);
                let ob = out.at(f * (q + n) * dm + h * d);
                hp::pack_transposed(hb.add(ko), r3, (q, d), &mut k_head_t);
                hp::pack_rows(hb.add(vo), r3, (q, d), &mut v_head);
                // The tail rows against this frame's head keys.
                let e = &mut p_tail_head[f * n * qp..][..n * qp];
                product(
                    (n, q, d),
                    q_tail,
                    k_head_t.as_ptr(),
                    qp,
                    e.as_mut_ptr(),
                    qp,
                    s,
                );
                for r in 0..n {
                    let row = &mut e[r * qp..][..q];
                    let m = row.iter().fold(lse[r], |m, &x| m.max(x));
                    let c = (lse[r] - m).exp();
                    let mut z = c;
                    for x in row.iter_mut() {
                        *x = (*x - m).exp();
                        z += *x;
                    }
                    let inv = 1.0 / z;
                    w[f * n + r] = c * inv;
                    row.iter_mut().for_each(|x| *x *= inv);
                }
                product(
                    (n, d, q),
                    Scalars::rows(e.as_ptr(), qp),
                    v_head.as_ptr(),
                    dp,
                    tmp.as_mut_ptr(),
                    dp,
                    1.0,
                );
                for r in 0..n {
                    let o = std::slice::from_raw_parts_mut(ob.add((q + r) * dm), d);
                    let wr = w[f * n + r];
                    for (c, o) in o.iter_mut().enumerate() {
                        *o = tmp[r * dp + c] + wr * pv[r * dp + c];
                    }
                }
                // The head rows against every key: the head's first, then the tail's.
                let qh = Scalars::rows(hb.add(qo), r3);
                let keys = (&k_head_t[..], &k_tail_t[..]);
                over_all_keys(qh, (q, n, nap, d), keys, &mut head_scores, s);
                let ph = &mut p_head[f * q * nap..][..q * nap];
                for i in 0..q {
                    hp::softmax_row(
                        &mut head_scores[i * nap..][..nap],
                        &mut ph[i * nap..][..nap],
                        q + n,
                    );
                }
                let values = (&v_head[..], &v_tail[..]);
                from_all_keys(ph, (q, n, nap, d, dp), values, 1.0, &mut t1, &mut tmp);
                for i in 0..q {
                    let o = std::slice::from_raw_parts_mut(ob.add(i * dm), d);
                    o.copy_from_slice(&t1[i * dp..][..d]);
                }
            }
            HeadState {
                p_tail,
                w,
                p_tail_head,
                p_head,
            }
        }
    }

    /// The gradients of the packed projections, `(b, q, 3 D)` for the head and `(n, 3 D)` for
    /// the tail (summed over the frames), from the forward inputs, the output `out` and its
    /// gradient `grad` (both `(b, q + n, D)`).
    pub(crate) fn grads(
        &self,
        head: &Tensor,
        tail: &Tensor,
        out: &Tensor,
        grad: &Tensor,
    ) -> Result<(Tensor, Tensor)> {
        let Self { b, q, n, d, .. } = *self;
        let dm = self.heads * d;
        let (hv, tv) = (values(head)?, values(tail)?);
        let (ov, gv) = (values(out)?, values(grad)?);
        if ov.len() != b * (q + n) * dm || gv.len() != ov.len() {
            candle_core::bail!("shared-tail attention: output or gradient of another shape")
        }
        let mut d_head = vec![0f32; b * q * 3 * dm];
        let mut d_tail = vec![0f32; n * 3 * dm];
        let (hp_, tp_) = (
            crate::util::SyncPtr(d_head.as_mut_ptr()),
            crate::util::SyncPtr(d_tail.as_mut_ptr()),
        );
        (0..self.heads).into_par_iter().for_each(|h| {
            // SAFETY: head h writes only its own columns of the two gradients.
            unsafe { self.head_backward(h, (&hv, &tv, &ov, &gv), hp_, tp_) }
        });
        let dev = head.device();
        Ok((
            Tensor::from_vec(d_head, (b, q, 3 * dm), dev)?,
            Tensor::from_vec(d_tail, (n, 3 * dm), dev)?,
        ))
    }

    /// One head's backward pass; writes its columns of the two gradients.
    ///
    /// # Safety
    /// The pointers hold `b * q * 3 D` and `n * 3 D` values, of which this head writes only its
    /// own columns.
    unsafe fn head_backward(
        &self,
        h: usize,
        (head, tail, out, grad): (&[f32], &[f32], &[f32], &[f32]),
        d_head: crate::util::SyncPtr,
        d_tail: crate::util::SyncPtr,
    ) {
        let Self { b, q, n, d, .. } = *self;
        let s = self.scale;
        let st = &self.states[h];
        let dm = self.heads * d;
        let r3 = 3 * dm;
        let (qo, ko, vo) = (h * d, dm + h * d, 2 * dm + h * d);
        let (np, qp, nap, dp) = (padded(n), padded(q), padded(q + n), padded(d));
        let tp = tail.as_ptr();
        let dot = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(a, b)| a * b).sum::<f32>();
        // SAFETY (every product and pack below): as in `head_forward`; `out` and `grad` are read
        // at this head's columns of rows `dm` apart.
        unsafe {
            let (mut q_tail, mut k_tail, mut v_tail_t) = (Vec::new(), Vec::new(), Vec::new());
            hp::pack_rows(tp.add(qo), r3, (n, d), &mut q_tail);
            hp::pack_rows(tp.add(ko), r3, (n, d), &mut k_tail);
            hp::pack_transposed(tp.add(vo), r3, (n, d), &mut v_tail_t);
            // The tail's gradients, and the sums H and d over the frames.
            let (mut dq_t, mut dk_t, mut dv_t) =
                (vec![0f32; n * dp], vec![0f32; n * dp], vec![0f32; n * dp]);
            let (mut hsum, mut dsum) = (vec![0f32; n * dp], vec![0f32; n]);
            let (mut k_head, mut v_head_t, mut q_head) = (Vec::new(), Vec::new(), Vec::new());
            let (mut g_tail, mut g_head) = (Vec::new(), Vec::new());
            let mut ds_th = vec![0f32; n * qp];
            let mut delta = vec![0f32; n];
            let mut ds_h = vec![0f32; q * nap];
            let mut tn = vec![0f32; n * dp];
            let (mut dqh, mut dkh, mut dvh, mut t1) = (
                vec![0f32; q * dp],
                vec![0f32; q * dp],
                vec![0f32; q * dp],
                vec![0f32; q * dp],
            );
            for f in 0..b {
                let hb = head.as_ptr().add(f * q * r3);
                let rows = f * (q + n) * dm + h * d;
                let (ob, gb) = (&out[rows..], &grad[rows..]);
                hp::pack_rows(hb.add(ko), r3, (q, d), &mut k_head);
                hp::pack_rows(hb.add(qo), r3, (q, d), &mut q_head);
                hp::pack_transposed(hb.add(vo), r3, (q, d), &mut v_head_t);
                hp::pack_rows(gb.as_ptr().add(q * dm), dm, (n, d), &mut g_tail);
                hp::pack_rows(gb.as_ptr(), dm, (q, d), &mut g_head);
                // Tail rows.
                let w = &st.w[f * n..][..n];
                let p_th = &st.p_tail_head[f * n * qp..][..n * qp];
                for r in 0..n {
                    let (g, o) = (&gb[(q + r) * dm..][..d], &ob[(q + r) * dm..][..d]);
                    delta[r] = dot(g, o);
                    let hrow = &mut hsum[r * dp..][..d];
                    hrow.iter_mut().zip(g).for_each(|(hs, g)| *hs += w[r] * g);
                    dsum[r] += w[r] * delta[r];
                }
                let gt = Scalars::rows(gb.as_ptr().add(q * dm), dm);
                ds_th.fill(0.0);
                product(
                    (n, q, d),
                    gt,
                    v_head_t.as_ptr(),
                    qp,
                    ds_th.as_mut_ptr(),
                    qp,
                    1.0,
                );
                softmax_grad_rows(&mut ds_th, p_th, &delta, qp, q);
                let dsa = Scalars::rows(ds_th.as_ptr(), qp);
                product((n, d, q), dsa, k_head.as_ptr(), dp, tn.as_mut_ptr(), dp, s);
                add_rows(&mut dq_t, &tn, n, dp, d);
                let dst = Scalars::transposed(ds_th.as_ptr(), qp);
                product((q, d, n), dst, q_tail.as_ptr(), dp, dkh.as_mut_ptr(), dp, s);
                let pst = Scalars::transposed(p_th.as_ptr(), qp);
                product(
                    (q, d, n),
                    pst,
                    g_tail.as_ptr(),
                    dp,
                    dvh.as_mut_ptr(),
                    dp,
                    1.0,
                );
                // Head rows, over every key.
                let ph = &st.p_head[f * q * nap..][..q * nap];
                let gh = Scalars::rows(gb.as_ptr(), dm);
                let values_t = (&v_head_t[..], &v_tail_t[..]);
                over_all_keys(gh, (q, n, nap, d), values_t, &mut ds_h, 1.0);
                let delta_h: Vec<f32> = (0..q)
                    .map(|i| dot(&gb[i * dm..][..d], &ob[i * dm..][..d]))
                    .collect();
                softmax_grad_rows(&mut ds_h, ph, &delta_h, nap, q + n);
                let sizes = (q, n, nap, d, dp);
                let keys = (&k_head[..], &k_tail[..]);
                from_all_keys(&ds_h, sizes, keys, s, &mut dqh, &mut t1);
                let scratch = (&mut t1[..], &mut tn[..]);
                split_transposed(
                    &ds_h,
                    sizes,
                    q_head.as_ptr(),
                    s,
                    (&mut dkh, &mut dk_t),
                    scratch,
                );
                let scratch = (&mut t1[..], &mut tn[..]);
                split_transposed(
                    ph,
                    sizes,
                    g_head.as_ptr(),
                    1.0,
                    (&mut dvh, &mut dv_t),
                    scratch,
                );
                for i in 0..q {
                    let row = d_head.at((f * q + i) * r3);
                    for (off, src) in [(qo, &dqh), (ko, &dkh), (vo, &dvh)] {
                        std::ptr::copy_nonoverlapping(src.as_ptr().add(i * dp), row.add(off), d);
                    }
                }
            }
            // The tail rows' share over the tail's keys, once: D = P ⊙ (H V^T - d 1^T).
            let mut dmat = vec![0f32; n * np];
            let hs = Scalars::rows(hsum.as_ptr(), dp);
            product(
                (n, n, d),
                hs,
                v_tail_t.as_ptr(),
                np,
                dmat.as_mut_ptr(),
                np,
                1.0,
            );
            softmax_grad_rows(&mut dmat, &st.p_tail, &dsum, np, n);
            let pt = Scalars::transposed(st.p_tail.as_ptr(), np);
            product((n, d, n), pt, hsum.as_ptr(), dp, tn.as_mut_ptr(), dp, 1.0);
            add_rows(&mut dv_t, &tn, n, dp, d);
            let dt = Scalars::transposed(dmat.as_ptr(), np);
            product((n, d, n), dt, q_tail.as_ptr(), dp, tn.as_mut_ptr(), dp, s);
            add_rows(&mut dk_t, &tn, n, dp, d);
            let dr = Scalars::rows(dmat.as_ptr(), np);
            product((n, d, n), dr, k_tail.as_ptr(), dp, tn.as_mut_ptr(), dp, s);
            add_rows(&mut dq_t, &tn, n, dp, d);
            for r in 0..n {
                let row = d_tail.at(r * r3);
                for (off, src) in [(qo, &dq_t), (ko, &dk_t), (vo, &dv_t)] {
                    std::ptr::copy_nonoverlapping(src.as_ptr().add(r * dp), row.add(off), d);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::attention::ScoreMask;
    use candle_core::{Device, Var};

    /// Output and gradients against the attention on the concatenation `[head_f; tail]`, on odd
    /// sizes (heads of 7 channels, 3 head rows, 21 tail rows, 4 frames).
    #[test]
    fn equals_the_attention_on_the_concatenation() -> Result<()> {
        if !available() {
            return Ok(());
        }
        let dev = Device::Cpu;
        let (b, q, n, heads, d) = (4, 3, 21, 2, 7);
        let dm = heads * d;
        let scale = 1.0 / (d as f64).sqrt();
        let head = Tensor::randn(0f32, 1.5, (b, q, 3 * dm), &dev)?;
        let tail = Tensor::randn(0f32, 1.5, (n, 3 * dm), &dev)?;
        let grad = Tensor::randn(0f32, 1.0, (b, q + n, dm), &dev)?;

        // Reference: the concatenation through the attention node and candle's autograd.
        let (hv, tv) = (Var::from_tensor(&head)?, Var::from_tensor(&tail)?);
        let tail_b = tv.as_tensor().unsqueeze(0)?.broadcast_as((b, n, 3 * dm))?;
        let qkv = Tensor::cat(&[hv.as_tensor(), &tail_b], 1)?;
        let mask = ScoreMask {
            keep: None,
            bias: None,
        };
        let reference = crate::self_attention(crate::Kernels::FAST, &qkv, heads, scale, mask, None)
            .expect("the attention node")?;
        let grads = (reference.clone() * &grad)?.sum_all()?.backward()?;
        let (d_head, d_tail) = (
            grads.get(hv.as_tensor()).unwrap().clone(),
            grads.get(tv.as_tensor()).unwrap().clone(),
        );

        let (op, out) = SharedTailAttention::forward(&head, &tail, heads, scale)?;
        let (g_head, g_tail) = op.grads(&head, &tail, &out, &grad)?;
        let diff = |a: &Tensor, b: &Tensor| -> Result<f32> {
            (a - b)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()
        };
        assert!(
            diff(&out, &reference)? < 1e-5,
            "{}",
            diff(&out, &reference)?
        );
        assert!(
            diff(&g_head, &d_head)? < 1e-5,
            "{}",
            diff(&g_head, &d_head)?
        );
        assert!(
            diff(&g_tail, &d_tail)? < 1e-4,
            "{}",
            diff(&g_tail, &d_tail)?
        );
        // The gradients are not trivially small.
        assert!(d_tail.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()? > 0.1);

        // One task per head, the frames in order: the same bits on 1 and 3 threads.
        let bits_on = |threads: usize| -> Vec<u32> {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .expect("a pool");
            pool.install(|| {
                let (op, out) = SharedTailAttention::forward(&head, &tail, heads, scale).unwrap();
                let (g_head, g_tail) = op.grads(&head, &tail, &out, &grad).unwrap();
                [out, g_head, g_tail]
                    .iter()
                    .flat_map(|t| values(t).unwrap())
                    .map(f32::to_bits)
                    .collect()
            })
        };
        assert_eq!(bits_on(1), bits_on(3));
        Ok(())
    }
}
