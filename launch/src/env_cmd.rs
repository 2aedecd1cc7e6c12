//! `pd env ...`: list the suites, replay an action sequence, benchmark the step.

use std::path::{Path, PathBuf};

use clap::{Args, Subcommand};
use pd_sim::{BenchConfig, PhysicsState, Suite};

use crate::error::CliError;

#[derive(Subcommand)]
pub enum EnvCommand {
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
pub struct ReplayArgs {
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
pub struct BenchArgs {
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

impl EnvCommand {
    pub fn run(&self) -> Result<(), CliError> {
        match self {
            EnvCommand::List { json } => env_list(*json),
            EnvCommand::Replay(args) => env_replay(args),
            EnvCommand::Bench(args) => env_bench(args),
        }
    }
}

fn env_list(json: bool) -> Result<(), CliError> {
    if json {
        let suites: Vec<_> = Suite::ALL
            .iter()
            .map(|s| serde_json::json!({ "info": s.info(), "train": s.train_tasks(), "test": s.test_tasks() }))
            .collect();
        println!(
            "{}",
            serde_json::to_string_pretty(&suites).expect("suite info serialises")
        );
        return Ok(());
    }
    println!(
        "{:<12} {:>4} {:>4} {:>8} {:>6}  {:<40} test",
        "suite", "obs", "act", "horizon", "tasks", "train"
    );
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
        parts.push(if j > i + 1 {
            format!("{}-{}", indices[i], indices[j])
        } else {
            indices[i..=j]
                .iter()
                .map(usize::to_string)
                .collect::<Vec<_>>()
                .join(",")
        });
        i = j + 1;
    }
    format!("[{}]", parts.join(","))
}

fn read_json<T: serde::de::DeserializeOwned>(
    path: &Path,
    expected: &'static str,
) -> Result<T, CliError> {
    let text = std::fs::read_to_string(path).map_err(|source| CliError::Read {
        path: path.to_path_buf(),
        source,
    })?;
    serde_json::from_str(&text).map_err(|source| CliError::Json {
        path: path.to_path_buf(),
        expected,
        source,
    })
}

fn env_replay(args: &ReplayArgs) -> Result<(), CliError> {
    let suite: Suite = args.suite.parse()?;
    let state: PhysicsState = read_json(
        &args.state,
        r#"physics state JSON ({"qpos": [...], "qvel": [...]})"#,
    )?;
    let actions: Vec<Vec<f64>> = read_json(&args.actions, "action list JSON ([[...], ...])")?;
    let steps = pd_sim::replay(suite, args.task, &state, &actions)?;
    for step in &steps {
        println!(
            "{}",
            serde_json::to_string(step).expect("replay steps serialise")
        );
    }
    if steps.len() < actions.len() {
        eprintln!(
            "pd env replay: the episode ended after {} steps; the remaining {} actions were not applied",
            steps.len(),
            actions.len() - steps.len()
        );
    }
    Ok(())
}

fn env_bench(args: &BenchArgs) -> Result<(), CliError> {
    for (what, value) in [
        ("--steps", args.steps),
        ("--repeats", args.repeats),
        ("--batch", args.batch),
    ] {
        if value == 0 {
            return Err(CliError::Zero { what });
        }
    }
    let suites: Vec<Suite> = if args.suites.is_empty() {
        Suite::ALL.to_vec()
    } else {
        args.suites
            .iter()
            .map(|s| s.parse())
            .collect::<Result<_, _>>()?
    };
    let config = BenchConfig {
        steps: args.steps,
        repeats: args.repeats,
        batch: args.batch,
    };
    if !args.json {
        println!(
            "median µs per environment step over {} pairs of runs of {} steps; batch of {}",
            config.repeats, config.steps, config.batch
        );
        println!(
            "{:<12} {:>8} {:>8} {:>12} {:>12}  {:>12} {:>15}  bare loop",
            "suite", "bare", "single", "batch 1 thr", "batch all", "single/bare", "1 thr/all thr"
        );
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
        println!(
            "{}",
            serde_json::to_string_pretty(&results).expect("bench results serialise")
        );
    }
    Ok(())
}
