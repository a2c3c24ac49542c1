//! Fused multi-head attention for f32 CPU tensors, on the packed `(b, n, heads * d)` layout the
//! projections produce (no head transposes, no intermediate `(b, h, n, n)` tensors).
//!
//! One task per (batch, head), run in parallel: `S = q k^T * scale` from that head's q and k
//! columns where they lie (strided operands, no copy) with a single-threaded GEMM (the `gemm` crate candle itself uses), the mask
//! (`S * keep + bias`, GPT-2's -1e4 replacement), a row softmax ([`crate::math::softmax_rows`]),
//! and `S v` written straight into the head's columns of the output. On AVX-512 CPUs, heads of up
//! to 64 channels take the register-blocked products of [`crate::head_products`] instead, on
//! operands packed once per head (`k^T` and `v^T` as rows of keys, `k`, `q`, `v` and the
//! gradient as rows padded to 16 lanes); there a causal keep mask stops each tile of 16 query
//! rows at the keys its rows can see, skipping only probabilities that are exactly 0
//! (`kernels::causal_tiles`).

use std::cell::RefCell;

use candle_core::{CpuStorage, Layout, Result, Storage, Tensor};
use rayon::prelude::*;

use crate::causal_tiles::{self as ct, CausalTiles, TILE};
use crate::head_products::{self as hp, Rows, Scalars};
use crate::util::SyncPtr;

/// A read-only f32 view of a 3-D tensor `(b, n, c)` whose last dimension is contiguous.
pub(crate) struct View<'a> {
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

    /// `(b, n, c)`.
    pub(crate) fn dims(&self) -> (usize, usize, usize) {
        self.dims
    }

    /// Row `r` of batch element `bi`: its `c` values.
    pub(crate) fn row(&self, bi: usize, r: usize) -> &'a [f32] {
        let at = self.offset + bi * self.batch_stride + r * self.row_stride;
        &self.data[at..at + self.dims.2]
    }
}

