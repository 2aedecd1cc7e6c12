//! The errors of the `pd` commands: each names the input and what to do.

use std::path::PathBuf;

use pd_data::DataError;
use pd_experts::ExpertError;
use pd_sim::SimError;

#[derive(Debug, thiserror::Error)]
pub enum CliError {
    #[error(transparent)]
    Sim(#[from] SimError),
    #[error(transparent)]
    Expert(#[from] ExpertError),
    #[error(transparent)]
    Data(#[from] DataError),
    #[error(transparent)]
    Model(#[from] pd_model::ModelError),
    #[error(
        "--tasks: '{value}' is not a task index; expected indices like 2,7,15 or test, train, all"
    )]
    TaskList { value: String },
    #[error("no dataset files under {}: make some with `pd collect`", path.display())]
    NoDatasets { path: PathBuf },
    #[error("cannot read {}: {source}", path.display())]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{} is not valid {expected}: {source}", path.display())]
    Json {
        path: PathBuf,
        expected: &'static str,
        source: serde_json::Error,
    },
    #[error("{0}")]
    Usage(String),
    #[error("--lambda {value}: expected 0 to 5, the paper's range for λ")]
    Lambda { value: f64 },
    #[error("{what} must be at least 1, got 0")]
    Zero { what: &'static str },
    /// Boxed: a launch error carries the errors of every service.
    #[error(transparent)]
    Launch(Box<pd_launch::LaunchError>),
    /// Boxed: as a launch error, it carries the errors of every service.
    #[error(transparent)]
    Harness(Box<pd_harness::HarnessError>),
    #[error("the run failed: {what}")]
    RunFailed { what: String },
}

impl From<pd_launch::LaunchError> for CliError {
    fn from(e: pd_launch::LaunchError) -> CliError {
        CliError::Launch(Box::new(e))
    }
}

impl From<pd_harness::HarnessError> for CliError {
    fn from(e: pd_harness::HarnessError) -> CliError {
        CliError::Harness(Box::new(e))
    }
}
