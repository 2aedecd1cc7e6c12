//! `pd collect` and `pd data ...`: make datasets, look into them, export
//! them to and import them from Minari.

use std::path::{Path, PathBuf};

use clap::{Args, Subcommand, ValueEnum};
use pd_data::{
    CollectEvent, CollectPlan, Dataset, ImportOptions, MEDIUM_BAND, MinariSource, MinariTool,
    Quality,
};
use pd_experts::CheetahExpert;
use pd_sim::Suite;

use crate::error::CliError;
use crate::progress::progress_bar;

#[derive(Subcommand)]
pub enum DataCommand {
    /// Metadata and return statistics of a dataset file, or of every file
    /// under a folder, with the mean per suite and quality.
    Info {
        /// A .safetensors file, a suite folder or a data root.
        path: PathBuf,
    },
    /// Write the datasets under DIR as Minari datasets under OUT, one per
    /// (suite, quality), id <namespace>/<suite>-<quality>-v0, one episode
    /// per trajectory with its task in the episode's metadata. Runs Minari
    /// in the venv of `scripts/setup.sh --venv`.
    Export(ExportArgs),
    /// Read Minari datasets into this project's files
    /// (OUT/<suite>/task<III>-<quality>.safetensors, one per task), each
    /// episode checked against the suite. A `pd data export` comes back byte
    /// for byte. Runs Minari in the venv of `scripts/setup.sh --venv`.
    Import(ImportArgs),
}

/// The formats `pd data export` and `pd data import` speak.
#[derive(Clone, Copy, ValueEnum)]
pub enum DataFormat {
    /// Minari (Farama's successor to D4RL), HDF5 storage.
    Minari,
}

#[derive(Args)]
pub struct ExportArgs {
    /// The format to write.
    #[arg(long, value_enum)]
    format: DataFormat,
    /// A .safetensors file, a suite folder or a data root.
    dir: PathBuf,
    /// The Minari datasets root to write to (read it with
    /// MINARI_DATASETS_PATH=OUT); existing datasets are never overwritten.
    out: PathBuf,
    /// The namespace of the dataset ids.
    #[arg(long, default_value = pd_data::DEFAULT_NAMESPACE)]
    namespace: String,
}

#[derive(Args)]
pub struct ImportArgs {
    /// The format to read.
    #[arg(long, value_enum)]
    format: DataFormat,
    /// Minari datasets: each a dataset's folder or its id (among the local
    /// datasets: MINARI_DATASETS_PATH, else ~/.minari/datasets).
    #[arg(required = true, value_name = "NAME_OR_PATH")]
    sources: Vec<String>,
    /// The suite the datasets hold (see `pd env list`).
    #[arg(long)]
    suite: String,
    /// Data root: files go to OUT/<suite>/task<III>-<quality>.safetensors;
    /// existing files are never overwritten.
    #[arg(long, default_value = "datasets")]
    out: PathBuf,
    /// The task of every episode, for a dataset whose episodes' metadata
    /// has none (one `pd data export` did not make).
    #[arg(long)]
    task: Option<usize>,
    /// The quality, for a dataset whose metadata has none.
    #[arg(long)]
    quality: Option<String>,
    /// The seed to record, for a dataset whose metadata has none (default 0).
    #[arg(long)]
    seed: Option<u64>,
}

impl DataCommand {
    pub fn run(&self) -> Result<(), CliError> {
        match self {
            DataCommand::Info { path } => data_info(path),
            DataCommand::Export(args) => export(args),
            DataCommand::Import(args) => import(args),
        }
    }
}

fn export(args: &ExportArgs) -> Result<(), CliError> {
    let DataFormat::Minari = args.format;
    let tool = MinariTool::from_setup();
    let exported = pd_data::export_minari(&tool, &args.dir, &args.out, &args.namespace)?;
    if exported.is_empty() {
        return Err(CliError::NoDatasets {
            path: args.dir.clone(),
        });
    }
    for d in &exported {
        println!(
            "wrote   {}: {} episodes, {} steps, tasks {:?} -> {}",
            d.dataset_id,
            d.episodes,
            d.steps,
            d.tasks,
            d.path.display()
        );
    }
    println!(
        "{} Minari datasets in {}: read them with MINARI_DATASETS_PATH={} and minari.load_dataset(\"{}\")",
        exported.len(),
        args.out.display(),
        args.out.display(),
        exported[0].dataset_id
    );
    Ok(())
}

