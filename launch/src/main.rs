//! `pd`: the Prompt Diffuser command line.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::{Args, Parser, Subcommand};
use pd_sim::{BenchConfig, PhysicsState, ScriptedPolicy, SimError, Suite};

#[derive(Parser)]
#[command(name = "pd", version, about = "Prompt Diffuser: environments, and the tools around them")]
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
}

#[derive(Subcommand)]
enum EnvCommand {
    /// List the suites: dimensions, horizons, task counts and train/test splits.
    List {
        /// Print JSON instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// Set a physics state, apply an action sequence, print one JSON line per step.
    Replay(ReplayArgs),
    /// Steps per second per suite, single and batched, beside the bare MuJoCo calls.
    Bench(BenchArgs),
}

#[derive(Args)]
struct ReplayArgs {
    /// Suite name (see `pd env list`).
    #[arg(long)]
    suite: String,
    /// Task index within the suite.
    #[arg(long)]
    task: usize,
    /// JSON file {"qpos": [...], "qvel": [...]} (reach may add "mocap_pos": [[x, y, z]]).
    #[arg(long)]
    state: PathBuf,
    /// JSON file [[a0, a1, ...], ...]: one action per step.
    #[arg(long)]
    actions: PathBuf,
}

#[derive(Args)]
struct BenchArgs {
    /// Suites to measure (default: all).
    #[arg(long = "suite")]
    suites: Vec<String>,
    /// Environment steps per timed run.
    #[arg(long, default_value_t = BenchConfig::default().steps)]
    steps: usize,
    /// Pairs of timed runs; medians are reported.
    #[arg(long, default_value_t = BenchConfig::default().repeats)]
    repeats: usize,
    /// Environments in the batched measurement.
    #[arg(long, default_value_t = BenchConfig::default().batch)]
    batch: usize,
    /// Print JSON instead of a table.
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
struct DemoArgs {
    /// Seed of the resets and the random actions.
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

#[derive(Debug, thiserror::Error)]
enum CliError {
    #[error(transparent)]
    Sim(#[from] SimError),
    #[error("cannot read {}: {source}", path.display())]
    Read { path: PathBuf, source: std::io::Error },
    #[error("{} is not valid {expected}: {source}", path.display())]
    Json { path: PathBuf, expected: &'static str, source: serde_json::Error },
    #[error("{what} must be at least 1, got 0")]
    Zero { what: &'static str },
}

fn main() -> ExitCode {
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> Result<(), CliError> {
    match cli.command {
        Command::Env(EnvCommand::List { json }) => env_list(json),
        Command::Env(EnvCommand::Replay(args)) => env_replay(&args),
        Command::Env(EnvCommand::Bench(args)) => env_bench(&args),
        Command::Demo(args) => demo(&args),
    }
}

fn env_list(json: bool) -> Result<(), CliError> {
    if json {
        let suites: Vec<_> = Suite::ALL
            .iter()
            .map(|s| serde_json::json!({ "info": s.info(), "train": s.train_tasks(), "test": s.test_tasks() }))
            .collect();
        println!("{}", serde_json::to_string_pretty(&suites).expect("suite info serialises"));
        return Ok(());
    }
    println!("{:<12} {:>4} {:>4} {:>8} {:>6}  {:<40} test", "suite", "obs", "act", "horizon", "tasks", "train");
    for suite in Suite::ALL {
        let info = suite.info();
        println!(
            "{:<12} {:>4} {:>4} {:>8} {:>6}  {:<40} {:?}",
            info.name,
            info.obs_dim,
            info.act_dim,
            info.horizon,
            info.num_tasks,
            compact(&suite.train_tasks()),
            suite.test_tasks()
        );
    }
    Ok(())
}

/// Writes a sorted index list as ranges: [1-5,7,8,10-14].
fn compact(indices: &[usize]) -> String {
    let mut parts = Vec::new();
    let mut i = 0;
    while i < indices.len() {
        let mut j = i;
        while j + 1 < indices.len() && indices[j + 1] == indices[j] + 1 {
            j += 1;
        }
        parts.push(if j > i + 1 { format!("{}-{}", indices[i], indices[j]) } else { indices[i..=j].iter().map(usize::to_string).collect::<Vec<_>>().join(",") });
        i = j + 1;
    }
    format!("[{}]", parts.join(","))
}

fn read_json<T: serde::de::DeserializeOwned>(path: &Path, expected: &'static str) -> Result<T, CliError> {
    let text = std::fs::read_to_string(path).map_err(|source| CliError::Read { path: path.to_path_buf(), source })?;
    serde_json::from_str(&text).map_err(|source| CliError::Json { path: path.to_path_buf(), expected, source })
}

fn env_replay(args: &ReplayArgs) -> Result<(), CliError> {
    let suite: Suite = args.suite.parse()?;
    let state: PhysicsState = read_json(&args.state, r#"physics state JSON ({"qpos": [...], "qvel": [...]})"#)?;
    let actions: Vec<Vec<f64>> = read_json(&args.actions, "action list JSON ([[...], ...])")?;
    let steps = pd_sim::replay(suite, args.task, &state, &actions)?;
    for step in &steps {
        println!("{}", serde_json::to_string(step).expect("replay steps serialise"));
    }
    if steps.len() < actions.len() {
        eprintln!("pd env replay: the episode ended after {} steps; the remaining {} actions were not applied", steps.len(), actions.len() - steps.len());
    }
    Ok(())
}

fn env_bench(args: &BenchArgs) -> Result<(), CliError> {
    for (what, value) in [("--steps", args.steps), ("--repeats", args.repeats), ("--batch", args.batch)] {
        if value == 0 {
            return Err(CliError::Zero { what });
        }
    }
    let suites: Vec<Suite> = if args.suites.is_empty() { Suite::ALL.to_vec() } else { args.suites.iter().map(|s| s.parse()).collect::<Result<_, _>>()? };
    let config = BenchConfig { steps: args.steps, repeats: args.repeats, batch: args.batch };
    if !args.json {
        println!("median µs per environment step over {} pairs of runs of {} steps; batch of {}", config.repeats, config.steps, config.batch);
        println!("{:<12} {:>8} {:>8} {:>12} {:>12}  {:>12} {:>15}  bare loop", "suite", "bare", "single", "batch 1 thr", "batch all", "single/bare", "1 thr/all thr");
    }
    let mut results = Vec::new();
    for suite in suites {
        let r = pd_sim::bench_suite(suite, &config)?;
        if !args.json {
            println!(
                "{:<12} {:>8.1} {:>8.1} {:>12.1} {:>12.1}  {:>11.3}× {:>14.2}×  {} ({} threads)",
                suite.name(),
                r.bare_us,
                r.single_us,
                r.batch_one_thread_us,
                r.batched_us,
                r.overhead_ratio,
                r.batch_speedup,
                r.bare_calls,
                r.threads
            );
        }
        results.push(r);
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&results).expect("bench results serialise"));
    }
    Ok(())
}

fn demo(args: &DemoArgs) -> Result<(), CliError> {
    for suite in Suite::ALL {
        let policy = ScriptedPolicy::default_for(suite, args.seed);
        let tasks = suite.test_tasks();
        let results = pd_sim::run_episodes(suite, &tasks, policy, args.seed)?;
        let mean = results.iter().map(|r| r.episode_return).sum::<f64>() / results.len() as f64;
        println!("{} ({} policy, {} test tasks): mean return {:.1}", suite, policy.name(), results.len(), mean);
        for r in &results {
            let success = match r.first_success_step {
                Some(step) => format!(", reached the goal at step {step}"),
                None if r.success == Some(false) => ", never reached the goal".to_string(),
                None => String::new(),
            };
            println!("  task {:>2}: return {:>9.2} over {} steps{}", r.task, r.episode_return, r.steps, success);
        }
    }
    Ok(())
}
