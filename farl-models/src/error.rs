//! Typed errors of farl-models. Converted to [`farl_core::Error`] at trait boundaries.

use std::path::PathBuf;

/// Everything farl-models can report; each variant names what was wrong.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// A batch or buffer whose size disagrees with the network.
    #[error("dimension mismatch in {what}: expected {expected}, got {got}")]
    Dim {
        /// Which input.
        what: String,
        /// Size the network needs.
        expected: usize,
        /// Size supplied.
        got: usize,
    },
    /// A NaN or infinite value where the network needs finite input.
    #[error("non-finite value in {what} at index {index}")]
    NonFinite {
        /// Which input.
        what: String,
        /// Flat index of the first bad value.
        index: usize,
    },
    /// A configuration that cannot build a network (zero sizes, bad ranges...).
    #[error("invalid model config: {0}")]
    Config(String),
    /// A dataset that cannot feed the requested training (too short episodes, no failures...).
    #[error("dataset unusable for {what}: {reason}")]
    Data {
        /// What was being trained.
        what: String,
        /// Why the data does not fit.
        reason: String,
    },
    /// A checkpoint that is not a farl checkpoint, is truncated or corrupted, or holds another network.
    #[error("checkpoint {}: {reason}", path.display())]
    Checkpoint {
        /// The file.
        path: PathBuf,
        /// What is wrong with it.
        reason: String,
    },
    /// File-system errors, with the path.
    #[error("I/O error on {}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// Underlying error.
        #[source]
        source: std::io::Error,
    },
}

/// Result alias of this crate.
pub type Result<T, E = ModelError> = std::result::Result<T, E>;

impl From<ModelError> for farl_core::Error {
    fn from(e: ModelError) -> Self {
        farl_core::Error::component("farl-models", e)
    }
}

/// Fails with [`ModelError::Dim`] when `got != expected`.
pub(crate) fn check_dim(what: &str, expected: usize, got: usize) -> Result<()> {
    if expected != got {
        return Err(ModelError::Dim {
            what: what.to_string(),
            expected,
            got,
        });
    }
    Ok(())
}

/// Fails with [`ModelError::NonFinite`] at the first NaN/inf value.
pub(crate) fn check_finite(what: &str, values: &[f32]) -> Result<()> {
    match values.iter().position(|v| !v.is_finite()) {
        Some(index) => Err(ModelError::NonFinite {
            what: what.to_string(),
            index,
        }),
        None => Ok(()),
    }
}