/// `f` on the view of `t`, an f32 CPU tensor `(b, n, c)` whose last dimension is contiguous
/// (a slice of a packed projection, say); None for any other tensor.
pub(crate) fn with_view<R>(t: &Tensor, f: impl FnOnce(&View<'_>) -> R) -> Option<R> {
    let (s, l) = cpu_f32(t)?;
    let view = View::new(as_f32(&s), l)?;
    Some(f(&view))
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
    crate::flops::count(m, n, k);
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
    /// Where `keep` ends in each tile of query rows (packed-head path only).
    tiles: Option<CausalTiles>,
    /// Whether the tiles computed short of the last key are counted (in the test that
    /// switched it on for its calls, so that tests beside it on the pool's threads do not
    /// count).
    #[cfg(test)]
    count_narrow: bool,
}

/// Per-thread buffers of the packed-head path: packed operands and `(nq, nk)` score rows.
#[derive(Default)]
struct Scratch {
    kt: Vec<f32>,
    vt: Vec<f32>,
    kp: Vec<f32>,
    vp: Vec<f32>,
    qp: Vec<f32>,
    gp: Vec<f32>,
    s: Vec<f32>,
    p: Vec<f32>,
    pd: Vec<f32>,
    /// The widths the probabilities were computed to, per tile of query rows.
    w: Vec<usize>,
}

thread_local! {
    static SCRATCH: RefCell<Scratch> = RefCell::new(Scratch::default());
}

/// Whether the causal tiles are switched off (in tests, to compare against the full products).
fn no_tiles() -> bool {
    #[cfg(test)]
    if tests::NO_TILES.with(|c| c.get()) {
        return true;
    }
    false
}

/// Row and vector blocks of the products whose output is one head, `d` wide.
fn head_block(d: usize) -> (usize, usize) {
    let v = d.div_ceil(16);
    (if v <= 2 { 8 } else { 4 }, v)
}

impl Parsed<'_> {
    /// Whether the packed-head products apply: AVX-512, heads of at most 64 channels, and
    /// something to compute.
    fn packed_heads(&self) -> bool {
        #[cfg(test)]
        if tests::GEMM_HEADS.with(|c| c.get()) {
            return false;
        }
        let (b, nq, nk, _) = self.dims();
        hp::available() && self.d <= 64 && b > 0 && nq > 0 && nk > 0
    }

    /// The probabilities of one head as [`Self::probabilities`] computes them, into `p` (rows
    /// of stride `nkp`), with `k^T` packed in `kt` (rows of `nkp`) and `s` as scratch. Each
    /// tile of query rows is computed up to its width in `widths` (see [`CausalTiles`]); past
    /// it the probabilities are 0, stored as 0 as far as an earlier tile reaches.
    fn packed_probabilities(
        &self,
        bi: usize,
        qh: Head,
        (kt, nkp): (&[f32], usize),
        (s, p): (&mut Vec<f32>, &mut Vec<f32>),
        widths: &mut Vec<usize>,
    ) {
        let nq = self.dims().1;
        s.resize(nq * nkp, 0.0);
        p.resize(nq * nkp, 0.0);
        widths.clear();
        for i in 0..nq.div_ceil(TILE) {
            let rows = i * TILE..((i + 1) * TILE).min(nq);
            let mut w = self.tiles.as_ref().map_or(nkp, |t| t.width(i));
            while !self.tile_probabilities(
                bi,
                qh,
                (kt, nkp),
                (&mut s[..], &mut p[..]),
                rows.clone(),
                w,
            ) {
                // Something past the tile's width is not masked: compute its whole rows.
                w = nkp;
            }
            #[cfg(test)]
            if w < nkp && self.count_narrow {
                tests::NARROW_TILES.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            }
            widths.push(w);
        }
        ct::zero_to_reach(p, nkp, widths);
    }

    /// [`Self::packed_probabilities`] of the query rows `rows` up to lane `w`; false when a row
    /// skips a score whose probability is not exactly 0 (never for `w == nkp`).
    fn tile_probabilities(
        &self,
        bi: usize,
        qh: Head,
        (kt, nkp): (&[f32], usize),
        (s, p): (&mut [f32], &mut [f32]),
        rows: std::ops::Range<usize>,
        w: usize,
    ) -> bool {
        let nk = self.dims().2;
        let valid = w.min(nk);
        // SAFETY: qh is a head of its view (nq rows of d, rows < nq), kt holds d rows of
        // nkp >= w values, s nq rows of nkp.
        unsafe {
            hp::product(
                (rows.len(), w, self.d),
                Scalars::rows(qh.ptr.add(rows.start * qh.rs), qh.rs),
                Rows {
                    ptr: kt.as_ptr(),
                    rs: nkp,
                },
                s.as_mut_ptr().add(rows.start * nkp),
                nkp,
                self.scale,
                hp::WIDE,
            );
        }
        let (s, p) = (
            &mut s[rows.start * nkp..rows.end * nkp],
            &mut p[rows.start * nkp..rows.end * nkp],
        );
        self.mask_rows(bi, s, nkp, rows.start, valid);
        let mut exact = true;
        for ((sr, pr), r) in s
            .chunks_exact_mut(nkp)
            .zip(p.chunks_exact_mut(nkp))
            .zip(rows)
        {
            let max = hp::softmax_row(&mut sr[..w], &mut pr[..w], valid);
            if let (Some(t), true) = (&self.tiles, w < nkp) {
                exact &= t.skips_only_zeros(bi, r, max);
            }
        }
        exact
    }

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
        self.mask_rows(bi, &mut scores, nk, 0, nk);
        crate::util::filled(nq * nk, |p| crate::math::softmax_rows(&scores, p, nk))
    }

    /// `S * keep + bias` on the first `width` scores of rows `r0..` of batch element `bi`
    /// (`scores` starts at row `r0`, rows of `stride` values).
    fn mask_rows(&self, bi: usize, scores: &mut [f32], stride: usize, r0: usize, width: usize) {
        let (_, nq, nk, _) = self.dims();
        for (r, row) in (r0..).zip(scores.chunks_exact_mut(stride)) {
            let row = &mut row[..width];
            if let Some(keep) = self.keep {
                for (x, &kp) in row.iter_mut().zip(&keep[r * nk..r * nk + width]) {
                    *x *= kp;
                }
            }
            if let Some((bias, per_batch)) = self.bias {
                let base = if per_batch { bi * nq * nk } else { 0 } + r * nk;
                for (x, &bv) in row.iter_mut().zip(&bias[base..base + width]) {
                    *x += bv;
                }
            }
        }
    }

    /// The softmax's backward pass in place of `dp` (rows of `stride` values, the first `nk`
    /// used, or each row's width in `widths`, see [`ct::row_width`]), with `p` the
    /// probabilities: `dS = P (dP - rowsum(dP P)) keep * scale`.
    fn softmax_backward(&self, dp: &mut [f32], p: &[f32], stride: usize, widths: &[usize]) {
        let nk = self.dims().2;
        for (r, (dpr, pr)) in dp
            .chunks_exact_mut(stride)
            .zip(p.chunks_exact(stride))
            .enumerate()
        {
            let w = ct::row_width(widths, r, nk);
            let (dpr, pr) = (&mut dpr[..w], &pr[..w]);
            let row: f32 = dpr.iter().zip(pr).map(|(a, b)| a * b).sum();
            match self.keep {
                Some(keep) => {
                    for ((x, &pv), &kp) in dpr.iter_mut().zip(pr).zip(&keep[r * nk..r * nk + w]) {
                        *x = pv * (*x - row) * kp * self.scale;
                    }
                }
                None => {
                    for (x, &pv) in dpr.iter_mut().zip(pr) {
                        *x = pv * (*x - row) * self.scale;
                    }
                }
            }
        }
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
    let mut parsed = Parsed {
        q: qv,
        k: kv,
        v: vv,
        heads,
        d: c / heads,
        scale: scale as f32,
        keep: keep_data,
        bias: bias_data,
        tiles: None,
        #[cfg(test)]
        count_narrow: tests::COUNT_NARROW.with(|c| c.get()),
    };
    if parsed.packed_heads() && !no_tiles() {
        parsed.tiles = keep_data.and_then(|keep| CausalTiles::new(keep, bias_data, (b, nq, nk)));
    }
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

/// [`apply_drop`] on rows of stride `nkp` holding `nk` values each, of which each row's width
/// in `widths` is used (see [`ct::row_width`]).
fn apply_drop_rows(
    p: &mut [f32],
    drop: Option<DropMask<'_>>,
    task: usize,
    (nq, nk, nkp): (usize, usize, usize),
    widths: &[usize],
) {
    if let Some((mask, factor)) = drop {
        let block = &mask[task * nq * nk..(task + 1) * nq * nk];
        for (r, (row, m)) in p
            .chunks_exact_mut(nkp)
            .zip(block.chunks_exact(nk))
            .enumerate()
        {
            let w = ct::row_width(widths, r, nk);
            for (v, &m) in row[..w].iter_mut().zip(m) {
                *v *= m as f32 * factor;
            }
        }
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
        let mut out = crate::util::unwritten(b * nq * c);
        let out_ptr = SyncPtr(out.as_mut_ptr() as *mut f32);
        let packed = p.packed_heads();
        (0..b * p.heads).into_par_iter().for_each(move |task| {
            let (bi, h) = (task / p.heads, task % p.heads);
            let (qh, kh, vh) = (
                p.head(&p.q, bi, h),
                p.head(&p.k, bi, h),
                p.head(&p.v, bi, h),
            );
            if packed {
                SCRATCH.with(|sc| {
                    let sc = &mut *sc.borrow_mut();
                    // SAFETY: kh, vh are heads of their views (nk rows of d); the product
                    // reads p's nq rows of nkp >= nk and vp's nk rows of dp, and writes rows
                    // of batch element bi, columns h*d..(h+1)*d of the output only.
                    unsafe {
                        let nkp = hp::pack_transposed(kh.ptr, kh.rs, (nk, d), &mut sc.kt);
                        let dp = hp::pack_rows(vh.ptr, vh.rs, (nk, d), &mut sc.vp);
                        let (s, pr, w) = (&mut sc.s, &mut sc.p, &mut sc.w);
                        p.packed_probabilities(bi, qh, (&sc.kt, nkp), (s, pr), w);
                        apply_drop_rows(&mut sc.p, drop, task, (nq, nk, nkp), &sc.w);
                        // Each tile of rows sums over the keys it reaches.
                        for (i, &w) in sc.w.iter().enumerate() {
                            let r0 = i * TILE;
                            hp::product(
                                ((nq - r0).min(TILE), d, w.min(nk)),
                                Scalars::rows(sc.p.as_ptr().add(r0 * nkp), nkp),
                                Rows {
                                    ptr: sc.vp.as_ptr(),
                                    rs: dp,
                                },
                                out_ptr.get().add((bi * nq + r0) * c + h * d),
                                c,
                                1.0,
                                head_block(d),
                            );
                        }
                    }
                });
                return;
            }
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
        // SAFETY: the tasks (batch element, head) cover every row and column.
        Tensor::from_vec(
            unsafe { crate::util::assume_written(out) },
            (b, nq, c),
            &dev,
        )
    })
}

/// The backward pass of [`attention_with_dropout`] for the output's gradient `g` `(b, nq, h*d)`:
/// `(dq, dk, dv)` in the packed layouts of `q`, `k`, `v`. Per head, with `P` recomputed, `D`
/// the dropout mask: `dV = (P D)^T G`, `dP = (G V^T) D`, `dS = P (dP - rowsum(dP P)) keep *
/// scale`, `dQ = dS K`, `dK = dS^T Q`.
pub fn attention_backward(
    qkv: (&Tensor, &Tensor, &Tensor),
    g: &Tensor,
    heads: usize,
    scale: f64,
    masks: (Option<&Tensor>, Option<&Tensor>),
    drop: Option<DropMask<'_>>,
) -> Option<Result<[Tensor; 3]>> {
    backward(qkv, g, heads, scale, masks, drop, GradLayout::Separate)
}

/// [`attention_backward`] for a self-attention (`q`, `k`, `v` with as many rows), its three
/// gradients written side by side into one `(b, n, 3 c)` tensor: the gradient of a packed
/// q|k|v projection, without concatenating three.
pub fn attention_backward_packed(
    qkv: (&Tensor, &Tensor, &Tensor),
    g: &Tensor,
    heads: usize,
    scale: f64,
    masks: (Option<&Tensor>, Option<&Tensor>),
    drop: Option<DropMask<'_>>,
) -> Option<Result<Tensor>> {
    if qkv.0.dims().get(1) != qkv.1.dims().get(1) {
        return None;
    }
    backward(qkv, g, heads, scale, masks, drop, GradLayout::Qkv).map(|r| r.map(|[t]| t))
}

/// [`attention_backward`] for a cross-attention whose keys and values are the two halves of one
/// packed `(b, nk, 2 c)` projection: `dq` and that projection's gradient, written side by side
/// into one tensor instead of concatenated from two.
pub fn attention_backward_kv(
    qkv: (&Tensor, &Tensor, &Tensor),
    g: &Tensor,
    heads: usize,
    scale: f64,
    masks: (Option<&Tensor>, Option<&Tensor>),
    drop: Option<DropMask<'_>>,
) -> Option<Result<[Tensor; 2]>> {
    backward(qkv, g, heads, scale, masks, drop, GradLayout::Kv)
}

/// How the backward pass lays out its gradients.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum GradLayout {
    /// `dq`, `dk`, `dv`, each `(b, n, c)`.
    Separate,
    /// One `(b, n, 3 c)`: the gradient of a packed q|k|v projection.
    Qkv,
    /// `dq` `(b, nq, c)` and one `(b, nk, 2 c)`: the gradient of a packed k|v projection.
    Kv,
}

/// The backward pass, its `N` gradients laid out as `layout` says (3, 1 or 2 of them).
fn backward<const N: usize>(
    (q, k, v): (&Tensor, &Tensor, &Tensor),
    g: &Tensor,
    heads: usize,
    scale: f64,
    (keep, bias): (Option<&Tensor>, Option<&Tensor>),
    drop: Option<DropMask<'_>>,
    layout: GradLayout,
) -> Option<Result<[Tensor; N]>> {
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
        // Row strides (dq's, dk's and dv's) and the buffers: three of (b, n, c), one of
        // (b, n, 3 c) with dq, dk, dv side by side, or dq and one (b, nk, 2 c) with dk, dv.
        let (rs, sizes) = match layout {
            GradLayout::Separate => ((c, c), vec![b * nq * c, b * nk * c, b * nk * c]),
            GradLayout::Qkv => ((3 * c, 3 * c), vec![b * nq * 3 * c]),
            GradLayout::Kv => ((c, 2 * c), vec![b * nq * c, b * nk * 2 * c]),
        };
        let mut bufs: Vec<_> = sizes.into_iter().map(crate::util::unwritten).collect();
        let base: Vec<*mut f32> = bufs
            .iter_mut()
            .map(|b| b.as_mut_ptr() as *mut f32)
            .collect();
        // SAFETY: c and 2 c lie within the first row of a buffer of rows of 3 c (2 c).
        let ptrs = unsafe {
            match layout {
                GradLayout::Separate => (SyncPtr(base[0]), SyncPtr(base[1]), SyncPtr(base[2])),
                GradLayout::Qkv => (
                    SyncPtr(base[0]),
                    SyncPtr(base[0].add(c)),
                    SyncPtr(base[0].add(2 * c)),
                ),
                GradLayout::Kv => (SyncPtr(base[0]), SyncPtr(base[1]), SyncPtr(base[1].add(c))),
            }
        };
        let gv = &gv;
        let packed = p.packed_heads();
        (0..b * p.heads).into_par_iter().for_each(move |task| {
            let (bi, h) = (task / p.heads, task % p.heads);
            let (qh, kh, vh) = (
                p.head(&p.q, bi, h),
                p.head(&p.k, bi, h),
                p.head(&p.v, bi, h),
            );
            let gh = p.head(gv, bi, h);
            if packed {
                SCRATCH.with(|sc| {
                    let sc = &mut *sc.borrow_mut();
                    // SAFETY: qh, kh, vh, gh are heads of their views; every packed operand
                    // and score buffer is sized by the packing and packed_probabilities; the
                    // products write rows of batch element bi, columns h*d..(h+1)*d of dq,
                    // dk, dv only.
                    unsafe {
                        packed_head_backward(
                            p,
                            (bi, h, task),
                            [qh, kh, vh, gh],
                            drop,
                            sc,
                            (ptrs, rs),
                        )
                    };
                });
                return;
            }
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
                    ptrs.2.get().add(bi * nk * rs.1 + h * d),
                    rs.1,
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
            p.softmax_backward(&mut dp, &probs, nk, &[]);
            // SAFETY: as above.
            unsafe {
                // dQ (nq x d) = dS (nq x nk) K (nk x d)
                product(
                    (nq, d, nk),
                    ptrs.0.get().add(bi * nq * rs.0 + h * d),
                    rs.0,
                    dp.as_ptr(),
                    (1, nk),
                    kh.ptr,
                    (1, kh.rs),
                    1.0,
                );
                // dK (nk x d) = dS^T (nk x nq) Q (nq x d)
                product(
                    (nk, d, nq),
                    ptrs.1.get().add(bi * nk * rs.1 + h * d),
                    rs.1,
                    dp.as_ptr(),
                    (nk, 1),
                    qh.ptr,
                    (1, qh.rs),
                    1.0,
                );
            }
        });
        let shapes = match layout {
            GradLayout::Separate => vec![(b, nq, c), (b, nk, c), (b, nk, c)],
            GradLayout::Qkv => vec![(b, nq, 3 * c)],
            GradLayout::Kv => vec![(b, nq, c), (b, nk, 2 * c)],
        };
        let grads = bufs
            .into_iter()
            .zip(shapes)
            // SAFETY: the tasks (batch element, head) cover every row and column of each.
            .map(|(buf, shape)| {
                Tensor::from_vec(unsafe { crate::util::assume_written(buf) }, shape, &dev)
            })
            .collect::<Result<Vec<_>>>()?;
        grads.try_into().map_err(|t: Vec<Tensor>| {
            candle_core::Error::Msg(format!(
                "attention backward: {N} gradients expected for {layout:?}, got {}",
                t.len()
            ))
        })
    })
}

