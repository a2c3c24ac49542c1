//! # gr1-data
//!
//! The data GR-1 is trained on, turned into typed samples and batches:
//!
//! * CALVIN split folders ([`calvin::CalvinSplit`]): `episode_%07d.npz` frames (compressed or
//!   plain), `ep_start_end_ids.npy`, `lang_annotations/auto_lang_ann.npy` (a pickle, read with
//!   serde-pickle), windows over the language-annotated segments only ([`window`]);
//! * Ego4D-style clips ([`ego4d`]): a JSON-lines manifest with narrations and pre-extracted
//!   frames 1/3 s apart, built from Ego4D's `narration.json` with ffmpeg;
//! * MCAP robot logs ([`mcap_log`]): a documented JSON/Foxglove schema, a converter from CALVIN
//!   and a reader;
//! * LeRobot datasets ([`lerobot`]), v3.0 and v2.1, video (AV1, H.264, HEVC through ffmpeg) or
//!   parquet-image cameras, with a [`lerobot::Mapping`] from their features to GR-1's inputs.
//!
//! The robot sources implement [`source::FrameSource`].
//!
//! Frames are pre-processed exactly as the official evaluation does (PyTorch's float bicubic to
//! 224, ImageNet mean/std), with optional random-shift augmentation ([`augment`]), and batched
//! in the background ([`loader`]).
//!
//! ```no_run
//! use gr1_data::calvin::CalvinSplit;
//! use gr1_data::window::{load_window, windows, WindowConfig};
//!
//! # fn main() -> Result<(), gr1_data::DataError> {
//! let split = CalvinSplit::open(std::path::Path::new("task_ABC_D/training"))?;
//! let cfg = WindowConfig::calvin();
//! let all: Vec<usize> = (0..split.segments.len()).collect();
//! let w = windows(&split, &all, &cfg);
//! let sample = load_window(&split, w[0], &cfg, 0)?;
//! assert_eq!(sample.attention_mask.len(), 10);
//! # Ok(())
//! # }
//! ```

pub mod augment;
pub mod calvin;
pub mod calvin_writer;
pub mod ego4d;
pub mod error;
pub mod image_file;
pub mod inspect;
pub mod lang_ann;
pub mod lerobot;
pub mod loader;
pub mod mcap_check;
pub mod mcap_log;
pub mod npy;
pub mod rng;
pub mod sample;
pub mod sheet;
pub mod source;
pub mod split;
pub mod window;

pub use error::{DataError, Result};
pub use sample::{Batch, RobotData, Sample};
