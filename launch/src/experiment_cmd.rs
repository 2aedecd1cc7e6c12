//! `pd experiment NAME` and `pd report DIR`: the paper's experiments as
//! resumable grids of cells, and the report that sets them beside the
//! paper's numbers.

use std::path::PathBuf;
use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};

use clap::Args;
use pd_harness::experiment::{
    Budget, Cell, Experiment, ExperimentConfig, Method, checkpoint_digest,
};
use pd_model::Scale;
use pd_sim::Suite;

use crate::data_cmd::parse_tasks;
use crate::error::CliError;
use crate::progress::progress_bar;

#[derive(Args)]
pub struct ExperimentArgs {
    /// table1, table2, guidance, ood, lambda, generator, prompt-length or tuning-length.
    name: Experiment,
    /// smoke (seconds per cell, its own tiny models: CI), cpu or paper
    /// (the committed checkpoints under --checkpoints).
    #[arg(long, default_value = "cpu")]
    scale: String,
    /// Seeds, comma-separated: each tunes and evaluates on its own.
    #[arg(long, value_delimiter = ',', default_value = "0,1,2")]
    seeds: Vec<u64>,
    /// Suites to run, comma-separated (default: all of the experiment's).
    #[arg(long, value_delimiter = ',')]
    suites: Vec<String>,
    /// Tasks: indices, or `test` (each suite's split; at smoke scale, which
    /// checks the mechanics, only its first test task).
    #[arg(long, default_value = "test")]
    tasks: String,
    /// Results: <out>/<experiment>/<suite>/<cell>.json; finished cells are not run again.
    #[arg(long, default_value = "results")]
    out: PathBuf,
    /// Few-shot data: the tuning data, the prompts and the normalised score's returns.
    #[arg(long, default_value = "data/fewshot")]
    data: PathBuf,
    /// The tasks' full datasets (Prompt-DT-FT-Full; default datasets, at smoke scale the few-shot data).
    #[arg(long)]
    full_data: Option<PathBuf>,
    /// <suite>/prompt-dt, <suite>/mt-orl and <suite>/diffuser (cpu and paper scale).
    #[arg(long, default_value = "data/checkpoints")]
    checkpoints: PathBuf,
    /// Cells run side by side (default: one per core), each on one thread
    /// (RAYON_NUM_THREADS, 1 unless set: the models are small enough that
    /// one thread each is fastest).
    #[arg(long)]
    jobs: Option<usize>,
}

/// One suite's share of an experiment: its tasks, the digest of the
/// checkpoints its cells are made from, how many cells it has and which of
/// them are still to run.
struct SuitePlan {
    suite: Suite,
    tasks: Vec<usize>,
    digest: Option<String>,
    cells: usize,
    todo: Vec<Cell>,
}

