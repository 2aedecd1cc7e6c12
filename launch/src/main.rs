//! `pd`: the Prompt Diffuser command line.

mod data_cmd;
mod diffuser_cmd;
mod env_cmd;
mod error;
mod eval_cmd;
mod experiment_cmd;
mod expert_cmd;
mod launch_cmd;
mod progress;
mod train_cmd;
mod viewer_args;

use std::process::ExitCode;

use clap::{Args, Parser, Subcommand};
use data_cmd::{CollectArgs, DataCommand};
use env_cmd::EnvCommand;
use error::CliError;
use pd_sim::{ScriptedPolicy, Suite};

#[derive(Parser)]
#[command(
    name = "pd",
    version,
    about = "Prompt Diffuser: the benchmark environments, their datasets, and the tools around them"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// The MuJoCo environments of the benchmark suites.
    #[command(subcommand)]
    Env(EnvCommand),
    /// The demo: one episode on every test task of every suite (random
    /// actions; the scripted expert on reach), printing the returns.
    Demo(DemoArgs),
    /// Collect offline datasets: episodes of each task and quality by the
    /// behaviour policies, one safetensors file per (task, quality).
    /// Resumable: complete files are kept.
    Collect(CollectArgs),
    /// Pre-train the models (Prompt-DT, MT-ORL, the prompt diffuser).
    #[command(subcommand)]
    Train(train_cmd::TrainCommand),
    /// Fine-tune a pre-trained model on one test task's few-shot data.
    #[command(subcommand)]
    Tune(TuneCommand),
    /// Evaluate a Prompt-DT (with expert, random or diffuser-generated
    /// prompts) or MT-ORL checkpoint on a suite's test tasks: returns and
    /// normalised scores per task and overall.
    Eval(eval_cmd::EvalArgs),
    /// Whether a Prompt-DT checkpoint reads its prompt: the offline action
    /// loss of each task's history segments with every task's prompts, and
    /// with their returns-to-go zeroed.
    Probe(eval_cmd::ProbeArgs),
    /// Run one of the paper's experiments (table1, table2, guidance, ood,
    /// lambda, generator, prompt-length) or the tuning-length ablation: every method, task and seed of it as one cell, tuned on the
    /// task's few-shot data and rolled out; each cell's raw result is kept
    /// as JSON, and a finished cell is not run again.
    Experiment(experiment_cmd::ExperimentArgs),
    /// Write <results>/REPORT.md from `pd experiment`'s cell results: each
    /// table beside the paper's numbers, which claims held, and PNG plots.
    Report(experiment_cmd::ReportArgs),
    /// Train and measure the learned experts of data collection.
    #[command(subcommand)]
    Expert(expert_cmd::ExpertCommand),
    /// Inspect datasets; export them to and import them from Minari.
    #[command(subcommand)]
    Data(DataCommand),
    /// Run a launch file: the env, policy and prompt processes over
    /// shared memory (and pd-viewer recording them to Rerun, where the file
    /// or a --viewer-* flag asks), watched and restarted per the file; prints
    /// the returns per task and exits non-zero if the run did not complete.
    Launch(launch_cmd::LaunchArgs),
    /// Run a launch file with latency samples on and print count, p50, p90,
    /// p99 and max of every hop, once per hot-path wait strategy.
    Profile(launch_cmd::ProfileArgs),
    /// Remove the shared-memory files of runs whose launcher is gone
    /// (killed, or its terminal closed); every `pd launch` and `pd profile`
    /// does this when it starts. A live run's files are never touched.
    Clean,
}

#[derive(Subcommand)]
enum TuneCommand {
    /// Fine-tune a pre-trained prompt diffuser on a test task's few-shot
    /// data with the frozen Prompt-DT's guidance (the paper's settings at
    /// `--scale paper`: 20 epochs × 100 steps, batch 32, lr 1e-4, betas
    /// (0.9, 0.95), clip 0.25, wd 1e-4).
    Diffuser(diffuser_cmd::TuneDiffuserArgs),
}

#[derive(Args)]
struct DemoArgs {
    /// Seed of the resets and the random actions.
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

/// The exit status of a command whose reader left (`pd … | head`): what a
/// shell reports for a tool killed by SIGPIPE.
const READER_LEFT: u8 = 128 + libc::SIGPIPE as u8;

fn main() -> ExitCode {
    // SIGPIPE stays ignored (Rust's default): dying of it mid-run would
    // leave the run's files behind. A closed stderr stops a run as Ctrl-C
    // does (`pd_protocol::log_line`); stdout is only written between runs,
    // so a closed one ends the command there, quietly.
    let default_hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        let message = info
            .payload()
            .downcast_ref::<String>()
            .map(String::as_str)
            .or_else(|| info.payload().downcast_ref::<&str>().copied())
            .unwrap_or("");
        if message.contains("Broken pipe") {
            std::process::exit(READER_LEFT.into());
        }
        default_hook(info);
    }));
    pd_numerics::threads::settle_candle_threads();
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            pd_protocol::log_line(&format!("error: {e}"));
            ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> Result<(), CliError> {
    match cli.command {
        Command::Env(command) => command.run(),
        Command::Demo(args) => demo(&args),
        Command::Collect(args) => data_cmd::collect(&args),
        Command::Expert(command) => command.run(),
        Command::Experiment(args) => experiment_cmd::experiment(&args),
        Command::Report(args) => experiment_cmd::report(&args),
        Command::Train(command) => command.run(),
        Command::Tune(TuneCommand::Diffuser(args)) => diffuser_cmd::tune_diffuser(&args),
        Command::Eval(args) => eval_cmd::eval(&args),
        Command::Probe(args) => eval_cmd::probe(&args),
        Command::Data(command) => command.run(),
        Command::Launch(args) => launch_cmd::launch(&args),
        Command::Profile(args) => launch_cmd::profile(&args),
        Command::Clean => clean(),
    }
}

fn clean() -> Result<(), CliError> {
    let swept = pd_protocol::cleanup::sweep_stale_runs().map_err(pd_launch::LaunchError::from)?;
    if swept.is_empty() {
        println!("no files of a dead run to remove");
    }
    for run in swept {
        println!(
            "run {}: {} (pid {}); removed {} files:",
            run.run_id,
            run.reason,
            run.pid,
            run.removed.len()
        );
        for path in run.removed {
            println!("  {}", path.display());
        }
    }
    Ok(())
}

fn demo(args: &DemoArgs) -> Result<(), CliError> {
    for suite in Suite::ALL {
        let policy = ScriptedPolicy::default_for(suite, args.seed);
        let tasks = suite.test_tasks();
        let results = pd_sim::run_episodes(suite, &tasks, policy, args.seed)?;
        let mean = results.iter().map(|r| r.episode_return).sum::<f64>() / results.len() as f64;
        println!(
            "{} ({} policy, {} test tasks): mean return {:.1}",
            suite,
            policy.name(),
            results.len(),
            mean
        );
        for r in &results {
            let success = match r.first_success_step {
                Some(step) => format!(", reached the goal at step {step}"),
                None if r.success == Some(false) => ", never reached the goal".to_string(),
                None => String::new(),
            };
            println!(
                "  task {:>2}: return {:>9.2} over {} steps{}",
                r.task, r.episode_return, r.steps, success
            );
        }
    }
    Ok(())
}
