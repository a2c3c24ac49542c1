//! Errors of the data readers: each names the file and the field.

use std::path::{Path, PathBuf};

/// A data problem.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    /// A file could not be read.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// A file or one of its fields is not what the format says.
    #[error("{}: `{field}`: {message}", path.display())]
    Field {
        /// The file.
        path: PathBuf,
        /// The field (npz key, JSON field, MCAP topic...), or `<file>`.
        field: String,
        /// What was expected and found.
        message: String,
    },
    /// The background loader failed (a panic while loading a batch) or stopped early.
    #[error("the data loader failed at batch {batch} of epoch {epoch}: {message}")]
    Loader {
        /// The epoch.
        epoch: u64,
        /// The batch within the epoch.
        batch: usize,
        /// What happened.
        message: String,
    },
    /// A dataset-level problem (no annotated windows, a bad split...).
    #[error("{}: {message}", path.display())]
    Dataset {
        /// The dataset folder.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
}

impl DataError {
    /// A field error.
    pub fn field(path: &Path, field: impl Into<String>, message: impl Into<String>) -> Self {
        Self::Field {
            path: path.to_path_buf(),
            field: field.into(),
            message: message.into(),
        }
    }

    /// An I/O error.
    pub fn io(path: &Path, source: std::io::Error) -> Self {
        Self::Io {
            path: path.to_path_buf(),
            source,
        }
    }
}

/// Result alias.
pub type Result<T> = std::result::Result<T, DataError>;
