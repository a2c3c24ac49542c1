//! Fused multi-head attention for f32 CPU tensors, on the packed `(b, n, heads * d)` layout the
//! projections produce (no head transposes, no intermediate `(b, h, n, n)` tensors).
//!
//! One task per (batch, head), run in parallel: gather that head's q, k, v rows, `S = q k^T *
//! scale` with a single-threaded GEMM (the `gemm` crate candle itself uses), the mask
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

    /// Row `r` of batch `b`, channels `[c0, c0 + len)`.
    fn row(&self, b: usize, r: usize, c0: usize, len: usize) -> &[f32] {
        let start = self.offset + b * self.batch_stride + r * self.row_stride + c0;
        &self.data[start..start + len]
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
    let (bias_data, bias_per_batch): (Option<&[f32]>, bool) = match bias_data {
        Some(Some(d)) if d.len() >= b * nq * nk => (Some(d), true),
        Some(Some(d)) if d.len() >= nq * nk => (Some(d), false),
        Some(_) => return None,
        None => (None, false),
    };
    let d = c / heads;
    let mut out = vec![0f32; b * nq * c];
    let out_ptr = SyncPtr(out.as_mut_ptr());
    (0..b * heads).into_par_iter().for_each(move |task| {
        let (bi, h) = (task / heads, task % heads);
        let gather = |view: &View, n: usize| -> Vec<f32> {
            let mut m = Vec::with_capacity(n * d);
            for r in 0..n {
                m.extend_from_slice(view.row(bi, r, h * d, d));
            }
            m
        };
        let (qh, kh, vh) = (gather(&qv, nq), gather(&kv, nk), gather(&vv, nk));
        let mut scores = vec![0f32; nq * nk];
        // SAFETY: all pointers address buffers of the stated sizes and strides.
        unsafe {
            gemm::gemm(
                nq,
                nk,
                d,
                scores.as_mut_ptr(),
                1,
                nk as isize,
                false,
                qh.as_ptr(),
                1,
                d as isize,
                kh.as_ptr(),
                d as isize,
                1,
                0.0,
                scale as f32,
                false,
                false,
                false,
                gemm::Parallelism::None,
            );
        }
        if let Some(keep) = keep_data {
            for (s, &kp) in scores.iter_mut().zip(keep) {
                *s *= kp;
            }
        }
        if let Some(bias) = bias_data {
            let base = if bias_per_batch { bi * nq * nk } else { 0 };
            for (s, &bv) in scores.iter_mut().zip(&bias[base..base + nq * nk]) {
                *s += bv;
            }
        }
        let probs = super::filled(nq * nk, |p| super::math::softmax_rows(&scores, p, nk));
        // SAFETY: task (bi, h) writes rows bi*nq.. and columns h*d..(h+1)*d only.
        unsafe {
            gemm::gemm(
                nq,
                d,
                nk,
                out_ptr.get().add(bi * nq * c + h * d),
                1,
                c as isize,
                false,
                probs.as_ptr(),
                1,
                nk as isize,
                vh.as_ptr(),
                1,
                d as isize,
                0.0,
                1.0,
                false,
                false,
                false,
                gemm::Parallelism::None,
            );
        }
    });
    Some(Tensor::from_vec(out, (b, nq, c), q.device()))
}

fn as_f32_checked(s: &Storage) -> Option<&[f32]> {
    match s {
        Storage::Cpu(CpuStorage::F32(v)) => Some(v),
        _ => None,
    }
}
