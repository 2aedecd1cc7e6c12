//! `pd-env`: the environment process. Parses its arguments and runs
//! [`pd_env::EnvService`] on the run's iceoryx2 channels. The arguments and the
//! work are [`pd_env::EnvArgs`] and [`pd_env::run_process`].

use std::process::ExitCode;

use clap::Parser;
use pd_env::{EnvArgs, run_process};

fn main() -> ExitCode {
    match run_process(EnvArgs::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            pd_protocol::log_line(&format!("pd-env: error: {e}"));
            ExitCode::FAILURE
        }
    }
}
