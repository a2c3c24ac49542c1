//! Allocator settings: the `gr1` binary's mimalloc option (feature `mimalloc`), and
//! [`Capped`], the system allocator with a cap on live bytes that the fuzz harness runs under.
//!
//! candle allocates a fresh buffer for every tensor op, and glibc serves the large ones with
//! mmap/munmap, so a training step spent a fifth of its time in page faults and TLB
//! shootdowns (perf). The `gr1` binary allocates with mimalloc and tells it, here, to keep the
//! pages it frees (docs/PERFORMANCE.md).

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering::Relaxed};

/// The system allocator with a cap: an allocation that would take the bytes live in the
/// process over the cap fails, as an out-of-memory would (Rust's handler prints "memory
/// allocation of N bytes failed" and aborts; `try_reserve` sees an error). Install it with
/// `#[global_allocator] static A: Capped = Capped::new();` and set the cap with
/// [`Capped::set_cap`]. The counters cost two relaxed atomic operations per call.
#[derive(Debug)]
pub struct Capped {
    cap: AtomicUsize,
    live: AtomicUsize,
    peak: AtomicUsize,
}

impl Capped {
    /// No cap yet (`usize::MAX`).
    pub const fn new() -> Self {
        Self {
            cap: AtomicUsize::new(usize::MAX),
            live: AtomicUsize::new(0),
            peak: AtomicUsize::new(0),
        }
    }

    /// Sets the most bytes that may be live at once.
    pub fn set_cap(&self, bytes: usize) {
        self.cap.store(bytes, Relaxed);
    }

    /// Bytes live now.
    pub fn live(&self) -> usize {
        self.live.load(Relaxed)
    }

    /// The most bytes live at once since the last [`Capped::reset_peak`].
    pub fn peak(&self) -> usize {
        self.peak.load(Relaxed)
    }

    /// Starts the peak again from the bytes live now.
    pub fn reset_peak(&self) {
        self.peak.store(self.live(), Relaxed);
    }

    /// Books `more` bytes, or refuses them (booking nothing) when they would pass the cap.
    fn book(&self, more: usize) -> bool {
        let before = self.live.fetch_add(more, Relaxed);
        let after = before.saturating_add(more);
        if after > self.cap.load(Relaxed) {
            self.live.fetch_sub(more, Relaxed);
            return false;
        }
        self.peak.fetch_max(after, Relaxed);
        true
    }
}

impl Default for Capped {
    fn default() -> Self {
        Self::new()
    }
}

// SAFETY: every call is passed to `System` with the caller's layout unchanged; the counters
// only decide whether to call it, and a refused call returns null, which the GlobalAlloc
// contract allows for any allocation.
unsafe impl GlobalAlloc for Capped {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if !self.book(layout.size()) {
            return std::ptr::null_mut();
        }
        // SAFETY: the caller's layout has a non-zero size (GlobalAlloc contract).
        let p = unsafe { System.alloc(layout) };
        if p.is_null() {
            self.live.fetch_sub(layout.size(), Relaxed);
        }
        p
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        if !self.book(layout.size()) {
            return std::ptr::null_mut();
        }
        // SAFETY: as for `alloc`.
        let p = unsafe { System.alloc_zeroed(layout) };
        if p.is_null() {
            self.live.fetch_sub(layout.size(), Relaxed);
        }
        p
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: `ptr` was allocated by `System` with `layout` (through this allocator).
        unsafe { System.dealloc(ptr, layout) };
        self.live.fetch_sub(layout.size(), Relaxed);
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        let old = layout.size();
        if new_size > old && !self.book(new_size - old) {
            return std::ptr::null_mut();
        }
        // SAFETY: `ptr` came from `System` with `layout`; `new_size` is valid per the caller.
        let p = unsafe { System.realloc(ptr, layout, new_size) };
        match (p.is_null(), new_size > old) {
            (true, true) => {
                self.live.fetch_sub(new_size - old, Relaxed);
            }
            (false, false) => {
                self.live.fetch_sub(old - new_size, Relaxed);
            }
            _ => {}
        }
        p
    }
}

/// mimalloc's `mi_option_purge_delay` (its `mimalloc.h`, v3 enum order; the -sys crate does not
/// name it).
#[cfg(feature = "mimalloc")]
const MI_OPTION_PURGE_DELAY: libmimalloc_sys::mi_option_t = 15;

/// Tells mimalloc never to return freed pages to the OS (`mi_option_purge_delay = -1`), so the
/// next op of the same size reuses them without faulting, unless `MIMALLOC_PURGE_DELAY` is set.
/// The cost is resident memory. Call it first thing in `main`, before other threads start.
#[cfg(feature = "mimalloc")]
pub fn keep_freed_memory() {
    if std::env::var_os("MIMALLOC_PURGE_DELAY").is_none() {
        // SAFETY: sets a process-wide option of the allocator, one aligned machine word that
        // mimalloc reads when it decides to purge; a thread allocating meanwhile sees the old
        // value or the new one.
        unsafe { libmimalloc_sys::mi_option_set(MI_OPTION_PURGE_DELAY, -1) };
    }
}

#[cfg(feature = "mimalloc")]
/// mimalloc's purge delay now, in milliseconds (-1: never purge).
pub fn purge_delay() -> i64 {
    // SAFETY: reads a process-wide option.
    unsafe { libmimalloc_sys::mi_option_get(MI_OPTION_PURGE_DELAY) as i64 }
}

#[cfg(test)]
mod capped_tests {
    use super::*;

    #[test]
    fn refuses_what_would_pass_the_cap_and_counts_what_it_frees() {
        let a = Capped::new();
        a.set_cap(1 << 20);
        let small = Layout::from_size_align(1000, 8).unwrap();
        let big = Layout::from_size_align(2 << 20, 8).unwrap();
        // SAFETY: layouts of non-zero size; each pointer is freed once with its layout.
        unsafe {
            let p = a.alloc(small);
            assert!(!p.is_null());
            assert_eq!(a.live(), 1000);
            assert!(a.alloc(big).is_null(), "over the cap");
            assert_eq!(a.live(), 1000, "a refused call books nothing");
            let q = a.realloc(p, small, 4000);
            assert!(!q.is_null());
            assert_eq!((a.live(), a.peak()), (4000, 4000));
            assert!(a
                .realloc(q, Layout::from_size_align(4000, 8).unwrap(), 2 << 20)
                .is_null());
            a.dealloc(q, Layout::from_size_align(4000, 8).unwrap());
        }
        assert_eq!(a.live(), 0);
    }
}

#[cfg(all(test, feature = "mimalloc"))]
mod tests {
    #[test]
    fn option_15_is_mimallocs_purge_delay() {
        // mimalloc v3 (options.c) starts `mi_option_purge_delay` at 1000 ms, and the neighbours
        // differ (14: a deprecated delay of 1, 16: `use_numa_nodes` 0), so a shifted enum shows.
        // SAFETY: reads process-wide options.
        let (before, after) = unsafe {
            (
                libmimalloc_sys::mi_option_get(14),
                libmimalloc_sys::mi_option_get(16),
            )
        };
        assert_eq!(
            super::purge_delay(),
            1000,
            "options 14, 16: {before} {after}"
        );
        super::keep_freed_memory();
        assert_eq!(super::purge_delay(), -1);
    }
}
