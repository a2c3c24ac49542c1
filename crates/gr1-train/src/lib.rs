//! # gr1-train
//!
//! Video generative pre-training and robot fine-tuning of GR-1: loops, optimiser, schedules,
//! checkpoints. Filled by the training issue; nothing here yet.
