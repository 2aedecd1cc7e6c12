//! `pd-prompt`: the prompt process. Parses its arguments, builds the
//! backend and answers the run's prompt requests with [`pd_prompt::serve_prompts`]. The arguments and the
//! work are [`pd_prompt::PromptArgs`] and [`pd_prompt::run_process`].

use std::process::ExitCode;

use clap::Parser;
use pd_prompt::{PromptArgs, run_process};

fn main() -> ExitCode {
    pd_numerics::threads::settle_candle_threads();
    match run_process(PromptArgs::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            pd_protocol::log_line(&format!("pd-prompt: error: {e}"));
            ExitCode::FAILURE
        }
    }
}
