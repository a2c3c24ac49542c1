//! Buffers, views and hand-over helpers that the kernels share.

use std::mem::MaybeUninit;

use candle_core::{CpuStorage, Layout, Result, Shape, Tensor};

/// `f` on the values of `t` where it is a contiguous f32 CPU tensor, borrowed without a copy;
/// None for any other tensor (so that a caller falls back to candle's ops).
pub fn with_f32_values<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> R) -> Option<R> {
    let (storage, layout) = t.storage_and_layout();
    let (a, b) = layout.contiguous_offsets()?;
    match &*storage {
        candle_core::Storage::Cpu(CpuStorage::F32(v)) => Some(f(&v[a..b])),
        _ => None,
    }
}

/// Work below this many elements runs on the calling thread.
pub(crate) const PAR_MIN: usize = 1 << 15;

pub(crate) fn contiguous_f32<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    let data = match s {
        CpuStorage::F32(v) => v.as_slice(),
        _ => candle_core::bail!("{what}: f32 only"),
    };
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&data[a..b]),
        None => candle_core::bail!("{what}: contiguous input only"),
    }
}

/// A result that an op computed on detached inputs before it was applied, so that the op's
/// `cpu_fwd` only hands it over, once. Values computed straight into a vector are handed over
/// as they are; a tensor's storage is shared, so it is copied (on the calling thread: keep
/// those small).
pub(crate) struct Pending(std::sync::Mutex<Option<PendingResult>>);

enum PendingResult {
    Values(Vec<f32>, Shape),
    Tensor(Tensor),
}

impl Pending {
    /// Nothing yet.
    pub(crate) fn none() -> Self {
        Self(std::sync::Mutex::new(None))
    }

    /// `values` of `shape`, handed over without a copy.
    pub(crate) fn values(values: Vec<f32>, shape: impl Into<Shape>) -> Self {
        Self(std::sync::Mutex::new(Some(PendingResult::Values(
            values,
            shape.into(),
        ))))
    }

    /// A tensor, copied when handed over.
    pub(crate) fn tensor(t: Tensor) -> Self {
        Self(std::sync::Mutex::new(Some(PendingResult::Tensor(t))))
    }

    /// The result as the storage of the op's output, taken once (`what` names the op).
    pub(crate) fn take(&self, what: &str) -> Result<(CpuStorage, Shape)> {
        let out = self.0.lock().expect("unpoisoned").take();
        match out {
            None => candle_core::bail!("{what}: applied twice"),
            Some(PendingResult::Values(v, shape)) => {
                if v.len() != shape.elem_count() {
                    candle_core::bail!("{what}: {} values for {shape:?}", v.len())
                }
                Ok((CpuStorage::F32(v), shape))
            }
            Some(PendingResult::Tensor(out)) => {
                let out = out.contiguous()?;
                let (storage, layout) = out.storage_and_layout();
                match &*storage {
                    candle_core::Storage::Cpu(s) if layout.start_offset() == 0 => {
                        Ok((s.clone(), layout.shape().clone()))
                    }
                    _ => candle_core::bail!("{what}: expected a contiguous CPU result"),
                }
            }
        }
    }

    /// The result as a tensor on `dev`, taken once.
    pub(crate) fn take_tensor(&self, what: &str, dev: &candle_core::Device) -> Result<Tensor> {
        match self.0.lock().expect("unpoisoned").take() {
            None => candle_core::bail!("{what}: taken twice"),
            Some(PendingResult::Values(v, shape)) => Tensor::from_vec(v, shape, dev),
            Some(PendingResult::Tensor(t)) => Ok(t),
        }
    }
}

/// An output pointer that parallel tasks share, each writing a disjoint part of the buffer
/// behind it (the tasks' own contract).
#[derive(Clone, Copy)]
pub(crate) struct SyncPtr(pub(crate) *mut f32);
// SAFETY: each task writes a disjoint part of the buffer (the users' contract).
unsafe impl Send for SyncPtr {}
unsafe impl Sync for SyncPtr {}

impl SyncPtr {
    /// The pointer (a method, so closures capture the whole `Sync` wrapper).
    pub(crate) fn get(self) -> *mut f32 {
        self.0
    }

    /// The pointer `offset` values on; the caller stays within the buffer.
    pub(crate) fn at(self, offset: usize) -> *mut f32 {
        self.0.wrapping_add(offset)
    }
}

/// Runs `fill(out)` on a fresh vector of `n` f32 that `fill` must write entirely, without
/// zeroing it first (the zero fill costs as much as a cheap element-wise kernel itself).
pub(crate) fn filled(n: usize, fill: impl FnOnce(&mut [MaybeUninit<f32>])) -> Vec<f32> {
    let mut v = unwritten(n);
    fill(&mut v);
    // SAFETY: `fill` wrote every element (the contract of every caller).
    unsafe { assume_written(v) }
}

/// A vector of `n` f32 not yet written (for outputs that parallel tasks write through
/// pointers; [`assume_written`] turns it into values).
pub(crate) fn unwritten(n: usize) -> Vec<MaybeUninit<f32>> {
    let mut v: Vec<MaybeUninit<f32>> = Vec::with_capacity(n);
    // SAFETY: MaybeUninit needs no initialisation.
    unsafe { v.set_len(n) };
    v
}

/// The values of a vector from [`unwritten`].
///
/// # Safety
/// Every element must have been written.
pub(crate) unsafe fn assume_written(v: Vec<MaybeUninit<f32>>) -> Vec<f32> {
    let mut v = std::mem::ManuallyDrop::new(v);
    // SAFETY: every element is initialised (the caller's contract), and MaybeUninit<f32> has
    // the layout of f32.
    unsafe { Vec::from_raw_parts(v.as_mut_ptr() as *mut f32, v.len(), v.capacity()) }
}
