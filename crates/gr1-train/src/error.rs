//! The errors of training: each names the step, the file or the batch it concerns.

/// Errors of training.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// The loss is not finite: training stops, the last checkpoint is kept.
    #[error("non-finite loss {loss} at step {step} (batch from {origins}); the last good checkpoint is kept")]
    NonFinite {
        /// The step.
        step: u64,
        /// The loss value.
        loss: f64,
        /// Where the batch's samples came from.
        origins: String,
    },
    /// A model or tensor error.
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    /// A weights or config problem.
    #[error(transparent)]
    Model(#[from] gr1_model::Error),
    /// A data problem.
    #[error(transparent)]
    Data(#[from] gr1_data::DataError),
    /// A tokenizer problem.
    #[error(transparent)]
    Tokenizer(#[from] gr1_encoders::TokenizerError),
    /// A checkpoint cannot be read or written.
    #[error("{0}")]
    Checkpoint(String),
    /// A stage's settings or inputs do not fit.
    #[error("{0}")]
    Config(String),
    /// The ranks of a data-parallel run disagree, or one of them stopped.
    #[error("data-parallel run: {0}")]
    Distributed(String),
}

/// Result alias.
pub type Result<T> = std::result::Result<T, TrainError>;
