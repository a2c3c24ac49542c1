//! Fused multi-head attention for f32 CPU tensors, on the packed `(b, n, heads * d)` layout the
//! projections produce (no head transposes, no intermediate `(b, h, n, n)` tensors).
//!
//! One task per (batch, head), run in parallel: `S = q k^T * scale` from that head's q and k
//! columns where they lie (strided operands, no copy) with a single-threaded GEMM (the `gemm` crate candle itself uses), the mask
//! (`S * keep + bias`, GPT-2's -1e4 replacement), a row softmax ([`super::math::softmax_rows`]),
//! and `S v` written straight into the head's columns of the output.

use candle_core::{CpuStorage, Layout, Result, Storage, Tensor};
use rayon::prelude::*;

/// A read-only f32 view of a 3-D tensor `(b, n, c)` whose last dimension is contiguous.
struct View<'a> {
    data: &'a [f32],
    offset: usize,
    batch_stride: usize,
    row_stride: usize,
    dims: (usize, usize, usize),
}

impl<'a> View<'a> {
    fn new(data: &'a [f32], layout: &Layout) -> Option<Self> {
        let dims = layout.dims();
        let stride = layout.stride();
        if dims.len() != 3 || (stride[2] != 1 && dims[2] > 1) {
            return None;
        }
        Some(Self {
            data,
            offset: layout.start_offset(),
            batch_stride: stride[0],
            row_stride: stride[1],
            dims: (dims[0], dims[1], dims[2]),
        })
    }
}

fn cpu_f32(t: &Tensor) -> Option<(candle_core::StorageRef<'_>, &Layout)> {
    let (storage, layout) = t.storage_and_layout();
    match &*storage {
        Storage::Cpu(CpuStorage::F32(_)) => Some((storage, layout)),
        _ => None,
    }
}

fn as_f32(s: &Storage) -> &[f32] {
    match s {
        Storage::Cpu(CpuStorage::F32(v)) => v,
        _ => unreachable!("checked by cpu_f32"),
    }
}

#[derive(Clone, Copy)]
struct SyncPtr(*mut f32);
// SAFETY: each task writes a disjoint set of (row, head) blocks of the output.
unsafe impl Send for SyncPtr {}
unsafe impl Sync for SyncPtr {}

impl SyncPtr {
    /// The pointer (a method, so closures capture the whole `Sync` wrapper).
    fn get(self) -> *mut f32 {
        self.0
    }
}

/// `c (m x n) = s * op(a) op(b)` on one thread; strides are (column, row) in elements.
///
/// # Safety
/// The pointers must address buffers that these sizes and strides stay within.
#[allow(clippy::too_many_arguments)]
unsafe fn product(
    (m, n, k): (usize, usize, usize),
    c: *mut f32,
    c_rs: usize,
    a: *const f32,
    (a_cs, a_rs): (usize, usize),
    b: *const f32,
    (b_cs, b_rs): (usize, usize),
    s: f32,
) {
    // SAFETY: the caller's contract.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            c,
            1,
            c_rs as isize,
            false,
            a,
            a_cs as isize,
            a_rs as isize,
            b,
            b_cs as isize,
            b_rs as isize,
            0.0,
            s,
            false,
            false,
            false,
            gemm::Parallelism::None,
        )
    }
}

/// One head of a packed view: row `r`, channel `i` at `ptr + r * rs + i`.
#[derive(Clone, Copy)]
struct Head {
    ptr: *const f32,
    rs: usize,
}

/// The checked inputs of one attention: packed q, k, v views and the masks.
struct Parsed<'a> {
    q: View<'a>,
    k: View<'a>,
    v: View<'a>,
    heads: usize,
    d: usize,
    scale: f32,
    keep: Option<&'a [f32]>,
    /// The bias and whether it has one `(nq, nk)` block per batch element.
    bias: Option<(&'a [f32], bool)>,
}

