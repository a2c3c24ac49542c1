//! Errors of the composed model: every variant names the file and the field or tensor involved.

use std::path::PathBuf;

/// What can go wrong when configuring, loading or running GR-1.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A file could not be read or written.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// A configuration value is missing or wrong.
    #[error("{file}: field `{field}`: {message}")]
    Config {
        /// The config file (or `"<preset>"`).
        file: String,
        /// The offending field.
        field: String,
        /// What was expected.
        message: String,
    },
    /// A weights file does not fit the model.
    #[error("{file}: {}", describe_weights(.missing, .unexpected, .mismatched))]
    Weights {
        /// The weights file.
        file: String,
        /// Tensors the model needs that the file lacks.
        missing: Vec<String>,
        /// Tensors in the file the model does not know.
        unexpected: Vec<String>,
        /// `name: expected .., found ..` for tensors of the wrong shape or dtype.
        mismatched: Vec<String>,
    },
    /// An input or output tensor is missing or has the wrong shape or dtype.
    #[error("{file}: tensor `{name}`: {message}")]
    Tensor {
        /// The file the tensor came from.
        file: String,
        /// The tensor's name.
        name: String,
        /// What was expected and what was found.
        message: String,
    },
    /// A file is not what its reader expected (truncated safetensors, bad JSON...).
    #[error("{}: {message}", path.display())]
    Format {
        /// The file.
        path: PathBuf,
        /// What is wrong with it.
        message: String,
    },
    /// An error from candle while computing.
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
}

fn list(names: &[String]) -> String {
    const SHOWN: usize = 20;
    let mut s = names
        .iter()
        .take(SHOWN)
        .cloned()
        .collect::<Vec<_>>()
        .join(", ");
    if names.len() > SHOWN {
        s.push_str(&format!(", ... ({} more)", names.len() - SHOWN));
    }
    s
}

fn describe_weights(missing: &[String], unexpected: &[String], mismatched: &[String]) -> String {
    let mut parts = Vec::new();
    if !missing.is_empty() {
        parts.push(format!(
            "{} missing tensor(s): {}",
            missing.len(),
            list(missing)
        ));
    }
    if !unexpected.is_empty() {
        parts.push(format!(
            "{} unexpected tensor(s): {}",
            unexpected.len(),
            list(unexpected)
        ));
    }
    if !mismatched.is_empty() {
        parts.push(format!(
            "{} tensor(s) of the wrong shape or dtype: {}",
            mismatched.len(),
            list(mismatched)
        ));
    }
    parts.join("; ")
}

/// Result alias of this crate.
pub type Result<T> = std::result::Result<T, Error>;
