//! The one error type of the experts crate: the simulator's errors, and
//! those of the experts' files and settings, each naming the input that was
//! wrong and what to run.

use std::path::PathBuf;

use pd_sim::SimError;

#[derive(Debug, thiserror::Error)]
pub enum ExpertError {
    #[error(transparent)]
    Sim(#[from] SimError),

    #[error("unknown dataset quality '{name}': expected expert, medium, random or replay")]
    UnknownQuality { name: String },

    #[error("invalid {what}: {value}; expected {expected}")]
    InvalidSetting {
        what: &'static str,
        value: String,
        expected: &'static str,
    },

    #[error("the expert policy of {suite}, {}, is missing: train and install it with `pd expert train --suite {suite} --install` (resumable; see docs/datasets.md, \"The SAC experts\")", path.display())]
    MissingExpert { path: PathBuf, suite: &'static str },

    #[error("{} holds no policy snapshots (policy-<step>.safetensors): train the expert with `pd expert train --suite <suite> --install`, which keeps them", path.display())]
    MissingHistory { path: PathBuf },

    #[error("{} is not a usable SAC file: {reason}", path.display())]
    BadCheckpoint { path: PathBuf, reason: String },

    #[error("could not write {}: {source}", path.display())]
    Write {
        path: PathBuf,
        source: std::io::Error,
    },

    #[error("tensor computation failed: {reason}")]
    Candle { reason: String },
}
