//! `pd eval`'s library side: a policy backend's rollouts on a suite's test
//! tasks, batched over environments (every task × episode at once, up to the
//! protocol's batch capacity), one prompt drawn per task and seed, scored as
//! returns and as Prompt-DT's normalised score
//! 100·(R − R_random)/(R_expert − R_random) with the dataset returns of the
//! task. It runs the same library code as the runtime's in-process check, so
//! `pd launch` with the same backend, seeds and prompts gives the same
//! returns.

use std::path::PathBuf;

use pd_data::{Dataset, DatasetKey, Quality, dataset_path};
use pd_env::EnvConfig;
use pd_policy::{BackendSpec, PolicyCore};
use pd_prompt::PromptSpec;
use pd_protocol::MAX_ENVS;
use pd_sim::Suite;
use serde::Serialize;

use crate::HarnessError;
use crate::in_process::{LocalPolicy, run_local};

/// What to evaluate, where the prompts come from, and how much.
#[derive(Debug, Clone)]
pub struct EvalConfig {
    pub suite: Suite,
    pub tasks: Vec<usize>,
    pub policy: BackendSpec,
    /// Where the prompts come from; its seed is replaced by each run's.
    pub prompts: PromptSpec,
    /// Data root of the expert and random returns the score uses.
    pub data: PathBuf,
    /// Episodes per task and seed.
    pub episodes: usize,
    /// One run per seed: the resets and the prompts drawn depend on it.
    pub seeds: Vec<u64>,
    /// Threads that step the environments.
    pub env_threads: usize,
}

/// One task's results over every seed.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TaskResult {
    pub task: usize,
    pub returns: Vec<f64>,
    pub mean: f64,
    pub std: f64,
    /// The mean return of the task's expert and random datasets, where the data root has them.
    pub expert_return: Option<f64>,
    pub random_return: Option<f64>,
    pub normalised: Option<f64>,
}

/// Every task, and the average over tasks with its spread over seeds.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EvalReport {
    pub suite: Suite,
    pub backend: String,
    /// "dataset (expert)", "diffuser DIR (few-shot)", ...
    pub prompts: String,
    pub seeds: Vec<u64>,
    pub episodes: usize,
    pub tasks: Vec<TaskResult>,
    /// Per seed: the mean over tasks of the task means.
    pub per_seed: Vec<f64>,
    pub mean: f64,
    /// Population standard deviation of `per_seed`.
    pub std: f64,
    /// The mean normalised score over tasks, where every task has one.
    pub normalised: Option<f64>,
}

/// Mean and population standard deviation.
pub(crate) fn mean_std(values: &[f64]) -> (f64, f64) {
    let n = values.len().max(1) as f64;
    let mean = values.iter().sum::<f64>() / n;
    (
        mean,
        (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n).sqrt(),
    )
}

/// The median (the mean of the middle two of an even count); `values` is not empty.
pub(crate) fn median(mut values: Vec<f64>) -> f64 {
    values.sort_by(f64::total_cmp);
    (values[(values.len() - 1) / 2] + values[values.len() / 2]) / 2.0
}

/// The mean return of `task`'s `quality` dataset under `root`, if it is there.
fn dataset_return(
    config: &EvalConfig,
    task: usize,
    quality: Quality,
) -> Result<Option<f64>, HarnessError> {
    let key = DatasetKey::new(config.suite, task, quality);
    let path = dataset_path(&config.data, key);
    if !path.is_file() {
        return Ok(None);
    }
    Ok(Some(
        Dataset::load(&path, Some(key))?.metadata().returns.mean,
    ))
}