/// One head's backward pass on the packed-head products (see [`attention_backward`]).
///
/// # Safety
/// The heads must be heads of `p`'s views and of the gradient's, and `ptrs` the outputs
/// `(b, nq, c)`, `(b, nk, c)`, `(b, nk, c)` with row strides `rs` (dq's, then dk's and dv's).
unsafe fn packed_head_backward(
    p: &Parsed,
    (bi, h, task): (usize, usize, usize),
    [qh, kh, vh, gh]: [Head; 4],
    drop: Option<DropMask<'_>>,
    sc: &mut Scratch,
    (ptrs, rs): ((SyncPtr, SyncPtr, SyncPtr), (usize, usize)),
) {
    let (_, nq, nk, _) = p.dims();
    let d = p.d;
    let block = head_block(d);
    // SAFETY: the caller's contract; the packed buffers hold what the products read.
    unsafe {
        let nkp = hp::pack_transposed(kh.ptr, kh.rs, (nk, d), &mut sc.kt);
        hp::pack_transposed(vh.ptr, vh.rs, (nk, d), &mut sc.vt);
        let dp = hp::pack_rows(kh.ptr, kh.rs, (nk, d), &mut sc.kp);
        hp::pack_rows(qh.ptr, qh.rs, (nq, d), &mut sc.qp);
        hp::pack_rows(gh.ptr, gh.rs, (nq, d), &mut sc.gp);
        let (s, pr, w) = (&mut sc.s, &mut sc.p, &mut sc.w);
        p.packed_probabilities(bi, qh, (&sc.kt, nkp), (s, pr), w);
        let widths = &sc.w;
        let dropped = if drop.is_some() {
            sc.pd.clear();
            sc.pd.extend_from_slice(&sc.p);
            apply_drop_rows(&mut sc.pd, drop, task, (nq, nk, nkp), widths);
            &sc.pd
        } else {
            &sc.p
        };
        // The products over the query rows (dV, dK) per tile of keys, from the first row that
        // reaches it; those over the keys (dP, dQ) per tile of rows, up to its width.
        // out (nk x d) = a^T y for a (nq x nk) in rows of nkp and y (nq x d) in rows of dp, the
        // gradient of k or v: per tile of keys, from the first query row that reaches it.
        let over_queries = |a: &[f32], y: &[f32], out: *mut f32| {
            for j in 0..nk.div_ceil(TILE) {
                let (k0, lo) = (j * TILE, ct::first_row_reaching(widths, j, nq));
                hp::product(
                    ((nk - k0).min(TILE), d, nq - lo),
                    Scalars::transposed(a.as_ptr().add(lo * nkp + k0), nkp),
                    Rows {
                        ptr: y.as_ptr().add(lo * dp),
                        rs: dp,
                    },
                    out.add((bi * nk + k0) * rs.1 + h * d),
                    rs.1,
                    1.0,
                    block,
                );
            }
        };
        let row_tiles = || {
            widths
                .iter()
                .enumerate()
                .map(|(i, &w)| (i * TILE, (nq - i * TILE).min(TILE), w))
        };
        // dV (nk x d) = (P D)^T G
        over_queries(dropped, &sc.gp, ptrs.2.get());
        // dP (nq x nk) = G V^T, into s.
        for (r0, rows, w) in row_tiles() {
            hp::product(
                (rows, w, d),
                Scalars::rows(gh.ptr.add(r0 * gh.rs), gh.rs),
                Rows {
                    ptr: sc.vt.as_ptr(),
                    rs: nkp,
                },
                sc.s.as_mut_ptr().add(r0 * nkp),
                nkp,
                1.0,
                hp::WIDE,
            );
        }
        apply_drop_rows(&mut sc.s, drop, task, (nq, nk, nkp), widths);
        p.softmax_backward(&mut sc.s, &sc.p, nkp, widths);
        ct::zero_to_reach(&mut sc.s, nkp, widths);
        // dQ (nq x d) = dS K
        for (r0, rows, w) in row_tiles() {
            hp::product(
                (rows, d, w.min(nk)),
                Scalars::rows(sc.s.as_ptr().add(r0 * nkp), nkp),
                Rows {
                    ptr: sc.kp.as_ptr(),
                    rs: dp,
                },
                ptrs.0.get().add((bi * nq + r0) * rs.0 + h * d),
                rs.0,
                1.0,
                block,
            );
        }
        // dK (nk x d) = dS^T Q
        over_queries(&sc.s, &sc.qp, ptrs.1.get());
    }
}