impl Parsed<'_> {
    /// `(b, nq, nk, c)`.
    fn dims(&self) -> (usize, usize, usize, usize) {
        let (b, nq, c) = self.q.dims;
        (b, nq, self.k.dims.1, c)
    }

    /// Head `h` of batch element `bi` of `view` in place: an `(n, d)` matrix with row stride
    /// `rs` (the products read it where it lies, without a copy).
    fn head(&self, view: &View, bi: usize, h: usize) -> Head {
        let n = view.dims.1;
        let start = view.offset + bi * view.batch_stride + h * self.d;
        let end = start + n.saturating_sub(1) * view.row_stride + self.d;
        assert!(
            n == 0 || end <= view.data.len(),
            "attention: head outside its tensor"
        );
        Head {
            // SAFETY: start <= end <= len (checked above; start alone when n == 0).
            ptr: unsafe { view.data.as_ptr().add(start.min(view.data.len())) },
            rs: view.row_stride,
        }
    }

    /// `softmax(q k^T * scale * keep + bias)` of one head, `(nq, nk)`.
    fn probabilities(&self, bi: usize, qh: Head, kh: Head) -> Vec<f32> {
        let (_, nq, nk, _) = self.dims();
        let d = self.d;
        let mut scores = vec![0f32; nq * nk];
        // SAFETY: qh (nq x d) and kh (nk x d) are heads of their views ([`Self::head`]),
        // scores (nq x nk) is contiguous row-major.
        unsafe {
            product(
                (nq, nk, d),
                scores.as_mut_ptr(),
                nk,
                qh.ptr,
                (1, qh.rs),
                kh.ptr,
                (kh.rs, 1),
                self.scale,
            );
        }
        if let Some(keep) = self.keep {
            for (s, &kp) in scores.iter_mut().zip(keep) {
                *s *= kp;
            }
        }
        if let Some((bias, per_batch)) = self.bias {
            let base = if per_batch { bi * nq * nk } else { 0 };
            for (s, &bv) in scores.iter_mut().zip(&bias[base..base + nq * nk]) {
                *s += bv;
            }
        }
        super::filled(nq * nk, |p| super::math::softmax_rows(&scores, p, nk))
    }
}

/// Checks and views `q`, `k`, `v` and the masks, then runs `f` on them; None when they are not
/// f32 CPU tensors of the form [`attention`] takes.
#[allow(clippy::too_many_arguments)]
fn with_inputs<R>(
    (q, k, v): (&Tensor, &Tensor, &Tensor),
    heads: usize,
    scale: f64,
    keep: Option<&Tensor>,
    bias: Option<&Tensor>,
    f: impl FnOnce(&Parsed) -> Result<R>,
) -> Option<Result<R>> {
    let keep = keep.map(|t| t.contiguous());
    let bias = bias.map(|t| t.contiguous());
    let keep = match keep {
        Some(Ok(t)) => Some(t),
        Some(Err(e)) => return Some(Err(e)),
        None => None,
    };
    let bias = match bias {
        Some(Ok(t)) => Some(t),
        Some(Err(e)) => return Some(Err(e)),
        None => None,
    };
    let (qs, ql) = cpu_f32(q)?;
    let (ks, kl) = cpu_f32(k)?;
    let (vs, vl) = cpu_f32(v)?;
    let qv = View::new(as_f32(&qs), ql)?;
    let kv = View::new(as_f32(&ks), kl)?;
    let vv = View::new(as_f32(&vs), vl)?;
    let (b, nq, c) = qv.dims;
    let nk = kv.dims.1;
    if kv.dims != (b, nk, c) || vv.dims != (b, nk, c) || heads == 0 || c % heads != 0 {
        return None;
    }
    // keep is one (nq, nk) block for all; bias one, or one per batch element. Other
    // broadcasts (a (b, 1, 1, nk) padding bias, say) are left to the composition.
    if keep.as_ref().is_some_and(|t| t.elem_count() != nq * nk)
        || bias
            .as_ref()
            .is_some_and(|t| t.elem_count() != nq * nk && t.elem_count() != b * nq * nk)
    {
        return None;
    }
    let keep_guard = keep.as_ref().map(|t| t.storage_and_layout());
    let bias_guard = bias.as_ref().map(|t| t.storage_and_layout());
    let keep_data = keep_guard
        .as_ref()
        .map(|(s, l)| as_f32_checked(s).map(|d| &d[l.start_offset()..]));
    let bias_data = bias_guard
        .as_ref()
        .map(|(s, l)| as_f32_checked(s).map(|d| &d[l.start_offset()..]));
    let keep_data: Option<&[f32]> = match keep_data {
        Some(Some(d)) if d.len() >= nq * nk => Some(d),
        Some(_) => return None,
        None => None,
    };
    let bias_data = match bias_data {
        Some(Some(d)) if bias.as_ref().is_some_and(|t| t.elem_count() == b * nq * nk) => {
            Some((d, true))
        }
        Some(Some(d)) => Some((d, false)),
        Some(_) => return None,
        None => None,
    };
    let parsed = Parsed {
        q: qv,
        k: kv,
        v: vv,
        heads,
        d: c / heads,
        scale: scale as f32,
        keep: keep_data,
        bias: bias_data,
    };
    Some(f(&parsed))
}

