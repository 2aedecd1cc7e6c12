//! The errors of the model crate: each names the file or setting and what to do.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error(transparent)]
    Data(#[from] pd_data::DataError),
    #[error("tensor computation failed: {0}")]
    Candle(Box<candle_core::Error>),
    #[error("unknown scale '{name}': expected smoke, cpu or paper")]
    UnknownScale { name: String },
    #[error("unknown guidance '{name}': expected dm, dt, sum or projected")]
    UnknownGuidance { name: String },
    #[error("checkpoint {}: {reason}", path.display())]
    Checkpoint { path: PathBuf, reason: String },
    #[error("{what}: {found} values, expected {expected}")]
    Width {
        what: &'static str,
        found: usize,
        expected: usize,
    },
    #[error("prompt: {reason}")]
    Prompt { reason: String },
    #[error("could not write {}: {source}", path.display())]
    Write {
        path: PathBuf,
        source: std::io::Error,
    },
}

impl From<candle_core::Error> for ModelError {
    fn from(e: candle_core::Error) -> ModelError {
        ModelError::Candle(Box::new(e))
    }
}
