//! The one error type of the simulator crate: every variant names the input
//! that was wrong, what was expected, and where relevant what to run.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error("unknown suite '{name}': expected one of {known}")]
    UnknownSuite { name: String, known: String },

    #[error("suite {suite} has no task {index}: task indices run from 0 to {}", count - 1)]
    UnknownTask {
        suite: &'static str,
        index: usize,
        count: usize,
    },

    #[error("{suite}: {what} has length {got}, expected {expected}")]
    WrongLength {
        suite: &'static str,
        what: &'static str,
        expected: usize,
        got: usize,
    },

    #[error(
        "{suite}: {what}[{index}] is {value}, expected a finite number (all values: {values:?})"
    )]
    NonFinite {
        suite: &'static str,
        what: &'static str,
        index: usize,
        value: f64,
        values: Vec<f64>,
    },

    #[error("model file {} is missing: run scripts/setup.sh to fetch the MuJoCo models", path.display())]
    MissingModel { path: PathBuf },

    #[error("MuJoCo could not load {}: {message}", path.display())]
    ModelLoad { path: PathBuf, message: String },

    #[error(
        "{suite}: step called after the episode ended (terminated or truncated): call reset first"
    )]
    EpisodeOver { suite: &'static str },

    #[error(
        "batch of {envs} environments: {what} has length {got}, expected {expected} ({envs} × {per_env})"
    )]
    BatchSize {
        what: &'static str,
        envs: usize,
        per_env: usize,
        expected: usize,
        got: usize,
    },

    #[error("environment {env} of the batch: {source}")]
    InBatch { env: usize, source: Box<SimError> },

    #[error(
        "policy {policy} cannot run suite {suite}: it runs only on {runs_on}; use a random policy for the other suites"
    )]
    PolicyNotForSuite {
        policy: &'static str,
        suite: &'static str,
        runs_on: &'static str,
    },

    #[error("batch has no environments: give at least one task")]
    EmptyBatch,
}