/// A dropout mask as 0/1 bytes `(b, h, nq, nk)` and the factor of the kept elements.
pub type DropMask<'a> = (&'a [u8], f32);

/// The bytes of a contiguous u8 CPU tensor.
pub fn u8_data(t: &Tensor) -> Option<(candle_core::StorageRef<'_>, usize, usize)> {
    let (s, l) = t.storage_and_layout();
    let (start, end) = l.contiguous_offsets()?;
    match &*s {
        Storage::Cpu(CpuStorage::U8(_)) => Some((s, start, end)),
        _ => None,
    }
}

/// The slice behind [`u8_data`].
pub fn u8_slice<'a>(s: &'a candle_core::StorageRef<'_>, start: usize, end: usize) -> &'a [u8] {
    match &**s {
        Storage::Cpu(CpuStorage::U8(v)) => &v[start..end],
        _ => unreachable!("checked by u8_data"),
    }
}

/// Multiplies head `task`'s probabilities by its block of the dropout mask.
fn apply_drop(p: &mut [f32], drop: Option<DropMask<'_>>, task: usize) {
    if let Some((mask, factor)) = drop {
        let block = &mask[task * p.len()..(task + 1) * p.len()];
        for (v, &m) in p.iter_mut().zip(block) {
            *v *= m as f32 * factor;
        }
    }
}

/// `softmax(q k^T * scale * keep + bias) v` per head. `q` `(b, nq, h*d)`, `k` and `v`
/// `(b, nk, h*d)`; `keep` `(nq, nk)` and `bias` `(nq, nk)` or `(b, 1, nq, nk)`, both optional.
/// Returns `(b, nq, h*d)`, or None when the inputs are not f32 CPU tensors of that form.
pub fn attention(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    heads: usize,
    scale: f64,
    keep: Option<&Tensor>,
    bias: Option<&Tensor>,
) -> Option<Result<Tensor>> {
    attention_with_dropout(q, k, v, heads, scale, (keep, bias), None)
}

/// [`attention`] with the probabilities multiplied by a dropout mask (in training).
#[allow(clippy::too_many_arguments)]
pub fn attention_with_dropout(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    heads: usize,
    scale: f64,
    (keep, bias): (Option<&Tensor>, Option<&Tensor>),
    drop: Option<DropMask<'_>>,
) -> Option<Result<Tensor>> {
    let dev = q.device().clone();
    with_inputs((q, k, v), heads, scale, keep, bias, |p| {
        let (b, nq, nk, c) = p.dims();
        if drop.is_some_and(|(m, _)| m.len() != b * p.heads * nq * nk) {
            candle_core::bail!(
                "attention: dropout mask of {} for {b}x{}x{nq}x{nk}",
                drop.map_or(0, |m| m.0.len()),
                p.heads
            )
        }
        let d = p.d;
        let mut out = vec![0f32; b * nq * c];
        let out_ptr = SyncPtr(out.as_mut_ptr());
        (0..b * p.heads).into_par_iter().for_each(move |task| {
            let (bi, h) = (task / p.heads, task % p.heads);
            let (qh, kh, vh) = (
                p.head(&p.q, bi, h),
                p.head(&p.k, bi, h),
                p.head(&p.v, bi, h),
            );
            let mut probs = p.probabilities(bi, qh, kh);
            apply_drop(&mut probs, drop, task);
            // SAFETY: vh is a head of its view; task (bi, h) writes rows bi*nq.. and columns
            // h*d..(h+1)*d only.
            unsafe {
                product(
                    (nq, d, nk),
                    out_ptr.get().add(bi * nq * c + h * d),
                    c,
                    probs.as_ptr(),
                    (1, nk),
                    vh.ptr,
                    (1, vh.rs),
                    1.0,
                );
            }
        });
        Tensor::from_vec(out, (b, nq, c), &dev)
    })
}

