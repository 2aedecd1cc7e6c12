//! The library behind `pd launch` and `pd profile`: launch files, starting
//! and watching the service processes, the same run in one process, and
//! latency statistics. The `pd` commands only parse arguments and call these;
//! `pd eval`, `pd experiment` and `pd report` call the research harness,
//! [`pd_harness`].
//!
//! - [`launch_file`]: the TOML launch file, checked into a [`LaunchPlan`].
//! - [`supervise`]: starts the env, policy and prompt processes of a plan,
//!   restarts them per their restart policy, stops them all and leaves no
//!   shared-memory files behind ([`launch`]).
//! - [`run_in_process`]: a plan's run with the same services' library code
//!   in one process ([`pd_harness::in_process`]).
//! - [`profile`]: per-hop latency statistics from the run's latency samples.

pub mod launch_file;
pub mod profile;
pub mod supervise;

use std::path::{Path, PathBuf};

use pd_harness::{HarnessError, LocalPolicy, run_local};
use pd_protocol::EpisodeResult;

pub use launch_file::{LaunchPlan, ProcessPlan, RestartPolicy, Telemetry};
pub use profile::{CpuTimes, HopStats, LatencyProfile};
pub use supervise::{Outcome, RestartEvent, RunReport, launch};

#[derive(Debug, thiserror::Error)]
pub enum LaunchError {
    #[error("cannot read launch file {}: {source}", path.display())]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{}: {message}\nsee `pd launch --help` for the launch file's fields", path.display())]
    Parse { path: PathBuf, message: String },
    #[error("{}: field {field} = {value:?}: expected {expected}", path.display())]
    Field {
        path: PathBuf,
        field: &'static str,
        value: String,
        expected: String,
    },
    #[error("{} is missing: build the services with `cargo build --release --workspace --bins` (or set PD_BIN_DIR to the folder holding pd-env, pd-policy and pd-prompt)", path.display())]
    MissingBinary { path: PathBuf },
    #[error("cannot start {process} ({}): {source}", program.display())]
    Spawn {
        process: &'static str,
        program: PathBuf,
        source: std::io::Error,
    },
    #[error(transparent)]
    Protocol(#[from] pd_protocol::ProtocolError),
    /// A run in one process (`check_in_process = true`); boxed, as it
    /// carries the errors of every service.
    #[error(transparent)]
    Harness(Box<HarnessError>),
}

impl From<HarnessError> for LaunchError {
    fn from(e: HarnessError) -> LaunchError {
        LaunchError::Harness(Box::new(e))
    }
}

/// Every episode of `plan` run in one process, in the order they ended.
pub fn run_in_process(plan: &LaunchPlan) -> Result<Vec<EpisodeResult>, LaunchError> {
    let mut policy = LocalPolicy::new(plan.suite, plan.tasks.clone(), &plan.policy, &plan.prompt)?;
    Ok(run_local(plan.env_config(Vec::new()), &mut policy)?)
}

/// The service binary `name`: in `$PD_BIN_DIR` if set, else next to the
/// running executable (`target/<profile>/`; a test or bench executable in
/// `target/<profile>/deps/` looks one folder up).
pub fn service_binary(name: &str) -> Result<PathBuf, LaunchError> {
    let folder = match std::env::var_os("PD_BIN_DIR") {
        Some(dir) => PathBuf::from(dir),
        None => {
            let exe = std::env::current_exe().unwrap_or_default();
            let dir = exe.parent().unwrap_or(Path::new(".")).to_path_buf();
            if dir.file_name().is_some_and(|n| n == "deps") {
                dir.parent().unwrap_or(&dir).to_path_buf()
            } else {
                dir
            }
        }
    };
    let path = folder.join(name);
    if path.is_file() {
        Ok(path)
    } else {
        Err(LaunchError::MissingBinary { path })
    }
}
