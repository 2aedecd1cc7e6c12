//! `pd`: the Prompt Diffuser command line.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::{Args, Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use pd_data::{CollectEvent, CollectPlan, DataError, Dataset, Quality};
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
    /// Collect offline datasets: episodes of each task and quality by the
    /// behaviour policies, one safetensors file per (task, quality).
    /// Resumable: complete files are kept.
    Collect(CollectArgs),
    /// Inspect datasets.
    #[command(subcommand)]
    Data(DataCommand),
}

#[derive(Subcommand)]
enum DataCommand {
    /// Metadata and return statistics of a dataset file, or of every file
    /// under a folder, with the mean per suite and quality.
    Info {
        /// A .safetensors file, a suite folder or a data root.
        path: PathBuf,
    },
}

#[derive(Args)]
struct CollectArgs {
    /// Suite name (see `pd env list`).
    #[arg(long)]
    suite: String,
    /// Task indices (comma-separated), or `test`, `train` or `all`.
    #[arg(long, default_value = "all")]
    tasks: String,
    /// Qualities (comma-separated) among expert, medium, random.
    #[arg(long = "quality", default_value = "expert,medium,random")]
    qualities: String,
    /// Episodes per (task, quality) file.
    #[arg(long, default_value_t = 20)]
    episodes: usize,
    /// Data root: files go to OUT/<suite>/task<III>-<quality>.safetensors.
    #[arg(long, default_value = "datasets")]
    out: PathBuf,
    /// Seed of the resets and the policies.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Worker threads (default: one per core).
    #[arg(long)]
    threads: Option<usize>,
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
    #[error(transparent)]
    Data(#[from] DataError),
    #[error("--tasks: '{value}' is not a task index; expected indices like 2,7,15 or test, train, all")]
    TaskList { value: String },
    #[error("no dataset files under {}: make some with `pd collect`", path.display())]
    NoDatasets { path: PathBuf },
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
        Command::Collect(args) => collect(&args),
        Command::Data(DataCommand::Info { path }) => data_info(&path),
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

fn parse_tasks(suite: Suite, list: &str) -> Result<Vec<usize>, CliError> {
    match list {
        "test" => Ok(suite.test_tasks()),
        "train" => Ok(suite.train_tasks()),
        "all" => Ok((0..suite.info().num_tasks).collect()),
        _ => list
            .split(',')
            .map(|t| {
                let index: usize = t.trim().parse().map_err(|_| CliError::TaskList { value: t.to_string() })?;
                suite.check_task(index)?;
                Ok(index)
            })
            .collect(),
    }
}

fn collect(args: &CollectArgs) -> Result<(), CliError> {
    let suite: Suite = args.suite.parse()?;
    if args.episodes == 0 {
        return Err(CliError::Zero { what: "--episodes" });
    }
    let qualities = args.qualities.split(',').map(|q| q.trim().parse::<Quality>()).collect::<Result<Vec<_>, _>>()?;
    let plan = CollectPlan {
        suite,
        tasks: parse_tasks(suite, &args.tasks)?,
        qualities,
        episodes: args.episodes,
        root: args.out.clone(),
        seed: args.seed,
        threads: args.threads.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get())),
    };
    let total = (plan.tasks.len() * plan.qualities.len() * plan.episodes) as u64;
    let bar = ProgressBar::new(total).with_style(
        ProgressStyle::with_template("{prefix} [{bar:30}] {pos}/{len} episodes, {elapsed} elapsed, ETA {eta} {msg}").expect("a valid progress template").progress_chars("=> "),
    );
    bar.set_prefix(format!("{suite}: {} tasks × {} qualities", plan.tasks.len(), plan.qualities.len()));
    // A hidden bar (no terminal) prints nothing, not even its println.
    let say = |line: String| if bar.is_hidden() { println!("{line}") } else { bar.println(line) };
    let on_event = |event: CollectEvent| match event {
        CollectEvent::Kept { key, episodes } => {
            bar.inc(episodes as u64);
            say(format!("kept    {key} (already complete)"));
        }
        CollectEvent::EpisodeDone { key, episode, episode_return } => {
            bar.inc(1);
            bar.set_message(format!("last: {key} episode {episode} return {episode_return:.1}"));
        }
        CollectEvent::Written { key, path, mean_return } => say(format!("wrote   {key}: mean return {mean_return:.1} -> {}", path.display())),
    };
    let entries = pd_data::collect(&plan, &on_event);
    bar.finish_and_clear();
    let entries = entries?;
    println!("{suite}: {} files in {}", entries.len(), pd_data::suite_dir(&plan.root, suite).display());
    Ok(())
}

fn data_info(path: &Path) -> Result<(), CliError> {
    let files = pd_data::find_datasets(path)?;
    if files.is_empty() {
        return Err(CliError::NoDatasets { path: path.to_path_buf() });
    }
    let datasets = files.iter().map(|f| Dataset::load(f, None)).collect::<Result<Vec<_>, _>>()?;
    if let [dataset] = datasets.as_slice() {
        println!("{}", serde_json::to_string_pretty(dataset.metadata()).expect("metadata serialises"));
        return Ok(());
    }
    println!("{:<12} {:>4} {:<7} {:>8} {:>7} {:>10} {:>8} {:>10} {:>10}  generator", "suite", "task", "quality", "episodes", "steps", "mean", "std", "min", "max");
    let mut groups: std::collections::BTreeMap<(String, Quality), Vec<f64>> = Default::default();
    for d in &datasets {
        let r = &d.metadata().returns;
        println!("{:<12} {:>4} {:<7} {:>8} {:>7} {:>10.1} {:>8.1} {:>10.1} {:>10.1}  {}", d.suite().name(), d.task(), d.quality().name(), d.num_episodes(), d.num_steps(), r.mean, r.std, r.min, r.max, d.metadata().generator.name);
        groups.entry((d.suite().name().to_string(), d.quality())).or_default().push(r.mean);
    }
    println!();
    println!("{:<12} {:<7} {:>6} {:>14}", "suite", "quality", "tasks", "mean of means");
    for ((suite, quality), means) in groups {
        println!("{:<12} {:<7} {:>6} {:>14.1}", suite, quality.name(), means.len(), means.iter().sum::<f64>() / means.len() as f64);
    }
    Ok(())
}
