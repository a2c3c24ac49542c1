//! # gr1-fuzz
//!
//! Fuzzing on stable Rust for every reader of untrusted bytes in gr1: `.npy` and `.npz`
//! arrays, the CALVIN split folder, the pickled language annotations, PyTorch `.pt`
//! checkpoints, safetensors weights and inputs, MCAP robot logs, the clip manifest and
//! narrations, and the openpi wire format. cargo-fuzz needs a nightly toolchain; this harness
//! needs none.
//!
//! Each [`targets::Target`] is seeded from the committed fixtures and mutates them with
//! byte havoc and with mutations that know the format ([`mutate`]). The `gr1-fuzz` binary
//! runs each target in a child process under a cap on live memory (the
//! [`gr1_kernels::alloc::Capped`] allocator) and a watchdog on each execution's time; a
//! panic, an abort, an allocation over the cap, a stack overflow or a time over the cap is a
//! failure, and its input is saved (see [`engine`]). Inputs that ever failed live in
//! `crates/gr1-fuzz/regressions/<target>/` and are replayed by the crate's tests, as is a
//! bounded run of every target.
//!
//! ```
//! use gr1_fuzz::{rng::Rng, targets};
//!
//! let mut t = targets::by_name("npy").unwrap();
//! let work = tempfile::tempdir().unwrap();
//! t.setup(work.path()).unwrap();
//! // A fixture array reads; a mutated one reads or is refused, never panics.
//! t.run(&t.seeds()[0]).unwrap();
//! let input = t.mutate(&mut Rng::new(7));
//! let _ = t.run(&input);
//! ```
//!
//! Run it longer, or on one target: `cargo run --release -p gr1-fuzz -- run npy --seconds 600`
//! (docs/FUZZING.md).

pub mod engine;
pub mod mutate;
pub mod rng;
pub mod targets;
