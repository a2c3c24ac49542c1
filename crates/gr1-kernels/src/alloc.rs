//! The allocator setting of the `gr1` binary (feature `mimalloc`).
//!
//! candle allocates a fresh buffer for every tensor op, and glibc serves the large ones with
//! mmap/munmap, so a training step spent a fifth of its time in page faults and TLB
//! shootdowns (perf). The `gr1` binary allocates with mimalloc and tells it, here, to keep the
//! pages it frees (docs/PERFORMANCE.md).

/// mimalloc's `mi_option_purge_delay` (its `mimalloc.h`, v3 enum order; the -sys crate does not
/// name it).
const MI_OPTION_PURGE_DELAY: libmimalloc_sys::mi_option_t = 15;

/// Tells mimalloc never to return freed pages to the OS (`mi_option_purge_delay = -1`), so the
/// next op of the same size reuses them without faulting, unless `MIMALLOC_PURGE_DELAY` is set.
/// The cost is resident memory. Call it first thing in `main`, before other threads start.
pub fn keep_freed_memory() {
    if std::env::var_os("MIMALLOC_PURGE_DELAY").is_none() {
        // SAFETY: sets a process-wide option of the allocator, one aligned machine word that
        // mimalloc reads when it decides to purge; a thread allocating meanwhile sees the old
        // value or the new one.
        unsafe { libmimalloc_sys::mi_option_set(MI_OPTION_PURGE_DELAY, -1) };
    }
}

/// mimalloc's purge delay now, in milliseconds (-1: never purge).
pub fn purge_delay() -> i64 {
    // SAFETY: reads a process-wide option.
    unsafe { libmimalloc_sys::mi_option_get(MI_OPTION_PURGE_DELAY) as i64 }
}

#[cfg(test)]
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