fn import(args: &ImportArgs) -> Result<(), CliError> {
    let DataFormat::Minari = args.format;
    let options = ImportOptions {
        suite: args.suite.parse()?,
        out: args.out.clone(),
        task: args.task,
        quality: args.quality.as_deref().map(str::parse).transpose()?,
        seed: args.seed,
    };
    let sources: Vec<MinariSource> = args
        .sources
        .iter()
        .map(|s| MinariSource::from_arg(s))
        .collect();
    let imported = pd_data::import_minari(&MinariTool::from_setup(), &sources, &options)?;
    for f in &imported {
        println!(
            "wrote   {} from {}: {} episodes, mean return {:.1} -> {}",
            f.key,
            f.dataset_id,
            f.episodes,
            f.mean_return,
            f.path.display()
        );
    }
    println!(
        "{}: {} files in {}",
        options.suite,
        imported.len(),
        pd_data::suite_dir(&options.out, options.suite).display()
    );
    Ok(())
}

#[derive(Args)]
pub struct CollectArgs {
    /// Suite name (see `pd env list`).
    #[arg(long)]
    suite: String,
    /// Task indices (comma-separated), or `test`, `train` or `all`.
    #[arg(long, default_value = "all")]
    tasks: String,
    /// Qualities (comma-separated) among expert, medium, random and replay.
    /// Medium is placed 30–70 % of the way from the task's random return to
    /// its expert return (its share of random steps bisected per task when
    /// the suite's misses), so it brings expert and random with it. Replay,
    /// the pre-training data, rolls out the expert's training history
    /// (data/experts/<expert>-history/, from `pd expert train
    /// --install-history`), its episodes spread evenly from the random
    /// warm-up to the last snapshot; reach's is its scripted expert with
    /// 100 % down to 0 % random steps.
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
    /// Cheetah only: the expert, `sac` (the default and the committed
    /// data's: the suite's trained policy, data/experts/<suite>.safetensors,
    /// from `pd expert train --suite S --install`) or `mppi` (planning
    /// through the true model). The ant's expert is always SAC, reach's
    /// scripted. Write to a fresh --out: complete files are kept whatever
    /// made them; each file's metadata records its expert.
    #[arg(long)]
    expert: Option<String>,
    /// With `--expert mppi`: ρ in [0, 1), the correlation of the planning
    /// noise from one step to the next (default 0, white).
    #[arg(long)]
    mppi_noise_correlation: Option<f64>,
    /// With `--expert mppi`: action sequences sampled per step (default
    /// 32; planning time grows with it).
    #[arg(long)]
    mppi_samples: Option<usize>,
}

pub fn parse_tasks(suite: Suite, list: &str) -> Result<Vec<usize>, CliError> {
    match list {
        "test" => Ok(suite.test_tasks()),
        "train" => Ok(suite.train_tasks()),
        "all" => Ok((0..suite.info().num_tasks).collect()),
        _ => list
            .split(',')
            .map(|t| {
                let index: usize = t.trim().parse().map_err(|_| CliError::TaskList {
                    value: t.to_string(),
                })?;
                suite.check_task(index)?;
                Ok(index)
            })
            .collect(),
    }
}

/// The cheetah's expert from `--expert mppi` and the `--mppi-*` settings,
/// or `None`: every suite's default expert (SAC for the cheetah).
fn cheetah_expert(suite: Suite, args: &CollectArgs) -> Result<Option<CheetahExpert>, CliError> {
    let mppi_flags = args.mppi_noise_correlation.is_some() || args.mppi_samples.is_some();
    let is_cheetah = matches!(suite, Suite::CheetahDir | Suite::CheetahVel);
    match args.expert.as_deref() {
        Some(_) if !is_cheetah => Err(CliError::Usage(format!("--expert chooses the cheetah's expert; {suite}'s is fixed (the ant's is SAC, reach's scripted): leave the flag out"))),
        Some("mppi") => {
            let default = pd_experts::mppi_config(suite);
            let config = pd_experts::MppiConfig { noise_correlation: args.mppi_noise_correlation.unwrap_or(default.noise_correlation), samples: args.mppi_samples.unwrap_or(default.samples), ..default };
            config.validate().map_err(|e| CliError::Usage(format!("--expert mppi with --mppi-samples {} and --mppi-noise-correlation {}: {e}", config.samples, config.noise_correlation)))?;
            Ok(Some(CheetahExpert::Mppi(config)))
        }
        _ if mppi_flags => Err(CliError::Usage("--mppi-noise-correlation and --mppi-samples set the cheetah's MPPI expert: they go with --expert mppi".into())),
        None | Some("sac") => Ok(None),
        Some(other) => Err(CliError::Usage(format!("--expert {other}: expected sac or mppi"))),
    }
}

