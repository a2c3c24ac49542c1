//! Errors of the demo pipeline.

use std::path::PathBuf;

/// What can stop the demo.
#[derive(Debug, thiserror::Error)]
pub enum DemoError {
    /// Writing or reading the generated data.
    #[error(transparent)]
    Data(#[from] gr1_data::DataError),
    /// Training.
    #[error(transparent)]
    Train(#[from] gr1_train::TrainError),
    /// The model.
    #[error(transparent)]
    Model(#[from] gr1_model::Error),
    /// Tensors.
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    /// A file of the report.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// Settings that do not fit together.
    #[error("{0}")]
    Config(String),
    /// The served policy failed during evaluation.
    #[error("evaluating `{policy}`: {source}")]
    Eval {
        /// Which policy.
        policy: String,
        /// What happened.
        source: gr1_sim::SimError,
    },
}

/// Result alias.
pub type Result<T> = std::result::Result<T, DemoError>;

pub(crate) fn io(path: &std::path::Path, source: std::io::Error) -> DemoError {
    DemoError::Io {
        path: path.to_path_buf(),
        source,
    }
}
