//! `pd-policy`: the policy process. Parses its arguments, builds the
//! backend and runs [`pd_policy::PolicyService`] on the run's iceoryx2 channels. The arguments and the
//! work are [`pd_policy::PolicyArgs`] and [`pd_policy::run_process`].

use std::process::ExitCode;

use clap::Parser;
use pd_policy::{PolicyArgs, run_process};

fn main() -> ExitCode {
    pd_numerics::threads::settle_candle_threads();
    match run_process(PolicyArgs::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            pd_protocol::log_line(&format!("pd-policy: error: {e}"));
            ExitCode::FAILURE
        }
    }
}