pub fn collect(args: &CollectArgs) -> Result<(), CliError> {
    let suite: Suite = args.suite.parse()?;
    if args.episodes == 0 {
        return Err(CliError::Zero { what: "--episodes" });
    }
    let qualities = args
        .qualities
        .split(',')
        .map(|q| q.trim().parse::<Quality>())
        .collect::<Result<Vec<_>, _>>()?;
    let plan = CollectPlan {
        suite,
        tasks: parse_tasks(suite, &args.tasks)?,
        qualities,
        episodes: args.episodes,
        root: args.out.clone(),
        seed: args.seed,
        threads: args
            .threads
            .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get())),
        cheetah_expert: cheetah_expert(suite, args)?,
    };
    let qualities = plan.qualities_collected();
    let total = (plan.tasks.len() * qualities.len() * plan.episodes) as u64;
    let names: Vec<&str> = qualities.iter().map(|q| q.name()).collect();
    let bar = progress_bar(
        total,
        "episodes",
        format!("{suite}: {} tasks × {}", plan.tasks.len(), names.join(", ")),
    );
    // A hidden bar (no terminal) prints nothing, not even its println.
    let say = |line: String| {
        if bar.is_hidden() {
            println!("{line}")
        } else {
            bar.println(line)
        }
    };
    let on_event = |event: CollectEvent| match event {
        CollectEvent::Kept { key, episodes } => {
            bar.inc(episodes as u64);
            say(format!("kept    {key} (already complete)"));
        }
        CollectEvent::EpisodeDone {
            key,
            episode,
            episode_return,
        } => {
            bar.inc(1);
            bar.set_message(format!(
                "last: {key} episode {episode} return {episode_return:.1}"
            ));
        }
        CollectEvent::Written {
            key,
            path,
            mean_return,
        } => say(format!(
            "wrote   {key}: mean return {mean_return:.1} -> {}",
            path.display()
        )),
        CollectEvent::MediumRetried {
            key,
            random_share,
            share_of_the_way,
            next_random_share,
        } => {
            bar.inc_length(plan.episodes as u64);
            say(format!(
                "again   {key}: {:.0} % of the way from random to expert with {:.0} % random steps, outside {:.0}–{:.0} %; collecting it with {:.1} %",
                100.0 * share_of_the_way,
                100.0 * random_share,
                100.0 * MEDIUM_BAND.0,
                100.0 * MEDIUM_BAND.1,
                100.0 * next_random_share
            ));
        }
        CollectEvent::MediumOutsideBand {
            key,
            random_share,
            share_of_the_way,
        } => say(format!(
            "warning {key}: no random share put it within {:.0}–{:.0} % of the way from random to expert; keeping {:.0} % random steps ({:.0} % of the way)",
            100.0 * MEDIUM_BAND.0,
            100.0 * MEDIUM_BAND.1,
            100.0 * random_share,
            100.0 * share_of_the_way
        )),
    };
    let entries = pd_data::collect(&plan, &on_event);
    bar.finish_and_clear();
    let entries = entries?;
    println!(
        "{suite}: {} files in {}",
        entries.len(),
        pd_data::suite_dir(&plan.root, suite).display()
    );
    Ok(())
}

/// `measure(file, expert mean, random mean)` of every `quality` file whose
/// task has expert and random files too, by suite.
fn against_expert_and_random(
    datasets: &[Dataset],
    quality: Quality,
    measure: impl Fn(&Dataset, f64, f64) -> Option<f64>,
) -> std::collections::BTreeMap<&'static str, Vec<(usize, f64)>> {
    let mean = |suite: Suite, task: usize, quality: Quality| {
        datasets
            .iter()
            .find(|d| (d.suite(), d.task(), d.quality()) == (suite, task, quality))
            .map(|d| d.metadata().returns.mean)
    };
    let mut found: std::collections::BTreeMap<&str, Vec<(usize, f64)>> = Default::default();
    for d in datasets.iter().filter(|d| d.quality() == quality) {
        let (suite, task) = (d.suite(), d.task());
        if let (Some(expert), Some(random)) = (
            mean(suite, task, Quality::Expert),
            mean(suite, task, Quality::Random),
        ) && let Some(value) = measure(d, expert, random)
        {
            found.entry(suite.name()).or_default().push((task, value));
        }
    }
    found
}