pub fn experiment(args: &ExperimentArgs) -> Result<(), CliError> {
    if args.seeds.is_empty() {
        return Err(CliError::Zero { what: "--seeds" });
    }
    let scale: Scale = args.scale.parse()?;
    let suites: Vec<Suite> = if args.suites.is_empty() {
        args.name.suites()
    } else {
        args.suites
            .iter()
            .map(|s| s.parse())
            .collect::<Result<_, _>>()?
    };
    if let Some(other) = suites.iter().find(|s| !args.name.suites().contains(s)) {
        let known: Vec<&str> = args.name.suites().iter().map(|s| s.name()).collect();
        return Err(CliError::Usage(format!(
            "{} runs on {}, not on {other}",
            args.name,
            known.join(", ")
        )));
    }
    let full_data = args.full_data.clone().unwrap_or_else(|| {
        if scale == Scale::Smoke {
            args.data.clone()
        } else {
            PathBuf::from("datasets")
        }
    });
    let config = ExperimentConfig {
        budget: Budget::for_scale(scale),
        data: args.data.clone(),
        full_data,
        checkpoints: args.checkpoints.clone(),
        out: args.out.clone(),
    };
    let mut plan = Vec::new();
    for &suite in &suites {
        let mut tasks = parse_tasks(suite, &args.tasks)?;
        if scale == Scale::Smoke && args.tasks == "test" {
            tasks.truncate(1);
        }
        let digest = checkpoint_digest(&args.checkpoints, suite, scale)?;
        let cells = args.name.cells(suite, &tasks, &args.seeds, &config.budget);
        let todo: Vec<_> = cells
            .iter()
            .filter(|c| !config.is_done(c, &digest))
            .cloned()
            .collect();
        plan.push(SuitePlan {
            suite,
            tasks,
            digest,
            cells: cells.len(),
            todo,
        });
    }
    let total: usize = plan.iter().map(|p| p.cells).sum();
    let todo: usize = plan.iter().map(|p| p.todo.len()).sum();
    let stale = plan
        .iter()
        .flat_map(|p| &p.todo)
        .filter(|c| config.result_path(c).is_file())
        .count();
    let stale_note = if stale > 0 {
        format!("; {stale} of the rest were made from other checkpoints and run again")
    } else {
        String::new()
    };
    println!(
        "{} at {} scale: {total} cells on {}, {} already done (under {}){stale_note}",
        args.name,
        args.scale,
        suites
            .iter()
            .map(|s| s.name())
            .collect::<Vec<_>>()
            .join(", "),
        total - todo,
        args.out.display()
    );
    let jobs = args
        .jobs
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    if jobs == 0 {
        return Err(CliError::Zero { what: "--jobs" });
    }
    // A cell runs on one thread (its products are small: one thread is
    // fastest, and cells side by side want a core each), whatever --jobs
    // is, so its numbers do not depend on it; candle's products take as
    // many threads as RAYON_NUM_THREADS says (all cores if the user did
    // not set it, as `pd` settles it at start).
    if pd_numerics::threads::settled_variables().contains(&"RAYON_NUM_THREADS") {
        // SAFETY: no other thread runs yet; the cells' and the progress bar's start below.
        unsafe { std::env::set_var("RAYON_NUM_THREADS", "1") };
    }
    let bar = progress_bar(
        total as u64,
        "cells",
        format!("{}, {jobs} at a time", args.name),
    );
    bar.set_position((total - todo) as u64);
    let mut failed = Vec::new();
    for SuitePlan {
        suite,
        tasks,
        digest,
        todo,
        ..
    } in &plan
    {
        if todo.is_empty() {
            continue;
        }
        bar.set_message(format!("{suite}: preparing its models"));
        let note = |line: &str| {
            if bar.is_hidden() {
                println!("{line}")
            } else {
                bar.set_message(line.to_string())
            }
        };
        let models = match config.suite_models(*suite, tasks, digest.clone(), &note) {
            Ok(models) => models,
            Err(e) => {
                bar.inc(todo.len() as u64);
                failed.push(format!("{suite} ({} cells not run): {e}", todo.len()));
                continue;
            }
        };
        // The models the cells make on their way, first and side by side:
        // one cell per distinct need (a cell that fails here fails again,
        // with its reason, when it runs).
        let need = |c: &Cell| {
            (
                c.prompt_len,
                (c.method == Method::PromptDiffuser && !c.zero_shot).then_some(c.generator),
            )
        };
        let mut needs: Vec<&Cell> = Vec::new();
        for cell in todo {
            if !needs.iter().any(|c| need(c) == need(cell)) {
                needs.push(cell);
            }
        }
        side_by_side(&needs, jobs, |cell| {
            let _ = config.prepare(cell, &models, &note);
        });
        let failed_cells = Mutex::new(Vec::new());
        side_by_side(todo, jobs, |cell| {
            bar.set_message(format!("{suite} {}", cell.id()));
            match config.run_cell(cell, &models, &note) {
                Ok(result) => {
                    let line = format!(
                        "{suite} {}: return {:.1}{}",
                        cell.id(),
                        result.mean_return,
                        result
                            .normalised
                            .map_or(String::new(), |n| format!(", normalised {n:.1}"))
                    );
                    if bar.is_hidden() {
                        println!("{line}")
                    } else {
                        bar.println(line)
                    }
                }
                Err(e) => failed_cells
                    .lock()
                    .unwrap_or_else(|p| p.into_inner())
                    .push(format!("{suite} {}: {e}", cell.id())),
            }
            bar.inc(1);
        });
        failed.extend(failed_cells.into_inner().unwrap_or_else(|p| p.into_inner()));
    }
    bar.finish_and_clear();
    if failed.is_empty() {
        println!(
            "{}: all {total} cells done; `pd report {}` writes the tables",
            args.name,
            args.out.display()
        );
        Ok(())
    } else {
        Err(CliError::Usage(format!(
            "{}: {} of {total} cells or suites did not run:\n  {}",
            args.name,
            failed.len(),
            failed.join("\n  ")
        )))
    }
}

/// `work` on every item of `items`, `jobs` threads taking the next one in turn.
fn side_by_side<T: Sync>(items: &[T], jobs: usize, work: impl Fn(&T) + Sync) {
    let next = AtomicUsize::new(0);
    std::thread::scope(|scope| {
        for _ in 0..jobs.min(items.len()) {
            scope.spawn(|| {
                while let Some(item) = items.get(next.fetch_add(1, Ordering::Relaxed)) {
                    work(item);
                }
            });
        }
    });
}

#[derive(Args)]
pub struct ReportArgs {
    /// The results folder of `pd experiment` (its --out).
    #[arg(default_value = "results")]
    results: PathBuf,
    /// The TrueType font of the plots' text (scripts/setup.sh fetches it).
    #[arg(long, default_value = ".cache/fonts/DejaVuSans.ttf")]
    font: PathBuf,
    /// A tuned diffuser whose reverse chain the denoising plot shows
    /// (a folder of task<III> checkpoints, or one); `none` for no plot.
    #[arg(long, default_value = "data/checkpoints/cheetah-vel/diffuser-tuned")]
    diffuser: String,
    /// The diffuser's suite and task.
    #[arg(long, default_value = "cheetah-vel")]
    diffuser_suite: String,
    /// The task (index within the suite) whose tuned checkpoint the plot runs.
    #[arg(long, default_value_t = 2)]
    diffuser_task: usize,
    /// The few-shot data its conditions, and the probe's segments, come from.
    #[arg(long, default_value = "data/fewshot")]
    data: PathBuf,
    /// <suite>/prompt-dt of the cpu- and paper-scale results (probed for whether they read their prompts).
    #[arg(long, default_value = "data/checkpoints")]
    checkpoints: PathBuf,
}

pub fn report(args: &ReportArgs) -> Result<(), CliError> {
    let diffuser = if args.diffuser == "none" {
        None
    } else {
        Some((
            args.diffuser_suite.parse()?,
            args.diffuser_task,
            PathBuf::from(&args.diffuser),
            args.data.clone(),
        ))
    };
    let path = pd_harness::report::write_report(&pd_harness::report::ReportConfig {
        results: args.results.clone(),
        font: args.font.clone(),
        diffuser,
        checkpoints: args.checkpoints.clone(),
        data: args.data.clone(),
    })?;
    println!(
        "wrote {} (plots in {})",
        path.display(),
        args.results.join("plots").display()
    );
    Ok(())
}