fn as_f32_checked(s: &Storage) -> Option<&[f32]> {
    match s {
        Storage::Cpu(CpuStorage::F32(v)) => Some(v),
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use std::cell::Cell;
    use std::sync::atomic::{AtomicUsize, Ordering};

    use candle_core::{Device, Tensor};

    thread_local! {
        /// Set: every head takes the `gemm` crate's products (the path of CPUs without AVX-512).
        pub(super) static GEMM_HEADS: Cell<bool> = const { Cell::new(false) };
        /// Set: the packed-head path computes every row to the last key (no causal tiles).
        pub(super) static NO_TILES: Cell<bool> = const { Cell::new(false) };
        /// Set: this thread's attention calls count their narrow tiles in [`NARROW_TILES`].
        pub(super) static COUNT_NARROW: Cell<bool> = const { Cell::new(false) };
    }

    /// Tiles of query rows computed short of the last key by the calls that count them.
    pub(super) static NARROW_TILES: AtomicUsize = AtomicUsize::new(0);

    fn values(t: &Tensor) -> Vec<f32> {
        t.flatten_all().unwrap().to_vec1().unwrap()
    }

    fn sample(n: usize, seed: usize) -> Vec<f32> {
        (0..n)
            .map(|i| ((i * 7919 + seed * 104_729) % 2003) as f32 / 1001.5 - 1.0)
            .collect()
    }

    /// A cross-attention (fewer queries than keys, as the perceiver's latents over the media):
    /// the packed k|v gradient is dk and dv side by side and dq is the separate one, on both
    /// head paths.
    #[test]
    fn packed_kv_gradient_is_dk_and_dv_side_by_side() {
        let dev = Device::Cpu;
        let (b, nq, nk, heads, d) = (2usize, 5usize, 13usize, 2usize, 24usize);
        let c = heads * d;
        let q = Tensor::from_vec(sample(b * nq * c, 4), (b, nq, c), &dev).unwrap();
        let kv = Tensor::from_vec(sample(b * nk * 2 * c, 5), (b, nk, 2 * c), &dev).unwrap();
        let (k, v) = (kv.narrow(2, 0, c).unwrap(), kv.narrow(2, c, c).unwrap());
        let g = Tensor::from_vec(sample(b * nq * c, 6), (b, nq, c), &dev).unwrap();
        let scale = 1.0 / (d as f64).sqrt();
        for gemm in [false, true] {
            GEMM_HEADS.with(|c| c.set(gemm));
            let none = (None, None);
            let three = super::attention_backward((&q, &k, &v), &g, heads, scale, none, None);
            let two = super::attention_backward_kv((&q, &k, &v), &g, heads, scale, none, None);
            GEMM_HEADS.with(|c| c.set(false));
            let [dq, dk, dv] = three.unwrap().unwrap();
            let [dq2, dkv] = two.unwrap().unwrap();
            assert_eq!(dkv.dims(), &[b, nk, 2 * c]);
            assert_eq!(values(&dq2), values(&dq), "dq (gemm path {gemm})");
            let side_by_side = Tensor::cat(&[&dk, &dv], 2).unwrap();
            assert_eq!(
                values(&dkv),
                values(&side_by_side),
                "dk|dv (gemm path {gemm})"
            );
            assert!(values(&dkv).iter().any(|x| *x != 0.0));
        }
    }

    /// The packed-head products against the general GEMM path, forward and backward, with a
    /// causal keep, a per-batch bias and dropout, on heads of 24 and 64 channels and row counts
    /// that leave remainders in every block; and the packed q|k|v and k|v gradients equal the
    /// gradients side by side.
    #[test]
    fn packed_heads_match_the_gemm_path() {
        let dev = Device::Cpu;
        for &(b, n, heads, d) in &[
            (2usize, 37usize, 3usize, 24usize),
            (1, 21, 2, 64),
            (2, 9, 4, 7),
        ] {
            let c = heads * d;
            let qkv = Tensor::from_vec(sample(b * n * 3 * c, 1), (b, n, 3 * c), &dev).unwrap();
            let (q, k, v) = (
                qkv.narrow(2, 0, c).unwrap(),
                qkv.narrow(2, c, c).unwrap(),
                qkv.narrow(2, 2 * c, c).unwrap(),
            );
            let g = Tensor::from_vec(sample(b * n * c, 2), (b, n, c), &dev).unwrap();
            let keep: Vec<f32> = (0..n * n).map(|i| (i % n <= i / n) as u8 as f32).collect();
            let keep = Tensor::from_vec(keep, (n, n), &dev).unwrap();
            let bias = Tensor::from_vec(sample(b * n * n, 3), (b, 1, n, n), &dev).unwrap();
            let mask: Vec<u8> = (0..b * heads * n * n).map(|i| (i % 7 != 3) as u8).collect();
            let drop = Some((&mask[..], 1.0 / 0.9));
            let scale = 1.0 / (d as f64).sqrt();
            let run = |gemm: bool| {
                GEMM_HEADS.with(|c| c.set(gemm));
                let masks = (Some(&keep), Some(&bias));
                let out = super::attention_with_dropout(&q, &k, &v, heads, scale, masks, drop);
                let grads = super::attention_backward((&q, &k, &v), &g, heads, scale, masks, drop);
                let packed =
                    super::attention_backward_packed((&q, &k, &v), &g, heads, scale, masks, drop);
                let kv = super::attention_backward_kv((&q, &k, &v), &g, heads, scale, masks, drop);
                GEMM_HEADS.with(|c| c.set(false));
                let [dq, dk, dv] = grads.unwrap().unwrap();
                let packed = packed.unwrap().unwrap();
                let side_by_side = Tensor::cat(&[&dq, &dk, &dv], 2).unwrap();
                assert_eq!(values(&packed), values(&side_by_side), "packed gradient");
                let [dq_kv, dkv] = kv.unwrap().unwrap();
                assert_eq!(values(&dq_kv), values(&dq), "dq beside a packed k|v");
                let kv_side_by_side = Tensor::cat(&[&dk, &dv], 2).unwrap();
                assert_eq!(
                    values(&dkv),
                    values(&kv_side_by_side),
                    "packed k|v gradient"
                );
                [out.unwrap().unwrap(), dq, dk, dv]
            };
            let (fast, general) = (run(false), run(true));
            for (name, (a, e)) in ["output", "dq", "dk", "dv"]
                .iter()
                .zip(fast.iter().zip(&general))
            {
                let (a, e) = (values(a), values(e));
                let diff = a
                    .iter()
                    .zip(&e)
                    .map(|(x, y)| (x - y).abs())
                    .fold(0f32, f32::max);
                assert!(diff < 1e-5, "{b} {n} {heads} {d} {name}: {diff}");
                assert!(a.iter().any(|x| *x != 0.0), "{name} is all zero");
            }
        }
    }

    /// GR-1's trunk mask (causal keep, the bias -1e4 past the diagonal and on the query tokens'
    /// keys) with dropout: the causal tiles give the full computation's output and gradients
    /// bit for bit, and do skip tiles; with one score past the diagonal left unmasked, its tile
    /// falls back to the whole row and the results are again the full computation's.
    #[test]
    fn causal_tiles_give_the_full_products_bit_for_bit() {
        if !super::hp::available() {
            eprintln!("no AVX-512: causal tiles not tested");
            return;
        }
        let dev = Device::Cpu;
        for &(b, n, heads, d, leak) in &[
            (2usize, 43usize, 2usize, 32usize, false),
            (1, 70, 3, 24, false),
            (2, 43, 2, 32, true),
        ] {
            let c = heads * d;
            let qkv = Tensor::from_vec(sample(b * n * 3 * c, 8), (b, n, 3 * c), &dev).unwrap();
            let (q, k, v) = (
                qkv.narrow(2, 0, c).unwrap(),
                qkv.narrow(2, c, c).unwrap(),
                qkv.narrow(2, 2 * c, c).unwrap(),
            );
            let g = Tensor::from_vec(sample(b * n * c, 9), (b, n, c), &dev).unwrap();
            let keep: Vec<f32> = (0..n * n).map(|i| (i % n <= i / n) as u8 as f32).collect();
            let mut bias = Vec::with_capacity(b * n * n);
            for bi in 0..b {
                for (i, &kp) in keep.iter().enumerate() {
                    let key_masked = (i % n) % 5 == 4 + bi % 2;
                    bias.push((1.0 - kp) * -1e4 + if key_masked { -1e4 } else { 0.0 });
                }
            }
            if leak {
                bias[3 * n + 30] = -0.5;
            }
            let keep = Tensor::from_vec(keep, (n, n), &dev).unwrap();
            let bias = Tensor::from_vec(bias, (b, 1, n, n), &dev).unwrap();
            let mask: Vec<u8> = (0..b * heads * n * n).map(|i| (i % 9 != 2) as u8).collect();
            let drop = Some((&mask[..], 1.0 / 0.9));
            let scale = 1.0 / (d as f64).sqrt();
            let run = |full: bool| {
                NO_TILES.with(|c| c.set(full));
                COUNT_NARROW.with(|c| c.set(true));
                NARROW_TILES.store(0, Ordering::Relaxed);
                let masks = (Some(&keep), Some(&bias));
                let out = super::attention_with_dropout(&q, &k, &v, heads, scale, masks, drop);
                let no_drop = super::attention(&q, &k, &v, heads, scale, Some(&keep), Some(&bias));
                let grads = super::attention_backward((&q, &k, &v), &g, heads, scale, masks, drop);
                NO_TILES.with(|c| c.set(false));
                COUNT_NARROW.with(|c| c.set(false));
                let [dq, dk, dv] = grads.unwrap().unwrap();
                let narrow = NARROW_TILES.swap(0, Ordering::Relaxed);
                let t = [out.unwrap().unwrap(), no_drop.unwrap().unwrap(), dq, dk, dv];
                (t.map(|t| values(&t)), narrow)
            };
            let ((tiled, narrow), (full, none)) = (run(false), run(true));
            assert_eq!(none, 0);
            assert!(
                narrow > 0,
                "{n}: no tile was computed short of the last key"
            );
            for (name, (a, e)) in ["output", "output without dropout", "dq", "dk", "dv"]
                .iter()
                .zip(tiled.iter().zip(&full))
            {
                assert_eq!(a, e, "{b} {n} {heads} {d} leak {leak}: {name}");
                assert!(a.iter().any(|x| *x != 0.0), "{name} is all zero");
            }
        }
    }
}