/// Where each task's medium lands between its random and expert returns,
/// for every task with all three files, against [`MEDIUM_BAND`].
fn print_medium_places(datasets: &[Dataset]) {
    let places = against_expert_and_random(datasets, Quality::Medium, |d, expert, random| {
        pd_data::share_of_the_way(d.metadata().returns.mean, expert, random)
    });
    if places.is_empty() {
        return;
    }
    println!();
    println!(
        "medium's share of the way from random to expert (the band is {:.0}–{:.0} %):",
        100.0 * MEDIUM_BAND.0,
        100.0 * MEDIUM_BAND.1
    );
    for (suite, tasks) in places {
        let outside: Vec<String> = tasks
            .iter()
            .filter(|(_, p)| !pd_data::in_medium_band(*p))
            .map(|(t, p)| format!("task {t} at {:.0} %", 100.0 * p))
            .collect();
        let (low, high) = tasks
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &(_, p)| {
                (lo.min(p), hi.max(p))
            });
        let verdict = if outside.is_empty() {
            "all within the band".to_string()
        } else {
            format!("outside: {}", outside.join(", "))
        };
        println!(
            "{suite:<12} {} tasks, {:.0} to {:.0} %; {verdict}",
            tasks.len(),
            100.0 * low,
            100.0 * high
        );
    }
}

/// For every replay file with its task's expert and random files beside it:
/// how much of the way from random to expert its episodes span.
fn print_replay_spreads(datasets: &[Dataset]) {
    let spreads = against_expert_and_random(datasets, Quality::Replay, pd_data::replay_spread);
    if spreads.is_empty() {
        return;
    }
    println!();
    println!("replay's spread, (best − worst episode) over (expert − random mean):");
    for (suite, tasks) in spreads {
        let (low, high) = tasks
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &(_, p)| {
                (lo.min(p), hi.max(p))
            });
        let narrowest = tasks
            .iter()
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .map_or(0, |t| t.0);
        println!(
            "{suite:<12} {} tasks, {:.0} to {:.0} % (narrowest: task {narrowest})",
            tasks.len(),
            100.0 * low,
            100.0 * high
        );
    }
}

pub fn data_info(path: &Path) -> Result<(), CliError> {
    let files = pd_data::find_datasets(path)?;
    if files.is_empty() {
        return Err(CliError::NoDatasets {
            path: path.to_path_buf(),
        });
    }
    let datasets = files
        .iter()
        .map(|f| Dataset::load(f, None))
        .collect::<Result<Vec<_>, _>>()?;
    if let [dataset] = datasets.as_slice() {
        println!(
            "{}",
            serde_json::to_string_pretty(dataset.metadata()).expect("metadata serialises")
        );
        return Ok(());
    }
    println!(
        "{:<12} {:>4} {:<7} {:>8} {:>7} {:>10} {:>8} {:>10} {:>10}  generator",
        "suite", "task", "quality", "episodes", "steps", "mean", "std", "min", "max"
    );
    let mut groups: std::collections::BTreeMap<(String, Quality), Vec<f64>> = Default::default();
    for d in &datasets {
        let r = &d.metadata().returns;
        println!(
            "{:<12} {:>4} {:<7} {:>8} {:>7} {:>10.1} {:>8.1} {:>10.1} {:>10.1}  {}",
            d.suite().name(),
            d.task(),
            d.quality().name(),
            d.num_episodes(),
            d.num_steps(),
            r.mean,
            r.std,
            r.min,
            r.max,
            d.metadata().generator.name
        );
        groups
            .entry((d.suite().name().to_string(), d.quality()))
            .or_default()
            .push(r.mean);
    }
    println!();
    println!(
        "{:<12} {:<7} {:>6} {:>14}",
        "suite", "quality", "tasks", "mean of means"
    );
    for ((suite, quality), means) in groups {
        println!(
            "{:<12} {:<7} {:>6} {:>14.1}",
            suite,
            quality.name(),
            means.len(),
            means.iter().sum::<f64>() / means.len() as f64
        );
    }
    print_medium_places(&datasets);
    print_replay_spreads(&datasets);
    Ok(())
}
