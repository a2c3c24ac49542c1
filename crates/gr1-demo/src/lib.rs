//! # gr1-demo
//!
//! `gr1 demo` as a library: the whole of GR-1 on a CPU with nothing to download. It generates
//! [`gr1_sim`] data in the real formats (CALVIN folders, MCAP logs, an Ego4D-style clip folder),
//! pre-trains a small GR-1 on language-conditioned video prediction, fine-tunes it on the robot
//! data, evaluates it with CALVIN's long-horizon protocol through the policy server, and writes
//! a report (`report.json`, `report.md`, rollout strips, predicted frames, the checkpoint).
//!
//! ```
//! use gr1_demo::{config::DemoConfig, generate::generate, Quiet};
//!
//! let dir = tempfile::tempdir().unwrap();
//! let cfg = DemoConfig { episodes: 2, val_episodes: 1, videos: 3, ..DemoConfig::quick() };
//! let data = generate(&cfg, dir.path(), &mut Quiet).unwrap();
//! assert!(data.train_segments >= 2);
//! // What was written reads back through gr1-data, like a user's CALVIN download.
//! let split = gr1_data::calvin::CalvinSplit::open(&data.calvin_training).unwrap();
//! assert_eq!(split.segments.len(), data.train_segments);
//! ```
//!
//! The full pipeline is [`pipeline::run_demo`].

pub mod config;
pub mod error;
pub mod eval;
pub mod generate;
pub mod pipeline;
pub mod report;
pub mod stats;
pub mod study;

pub use error::{DemoError, Result};

/// Where the demo reports progress (the `gr1` binary draws bars; tests stay quiet).
pub trait Ui {
    /// A stage with `total` units of work starts.
    fn stage(&mut self, name: &str, total: u64);
    /// `done` units of the current stage are done.
    fn progress(&mut self, done: u64, message: &str);
    /// A line worth showing.
    fn note(&mut self, text: &str);
}

/// A [`Ui`] that shows nothing.
#[derive(Debug, Default, Clone, Copy)]
pub struct Quiet;

impl Ui for Quiet {
    fn stage(&mut self, _: &str, _: u64) {}
    fn progress(&mut self, _: u64, _: &str) {}
    fn note(&mut self, _: &str) {}
}