/// Runs every seed; `on_seed(done, total)` after each.
pub fn evaluate(
    config: &EvalConfig,
    on_seed: &mut dyn FnMut(usize, usize),
) -> Result<EvalReport, HarnessError> {
    if config.tasks.is_empty() || config.episodes == 0 || config.seeds.is_empty() {
        return Err(HarnessError::NothingToEvaluate);
    }
    // Environments per task: as many of the episodes as fit in one batch, the rest played one after another.
    let envs_per_task = config.episodes.min(MAX_ENVS / config.tasks.len());
    if envs_per_task == 0 {
        return Err(HarnessError::TooManyTasks {
            tasks: config.tasks.len(),
            max: MAX_ENVS,
        });
    }
    let rounds = config.episodes.div_ceil(envs_per_task) as u32;
    let batch: Vec<usize> = config
        .tasks
        .iter()
        .flat_map(|&t| std::iter::repeat_n(t, envs_per_task))
        .collect();
    let mut returns: Vec<Vec<f64>> = vec![Vec::new(); config.tasks.len()];
    let mut per_seed = Vec::new();
    for (done, &seed) in config.seeds.iter().enumerate() {
        let env = EnvConfig {
            suite: config.suite,
            tasks: batch.clone(),
            episodes: rounds,
            seed,
            completed: Vec::new(),
            threads: config.env_threads,
        };
        let core = PolicyCore::new(
            config.suite,
            batch.clone(),
            config.policy.build(config.suite)?,
        )?;
        let mut policy = LocalPolicy::from_parts(
            core,
            PromptSpec {
                seed,
                ..config.prompts.clone()
            }
            .build(),
        );
        let mut results = run_local(env, &mut policy)?;
        // The first `episodes` episodes of each task, in (episode, env) order.
        results.sort_by_key(|r| (r.episode, r.env));
        let mut seed_means = Vec::new();
        for (i, &task) in config.tasks.iter().enumerate() {
            let task_returns: Vec<f64> = results
                .iter()
                .filter(|r| r.task as usize == task)
                .take(config.episodes)
                .map(|r| f64::from(r.episode_return))
                .collect();
            seed_means.push(mean_std(&task_returns).0);
            returns[i].extend(task_returns);
        }
        per_seed.push(mean_std(&seed_means).0);
        on_seed(done + 1, config.seeds.len());
    }
    let mut tasks = Vec::new();
    for (i, &task) in config.tasks.iter().enumerate() {
        let (mean, std) = mean_std(&returns[i]);
        let expert_return = dataset_return(config, task, Quality::Expert)?;
        let random_return = dataset_return(config, task, Quality::Random)?;
        let normalised = expert_return
            .zip(random_return)
            .map(|(e, r)| 100.0 * (mean - r) / (e - r));
        tasks.push(TaskResult {
            task,
            returns: std::mem::take(&mut returns[i]),
            mean,
            std,
            expert_return,
            random_return,
            normalised,
        });
    }
    let (mean, std) = mean_std(&per_seed);
    let scores: Option<Vec<f64>> = tasks.iter().map(|t| t.normalised).collect();
    Ok(EvalReport {
        suite: config.suite,
        backend: config.policy.kind.to_string(),
        prompts: config.prompts.describe(),
        seeds: config.seeds.clone(),
        episodes: config.episodes,
        tasks,
        per_seed,
        mean,
        std,
        normalised: scores.map(|s| mean_std(&s).0),
    })
}

impl EvalReport {
    /// One line per task and the average, as text.
    pub fn table(&self) -> String {
        use std::fmt::Write;
        let mut out = format!(
            "{} with {} prompts on {}, {} episodes per task and seed, seeds {:?}\n",
            self.backend, self.prompts, self.suite, self.episodes, self.seeds
        );
        let _ = writeln!(
            out,
            "  {:<6} {:>20} {:>10} {:>10} {:>11}",
            "task", "return (mean ± std)", "expert", "random", "normalised"
        );
        let opt =
            |v: Option<f64>, digits: usize| v.map_or("-".to_string(), |v| format!("{v:.digits$}"));
        for t in &self.tasks {
            let _ = writeln!(
                out,
                "  {:<6} {:>20} {:>10} {:>10} {:>11}",
                t.task,
                format!("{:.1} ± {:.1}", t.mean, t.std),
                opt(t.expert_return, 1),
                opt(t.random_return, 1),
                opt(t.normalised, 1)
            );
        }
        let _ = writeln!(
            out,
            "  {:<6} {:>20} {:>10} {:>10} {:>11}",
            "mean",
            format!("{:.1} ± {:.1}", self.mean, self.std),
            "",
            "",
            opt(self.normalised, 1)
        );
        out
    }
}