/// The backward pass of [`attention_with_dropout`] for the output's gradient `g` `(b, nq, h*d)`:
/// `(dq, dk, dv)` in the packed layouts of `q`, `k`, `v`. Per head, with `P` recomputed, `D`
/// the dropout mask: `dV = (P D)^T G`, `dP = (G V^T) D`, `dS = P (dP - rowsum(dP P)) keep *
/// scale`, `dQ = dS K`, `dK = dS^T Q`.
#[allow(clippy::too_many_arguments)]
pub fn attention_backward(
    (q, k, v): (&Tensor, &Tensor, &Tensor),
    g: &Tensor,
    heads: usize,
    scale: f64,
    (keep, bias): (Option<&Tensor>, Option<&Tensor>),
    drop: Option<DropMask<'_>>,
) -> Option<Result<[Tensor; 3]>> {
    let dev = q.device().clone();
    let g = match g.contiguous() {
        Ok(g) => g,
        Err(e) => return Some(Err(e)),
    };
    let (gs, gl) = cpu_f32(&g)?;
    let gv = View::new(as_f32(&gs), gl)?;
    with_inputs((q, k, v), heads, scale, keep, bias, |p| {
        let (b, nq, nk, c) = p.dims();
        if gv.dims != (b, nq, c) || drop.is_some_and(|(m, _)| m.len() != b * p.heads * nq * nk) {
            candle_core::bail!(
                "attention backward: gradient {:?} or dropout mask of the wrong size",
                gv.dims
            )
        }
        let d = p.d;
        let mut dq = vec![0f32; b * nq * c];
        let mut dk = vec![0f32; b * nk * c];
        let mut dv = vec![0f32; b * nk * c];
        let ptrs = (
            SyncPtr(dq.as_mut_ptr()),
            SyncPtr(dk.as_mut_ptr()),
            SyncPtr(dv.as_mut_ptr()),
        );
        let gv = &gv;
        (0..b * p.heads).into_par_iter().for_each(move |task| {
            let (bi, h) = (task / p.heads, task % p.heads);
            let (qh, kh, vh) = (
                p.head(&p.q, bi, h),
                p.head(&p.k, bi, h),
                p.head(&p.v, bi, h),
            );
            let gh = p.head(gv, bi, h);
            let probs = p.probabilities(bi, qh, kh);
            let mut dropped = probs.clone();
            apply_drop(&mut dropped, drop, task);
            let mut dp = vec![0f32; nq * nk];
            // SAFETY: qh, kh, vh, gh are heads of their views, every other buffer is contiguous
            // row-major of the sizes named; task (bi, h)
            // writes rows of batch element bi and columns h*d..(h+1)*d of dq, dk, dv only.
            unsafe {
                // dV (nk x d) = (P D)^T (nk x nq) G (nq x d)
                product(
                    (nk, d, nq),
                    ptrs.2.get().add(bi * nk * c + h * d),
                    c,
                    dropped.as_ptr(),
                    (nk, 1),
                    gh.ptr,
                    (1, gh.rs),
                    1.0,
                );
                // dP (nq x nk) = G (nq x d) V^T (d x nk)
                product(
                    (nq, nk, d),
                    dp.as_mut_ptr(),
                    nk,
                    gh.ptr,
                    (1, gh.rs),
                    vh.ptr,
                    (vh.rs, 1),
                    1.0,
                );
            }
            apply_drop(&mut dp, drop, task);
            // dS = P (dP - rowsum(dP P)) keep * scale, in place of dP.
            for (r, (dpr, pr)) in dp
                .chunks_exact_mut(nk)
                .zip(probs.chunks_exact(nk))
                .enumerate()
            {
                let row: f32 = dpr.iter().zip(pr).map(|(a, b)| a * b).sum();
                for (j, (x, &pv)) in dpr.iter_mut().zip(pr).enumerate() {
                    let kp = p.keep.map_or(1.0, |keep| keep[r * nk + j]);
                    *x = pv * (*x - row) * kp * p.scale;
                }
            }
            // SAFETY: as above.
            unsafe {
                // dQ (nq x d) = dS (nq x nk) K (nk x d)
                product(
                    (nq, d, nk),
                    ptrs.0.get().add(bi * nq * c + h * d),
                    c,
                    dp.as_ptr(),
                    (1, nk),
                    kh.ptr,
                    (1, kh.rs),
                    1.0,
                );
                // dK (nk x d) = dS^T (nk x nq) Q (nq x d)
                product(
                    (nk, d, nq),
                    ptrs.1.get().add(bi * nk * c + h * d),
                    c,
                    dp.as_ptr(),
                    (nk, 1),
                    qh.ptr,
                    (1, qh.rs),
                    1.0,
                );
            }
        });
        Ok([
            Tensor::from_vec(dq, (b, nq, c), &dev)?,
            Tensor::from_vec(dk, (b, nk, c), &dev)?,
            Tensor::from_vec(dv, (b, nk, c), &dev)?,
        ])
    })
}

fn as_f32_checked(s: &Storage) -> Option<&[f32]> {
    match s {
        Storage::Cpu(CpuStorage::F32(v)) => Some(v),
        _ => None,
    }
}
