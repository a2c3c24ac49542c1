//! # gr1-train
//!
//! Training GR-1 the way the paper describes (sections 3.3 and A.1; the official release has no
//! training code): video generative pre-training on clips ([`Stage::Pretrain`]) and fine-tuning
//! on robot data ([`Stage::Finetune`]), with the losses of [`losses`], AdamW with decay groups
//! and gradient clipping ([`optim`]), warm-up + cosine schedule ([`schedule`]), gradient
//! accumulation, reproducible dropout, atomic, resumable checkpoints ([`checkpoint`]), input
//! standardisation folded into the layers of a fresh model ([`standardise`]), instruction
//! re-phrasing for a text tower that does not carry over to new phrasings ([`language`]), a
//! cache of the frozen encoders' outputs so that training runs the trunk only
//! ([`feature_cache`]), and data parallelism over ranks that sum their gradients through a
//! [`dist::Collective`].
//!
//! ```
//! use gr1_encoders::ClipTokenizer;
//! use gr1_model::Gr1Config;
//! use gr1_train::{TrainConfig, Trainer};
//!
//! # fn main() -> Result<(), gr1_train::TrainError> {
//! let trainer = Trainer::fresh(&Gr1Config::tiny(), TrainConfig::finetune(), ClipTokenizer::embedded())?;
//! assert_eq!(trainer.layout().tokens_per_step(), 43);
//! # Ok(())
//! # }
//! ```

pub mod bench;
pub mod checkpoint;
pub mod config;
pub mod dist;
pub mod encoder_pretraining;
pub mod error;
pub mod feature_cache;
pub mod images;
pub mod language;
pub mod losses;
pub mod optim;
pub mod run;
pub mod schedule;
pub mod sources;
pub mod standardise;
pub mod trainer;

pub use config::{LossWeights, Stage, TextEncoderInit, TrainConfig};
pub use error::{Result, TrainError};
pub use losses::LossParts;
pub use trainer::{StepReport, TrainState, Trainer};
