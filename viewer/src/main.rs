//! `pd-viewer`: logs a run's telemetry to Rerun (`record`, normally started
//! by `pd launch`), training curves from stdin (`curves`, started by `pd
//! train` and `pd tune`), or reads a recording back (`inspect`). The subcommands and
//! their work are [`pd_viewer::ViewerArgs`] and [`pd_viewer::run_process`].

use std::process::ExitCode;

use clap::Parser;
use pd_viewer::{ViewerArgs, run_process};

fn main() -> ExitCode {
    match run_process(ViewerArgs::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            pd_protocol::log_line(&format!("pd-viewer: error: {e}"));
            ExitCode::FAILURE
        }
    }
}
