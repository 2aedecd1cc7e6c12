//! The research harness behind `pd eval`, `pd experiment` and `pd report`:
//! the services' library code run in one process, a policy's scores on a
//! suite's test tasks, the paper's experiments and their report. The `pd`
//! commands parse arguments, print progress and call these.
//!
//! - [`in_process`]: the env, policy and prompt services' library code in
//!   one process ([`run_local`]).
//! - [`evaluate`]: a policy backend's returns and normalised scores on test tasks (`pd eval`).
//! - [`experiment`]: the paper's experiments as resumable grids of cells (`pd experiment`).
//! - [`report`]: their tables beside the paper's, the claims that held, the plots (`pd report`).

pub mod evaluate;
pub mod experiment;
pub mod in_process;
pub mod report;

use std::path::PathBuf;

pub use evaluate::{EvalConfig, EvalReport, TaskResult, evaluate};
pub use in_process::{LocalPolicy, run_local, same_returns};

#[derive(Debug, thiserror::Error)]
pub enum HarnessError {
    #[error("cannot read launch file {}: {source}", path.display())]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{}: {message}\nsee `pd launch --help` for the launch file's fields", path.display())]
    Parse { path: PathBuf, message: String },
    #[error(transparent)]
    Protocol(#[from] pd_protocol::ProtocolError),
    #[error(transparent)]
    Env(#[from] pd_env::EnvError),
    #[error(transparent)]
    Policy(#[from] pd_policy::PolicyError),
    #[error(transparent)]
    Prompt(#[from] pd_prompt::PromptError),
    #[error(transparent)]
    Data(#[from] pd_data::DataError),
    #[error("evaluation: {reason}")]
    Eval { reason: String },
    #[error("experiment: {reason}")]
    Experiment { reason: String },
    #[error("could not write {}: {source}", path.display())]
    Write {
        path: PathBuf,
        source: std::io::Error,
    },
}
