//! Launch files: what `pd launch` runs, declared in TOML.
//!
//! ```toml
//! suite = "cheetah-vel"        # cheetah-dir, cheetah-vel, ant-dir, ant-dir-ood, reach
//! tasks = "test"               # test, train, all, or a list such as [2, 7, 15]
//! envs_per_task = 1            # the batch: every task this many times (at most 64 in all)
//! episodes = 1                 # per environment
//! seed = 0                     # of the resets
//! pacing = "lockstep"          # or "realtime:20" (steps per second; a late answer holds the last action)
//! wait = "spin-then-block:50"  # how env and policy wait on the hot path: spin, block, yield, spin-then-block:<µs>
//! check_in_process = true      # run the same loop in one process too and compare the returns bit for bit
//! timeout_s = 600              # the whole run
//!
//! [telemetry]                  # what goes onto the run's telemetry topics
//! rollout = false              # a rollout frame per environment and step
//! latency = false              # latency samples of every hop (pd profile turns this on)
//!
//! [env]                        # every process: restart = "never" | "on-failure",
//! threads = 1                  #   max_restarts (3), backoff_ms (100, doubling per restart),
//! restart = "on-failure"       #   program (default: pd-env/pd-policy/pd-prompt next to pd),
//!                              #   args (extra arguments), cpus (the CPUs it may run on,
//!                              #   e.g. [1]; default: any)
//! [policy]
//! backend = "expert"           # random, expert, prompt-dt
//! threads = 2
//! seed = 0
//! checkpoint = "../checkpoints/cheetah-vel/prompt-dt"  # prompt-dt: a `pd train dt` folder
//!
//! [prompt]
//! backend = "dataset"          # or "diffuser"
//! quality = "expert"           # dataset: of the prompt episodes: expert, medium, random
//! data = "../data/fewshot"     # relative paths are relative to the launch file
//! checkpoint = "../data/checkpoints/cheetah-vel/diffuser-tuned"  # diffuser: a `pd train
//!                              #   diffuser` folder, or one of task<III> folders (`pd tune diffuser`)
//! condition = "few-shot"       # diffuser: few-shot (y from a few-shot episode) or target-return
//! temperature = 0.0            # diffuser: the reverse chain's β, 0 ≤ β ≤ 1 (default: each
//!                              #   checkpoint's own, the one it was tuned with)
//!
//! [viewer]                     # optional: a pd-viewer process logs the telemetry to Rerun
//! save = "../recordings/demo.rrd"  # one of: save (an .rrd file, relative to the launch file),
//!                              #   spawn = true (a native viewer), connect = "rerun+http://…/proxy",
//!                              #   serve_web = true (the web viewer on 127.0.0.1:9090)
//! ```
//!
//! A viewer turns `telemetry.rollout` on. It is started first, and the run
//! waits (at most [`crate::supervise::VIEWER_READY`]) until it listens; its
//! death never stops the run (`restart` defaults to "never" there).
//!
//! [`LaunchPlan::load`] reads and checks a file; every error names the file,
//! the field, the value and what was expected.

use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::time::Duration;

use pd_data::{DatasetKey, Quality};
use pd_env::{EnvConfig, Pacing};
use pd_policy::{BackendKind, BackendSpec};
use pd_prompt::{Condition, PromptSource, PromptSpec, diffuser_dir};
use pd_protocol::{MAX_ENVS, RunId, WaitStrategy};
use pd_sim::Suite;
use serde::Deserialize;

use crate::LaunchError;

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct LaunchFile {
    suite: String,
    #[serde(default)]
    tasks: Option<TaskList>,
    #[serde(default = "one")]
    envs_per_task: usize,
    #[serde(default = "one_u32")]
    episodes: u32,
    #[serde(default)]
    seed: u64,
    #[serde(default = "lockstep")]
    pacing: String,
    #[serde(default = "hot_path")]
    wait: String,
    #[serde(default)]
    check_in_process: bool,
    #[serde(default = "default_timeout")]
    timeout_s: u64,
    #[serde(default)]
    telemetry: Telemetry,
    #[serde(default)]
    env: ProcessSection,
    #[serde(default)]
    policy: ProcessSection,
    #[serde(default)]
    prompt: ProcessSection,
    #[serde(default)]
    viewer: Option<ViewerSection>,
}

/// The `[viewer]` section.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ViewerSection {
    save: Option<PathBuf>,
    #[serde(default)]
    spawn: bool,
    connect: Option<String>,
    #[serde(default)]
    serve_web: bool,
    #[serde(default = "never")]
    restart: Restart,
    #[serde(default = "three")]
    max_restarts: u32,
    #[serde(default = "hundred")]
    backoff_ms: u64,
    program: Option<PathBuf>,
    #[serde(default)]
    args: Vec<String>,
    cpus: Option<Vec<usize>>,
}

#[derive(Debug, Deserialize)]
#[serde(untagged)]
enum TaskList {
    Named(String),
    Indices(Vec<usize>),
}

/// What goes onto the run's telemetry topics.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Telemetry {
    #[serde(default)]
    pub rollout: bool,
    #[serde(default)]
    pub latency: bool,
}

/// One `[env]`, `[policy]` or `[prompt]` section: the fields of all three,
/// so that unknown names are refused (serde cannot refuse them across a
/// flattened struct); [`ProcessSection::refuse`] refuses the ones that belong
/// to another section.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ProcessSection {
    threads: Option<usize>,
    backend: Option<String>,
    seed: Option<u64>,
    quality: Option<String>,
    data: Option<PathBuf>,
    checkpoint: Option<PathBuf>,
    condition: Option<String>,
    temperature: Option<f64>,
    #[serde(default)]
    restart: Restart,
    #[serde(default = "three")]
    max_restarts: u32,
    #[serde(default = "hundred")]
    backoff_ms: u64,
    program: Option<PathBuf>,
    #[serde(default)]
    args: Vec<String>,
    cpus: Option<Vec<usize>>,
}

/// A section the file leaves out: every field at its default.
impl Default for ProcessSection {
    fn default() -> Self {
        toml::from_str("").expect("every field of a section has a default")
    }
}

impl ProcessSection {
    fn refuse(
        &self,
        file: &Path,
        section: &'static str,
        fields: &[&'static str],
    ) -> Result<(), LaunchError> {
        let given = |name: &str| match name {
            "threads" => self.threads.is_some(),
            "backend" => self.backend.is_some(),
            "seed" => self.seed.is_some(),
            "quality" => self.quality.is_some(),
            "checkpoint" => self.checkpoint.is_some(),
            "condition" => self.condition.is_some(),
            "temperature" => self.temperature.is_some(),
            _ => self.data.is_some(),
        };
        match fields.iter().find(|f| given(f)) {
            Some(name) => Err(LaunchError::Field {
                path: file.to_path_buf(),
                field: section,
                value: (*name).to_string(),
                expected: format!(
                    "no {name} in [{section}]: see `pd launch --help` for which section takes it"
                ),
            }),
            None => Ok(()),
        }
    }
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
enum Restart {
    Never,
    #[default]
    OnFailure,
}

fn never() -> Restart {
    Restart::Never
}
fn one() -> usize {
    1
}
fn one_u32() -> u32 {
    1
}
fn three() -> u32 {
    3
}
fn hundred() -> u64 {
    100
}
fn default_timeout() -> u64 {
    600
}
fn lockstep() -> String {
    "lockstep".into()
}
fn hot_path() -> String {
    WaitStrategy::HOT_PATH.to_string()
}

/// What to do when a process dies before the run is over.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RestartPolicy {
    /// Stop the run and report the failure.
    Never,
    /// Start it again, at most `max_restarts` times, after `backoff` (doubling per restart).
    OnFailure {
        max_restarts: u32,
        backoff: Duration,
    },
}

/// One process of a run.
#[derive(Debug, Clone, PartialEq)]
pub struct ProcessPlan {
    /// env, policy or prompt.
    pub name: &'static str,
    pub program: PathBuf,
    /// Its arguments (the env's `--completed` is added at each start).
    pub args: Vec<String>,
    pub restart: RestartPolicy,
    /// Whether the run stops when it dies for good (all but the viewer).
    pub essential: bool,
    /// The CPUs it may run on (its affinity); empty: any. Env and policy on
    /// one CPU with the `yield` wait hand the core to each other on every
    /// hop, with no wake-up between cores (docs/runtime.md, "Latency").
    pub cpus: Vec<usize>,
}

/// A checked launch file.
#[derive(Debug, Clone)]
pub struct LaunchPlan {
    pub file: PathBuf,
    pub run_id: RunId,
    pub suite: Suite,
    /// The task of each environment.
    pub tasks: Vec<usize>,
    pub episodes: u32,
    pub seed: u64,
    pub pacing: Pacing,
    pub wait: WaitStrategy,
    pub check_in_process: bool,
    pub timeout: Duration,
    pub telemetry: Telemetry,
    pub env_threads: usize,
    pub policy: BackendSpec,
    pub prompt: PromptSpec,
    /// The viewer's output flags (`--save FILE`, `--spawn`, `--connect URL`
    /// or `--serve-web`), when the run has a viewer.
    pub viewer: Option<Vec<String>>,
    /// In start order: the viewer (if any), prompt, policy, env.
    pub processes: Vec<ProcessPlan>,
}

impl LaunchPlan {
    /// Reads and checks `file`; the run id is the file's name and this process's id.
    pub fn load(file: &Path) -> Result<LaunchPlan, LaunchError> {
        let text = std::fs::read_to_string(file).map_err(|source| LaunchError::Read {
            path: file.to_path_buf(),
            source,
        })?;
        let parsed: LaunchFile = toml::from_str(&text).map_err(|e| LaunchError::Parse {
            path: file.to_path_buf(),
            message: e.to_string(),
        })?;
        LaunchPlan::from_file(file, parsed)
    }

    fn from_file(file: &Path, f: LaunchFile) -> Result<LaunchPlan, LaunchError> {
        let field = |field: &'static str, value: &dyn std::fmt::Display, expected: String| {
            LaunchError::Field {
                path: file.to_path_buf(),
                field,
                value: value.to_string(),
                expected,
            }
        };
        let suite = Suite::from_str(&f.suite).map_err(|_| {
            field(
                "suite",
                &f.suite,
                format!("one of {}", Suite::ALL.map(Suite::name).join(", ")),
            )
        })?;
        let task_list = match &f.tasks {
            None => suite.test_tasks(),
            Some(TaskList::Named(name)) => match name.as_str() {
                "test" => suite.test_tasks(),
                "train" => suite.train_tasks(),
                "all" => (0..suite.info().num_tasks).collect(),
                _ => {
                    return Err(field(
                        "tasks",
                        name,
                        "test, train, all or a list of task indices like [2, 7]".into(),
                    ));
                }
            },
            Some(TaskList::Indices(list)) => list.clone(),
        };
        let num_tasks = suite.info().num_tasks;
        if task_list.is_empty() {
            return Err(field("tasks", &"[]", "at least one task".into()));
        }
        if let Some(bad) = task_list.iter().find(|&&t| t >= num_tasks) {
            return Err(field(
                "tasks",
                bad,
                format!("a task index of {suite} (0 to {})", num_tasks - 1),
            ));
        }
        let envs = task_list.len() * f.envs_per_task;
        if f.envs_per_task == 0 || envs > MAX_ENVS {
            return Err(field(
                "envs_per_task",
                &f.envs_per_task,
                format!(
                    "1 to {} ({} tasks; at most {MAX_ENVS} environments in a batch)",
                    MAX_ENVS / task_list.len().max(1),
                    task_list.len()
                ),
            ));
        }
        let tasks: Vec<usize> = task_list
            .iter()
            .flat_map(|&t| std::iter::repeat_n(t, f.envs_per_task))
            .collect();
        if f.episodes == 0 {
            return Err(field("episodes", &0, "at least 1".into()));
        }
        let pacing = Pacing::from_str(&f.pacing).map_err(|_| {
            field(
                "pacing",
                &f.pacing,
                "lockstep or realtime:<steps per second>, e.g. realtime:20".into(),
            )
        })?;
        let wait = WaitStrategy::from_str(&f.wait).map_err(|_| {
            field(
                "wait",
                &f.wait,
                "spin, block, yield or spin-then-block:<µs>, e.g. spin-then-block:50".into(),
            )
        })?;
        if f.timeout_s == 0 {
            return Err(field("timeout_s", &0, "at least 1 (seconds)".into()));
        }
        f.env.refuse(
            file,
            "env",
            &[
                "backend",
                "seed",
                "quality",
                "data",
                "checkpoint",
                "condition",
                "temperature",
            ],
        )?;
        f.policy.refuse(
            file,
            "policy",
            &["quality", "data", "condition", "temperature"],
        )?;
        f.prompt.refuse(file, "prompt", &["threads"])?;
        let env_threads = f.env.threads.unwrap_or(1);
        let policy_threads = f.policy.threads.unwrap_or(1);
        for (name, threads) in [
            ("env.threads", env_threads),
            ("policy.threads", policy_threads),
        ] {
            if threads == 0 {
                return Err(field(name, &0, "at least 1".into()));
            }
        }
        let backend = f.policy.backend.as_deref().unwrap_or("random");
        let policy_backend = BackendKind::from_str(backend).map_err(|_| {
            field(
                "policy.backend",
                &backend,
                "random, expert or prompt-dt".into(),
            )
        })?;
        let sac = pd_experts::expert_policy_path(suite);
        if policy_backend == BackendKind::Expert
            && matches!(suite, Suite::AntDir | Suite::AntDirOod)
            && !sac.is_file()
        {
            return Err(field(
                "policy.backend",
                &backend,
                format!(
                    "random, or expert once the ant's trained expert is at {} (`pd expert train --suite {suite} --install` makes it)",
                    sac.display()
                ),
            ));
        }
        let folder = file.parent().unwrap_or(Path::new("."));
        let checkpoint = f.policy.checkpoint.as_ref().map(|c| folder.join(c));
        match (&checkpoint, policy_backend) {
            (None, BackendKind::PromptDt) => {
                return Err(field(
                    "policy.checkpoint",
                    &"(none)",
                    "a checkpoint folder for the prompt-dt backend (one `pd train dt` wrote)"
                        .into(),
                ));
            }
            (Some(dir), BackendKind::PromptDt) => {
                pd_model::load_checkpoint(dir, suite).map_err(|e| {
                    field(
                        "policy.checkpoint",
                        &dir.display(),
                        format!("a {suite} checkpoint folder: {e}"),
                    )
                })?;
            }
            (Some(dir), _) => {
                return Err(field(
                    "policy.checkpoint",
                    &dir.display(),
                    format!(
                        "no checkpoint for the {policy_backend} backend (only prompt-dt takes one)"
                    ),
                ));
            }
            (None, _) => {}
        }
        let policy = BackendSpec {
            checkpoint,
            ..BackendSpec::new(policy_backend, f.policy.seed.unwrap_or(0), policy_threads)
        };
        let prompt = prompt_spec(file, &f.prompt, folder, suite, &task_list)?;
        let viewer = match &f.viewer {
            Some(v) => Some(viewer_output(file, v, folder)?),
            None => None,
        };
        let run_id = run_id_for(file, None);
        let mut plan = LaunchPlan {
            file: file.to_path_buf(),
            run_id,
            suite,
            tasks,
            episodes: f.episodes,
            seed: f.seed,
            pacing,
            wait,
            check_in_process: f.check_in_process,
            timeout: Duration::from_secs(f.timeout_s),
            telemetry: f.telemetry,
            env_threads,
            policy,
            prompt,
            viewer,
            processes: Vec::new(),
        };
        if let Some(v) = &f.viewer {
            let section = ProcessSection {
                restart: v.restart,
                max_restarts: v.max_restarts,
                backoff_ms: v.backoff_ms,
                program: v.program.clone(),
                args: v.args.clone(),
                cpus: v.cpus.clone(),
                ..ProcessSection::default()
            };
            plan.processes.push(ProcessPlan {
                essential: false,
                ..process(file, "viewer", &section, folder)?
            });
        }
        plan.processes.extend([
            process(file, "prompt", &f.prompt, folder)?,
            process(file, "policy", &f.policy, folder)?,
            process(file, "env", &f.env, folder)?,
        ]);
        Ok(plan)
    }

    /// The same plan with its viewer recording to `output` (pd-viewer's
    /// output flags, e.g. `["--save", "run.rrd"]`), or with no viewer (`None`).
    pub fn with_viewer(&self, output: Option<Vec<String>>) -> Result<LaunchPlan, LaunchError> {
        let mut plan = self.clone();
        plan.processes.retain(|p| p.name != "viewer");
        if output.is_some() {
            let existing = self.processes.iter().find(|p| p.name == "viewer").cloned();
            let viewer = match existing {
                Some(v) => v,
                None => ProcessPlan {
                    essential: false,
                    restart: RestartPolicy::Never,
                    ..process(
                        &self.file,
                        "viewer",
                        &ProcessSection::default(),
                        Path::new("."),
                    )?
                },
            };
            plan.processes.insert(0, viewer);
        }
        plan.viewer = output;
        Ok(plan)
    }

    /// The plan for the `index`-th of several runs of one file by one
    /// launcher (`pd profile`), with its own run id, the wait strategy
    /// `wait` and latency samples on.
    pub fn profiled(&self, index: usize, wait: WaitStrategy) -> LaunchPlan {
        LaunchPlan {
            run_id: run_id_for(&self.file, Some(index)),
            wait,
            telemetry: Telemetry {
                latency: true,
                ..self.telemetry
            },
            ..self.clone()
        }
    }

    /// The environments' configuration, resuming after `completed` episodes per env.
    pub fn env_config(&self, completed: Vec<u32>) -> EnvConfig {
        EnvConfig {
            suite: self.suite,
            tasks: self.tasks.clone(),
            episodes: self.episodes,
            seed: self.seed,
            completed,
            threads: self.env_threads,
        }
    }

    /// The command line of `process`, the env resuming after `completed` episodes per env.
    pub fn arguments(&self, process: &ProcessPlan, completed: &[u32]) -> Vec<String> {
        let list = |values: &mut dyn Iterator<Item = String>| values.collect::<Vec<_>>().join(",");
        // pd-viewer's recording is its `record` subcommand.
        let mut args = if process.name == "viewer" {
            vec!["record".to_string()]
        } else {
            Vec::new()
        };
        args.extend(["--run".to_string(), self.run_id.to_string()]);
        let mut flag = |name: &str, value: String| {
            args.push(format!("--{name}"));
            args.push(value);
        };
        match process.name {
            "viewer" => {
                flag("suite", self.suite.to_string());
                flag("tasks", list(&mut self.tasks.iter().map(usize::to_string)));
                // What the run will not publish: the viewer's layout says so in those tabs.
                if !matches!(self.prompt.source, PromptSource::Diffuser { .. }) {
                    args.push("--no-denoising".into());
                }
                if !self.telemetry.latency {
                    args.push("--no-latency".into());
                }
                args.extend(self.viewer.iter().flatten().cloned());
            }
            "env" => {
                flag("suite", self.suite.to_string());
                flag("tasks", list(&mut self.tasks.iter().map(usize::to_string)));
                flag("episodes", self.episodes.to_string());
                flag("seed", self.seed.to_string());
                flag("pacing", self.pacing.to_string());
                flag("wait", self.wait.to_string());
                flag("threads", self.env_threads.to_string());
                if completed.iter().any(|&c| c > 0) {
                    flag("completed", list(&mut completed.iter().map(u32::to_string)));
                }
            }
            "policy" => {
                flag("suite", self.suite.to_string());
                flag("tasks", list(&mut self.tasks.iter().map(usize::to_string)));
                flag("backend", self.policy.kind.to_string());
                flag("seed", self.policy.seed.to_string());
                flag("threads", self.policy.threads.to_string());
                if let Some(dir) = &self.policy.checkpoint {
                    flag("checkpoint", dir.display().to_string());
                }
                flag("wait", self.wait.to_string());
            }
            _ => {
                flag("data", self.prompt.data.display().to_string());
                flag("seed", self.prompt.seed.to_string());
                match &self.prompt.source {
                    PromptSource::Dataset => flag("quality", self.prompt.quality.to_string()),
                    PromptSource::Diffuser {
                        checkpoint,
                        condition,
                        temperature,
                    } => {
                        flag("backend", "diffuser".into());
                        flag("checkpoint", checkpoint.display().to_string());
                        flag("condition", condition.to_string());
                        if let Some(t) = temperature {
                            flag("temperature", t.to_string());
                        }
                    }
                    PromptSource::Tuned { dir } => {
                        flag("backend", "tuned".into());
                        flag("checkpoint", dir.display().to_string());
                    }
                }
            }
        }
        if self.telemetry.latency && process.name != "viewer" {
            args.push("--latency".into());
        }
        if (self.telemetry.rollout || self.viewer.is_some()) && process.name == "env" {
            args.push("--rollout".into());
        }
        args.extend(process.args.iter().cloned());
        args
    }
}

/// The `[prompt]` section, checked: the data files the prompts (or the
/// diffuser's conditions) come from exist for every task, and a diffuser
/// checkpoint loads for each.
fn prompt_spec(
    file: &Path,
    section: &ProcessSection,
    folder: &Path,
    suite: Suite,
    tasks: &[usize],
) -> Result<PromptSpec, LaunchError> {
    let field =
        |name: &'static str, value: &dyn std::fmt::Display, expected: String| LaunchError::Field {
            path: file.to_path_buf(),
            field: name,
            value: value.to_string(),
            expected,
        };
    let backend = section.backend.as_deref().unwrap_or("dataset");
    let data = folder.join(
        section
            .data
            .clone()
            .unwrap_or_else(|| PathBuf::from("../data/fewshot")),
    );
    let seed = section.seed.unwrap_or(0);
    if matches!(backend, "dataset" | "tuned")
        && (section.condition.is_some() || section.temperature.is_some())
    {
        return Err(field(
            "prompt.backend",
            &backend,
            "diffuser, to take a condition or a temperature".into(),
        ));
    }
    let (source, quality) = match backend {
        "dataset" => {
            if section.checkpoint.is_some() {
                return Err(field(
                    "prompt.backend",
                    &backend,
                    "diffuser or tuned, to take a checkpoint".into(),
                ));
            }
            let quality = section.quality.as_deref().unwrap_or("expert");
            (
                PromptSource::Dataset,
                Quality::from_str(quality).map_err(|_| {
                    field(
                        "prompt.quality",
                        &quality,
                        "expert, medium or random".into(),
                    )
                })?,
            )
        }
        "diffuser" => {
            if section.quality.is_some() {
                return Err(field(
                    "prompt.quality",
                    &section.quality.as_deref().unwrap_or_default(),
                    "none for the diffuser: its conditions come from the expert few-shot data"
                        .into(),
                ));
            }
            let dir = folder.join(section.checkpoint.clone().ok_or_else(|| field("prompt.checkpoint", &"(none)", "a diffuser checkpoint folder (`pd train diffuser` or `pd tune diffuser` wrote it)".into()))?);
            for &task in tasks {
                let task_dir = diffuser_dir(&dir, task);
                pd_model::read_diffuser_config(&task_dir, suite).map_err(|e| {
                    field(
                        "prompt.checkpoint",
                        &dir.display(),
                        format!("a diffuser for task {task} at {}: {e}", task_dir.display()),
                    )
                })?;
            }
            let condition = section.condition.as_deref().unwrap_or("few-shot");
            let condition = Condition::from_str(condition)
                .map_err(|e| field("prompt.condition", &condition, e))?;
            if let Some(t) = section.temperature {
                pd_model::prompt_diffuser::check_temperature(t)
                    .map_err(|e| field("prompt.temperature", &t, e.to_string()))?;
            }
            (
                PromptSource::Diffuser {
                    checkpoint: dir,
                    condition,
                    temperature: section.temperature,
                },
                Quality::Expert,
            )
        }
        "tuned" => {
            let dir = folder.join(section.checkpoint.clone().ok_or_else(|| {
                field(
                    "prompt.checkpoint",
                    &"(none)",
                    "a folder of tuned prompts (`pd experiment` wrote them)".into(),
                )
            })?);
            for &task in tasks {
                let task_dir = pd_prompt::task_dir(&dir, task, pd_model::baselines::PROMPT_FILE);
                pd_model::baselines::TunedPrompt::load(&task_dir, suite, task).map_err(|e| {
                    field(
                        "prompt.checkpoint",
                        &dir.display(),
                        format!(
                            "a tuned prompt for task {task} at {}: {e}",
                            task_dir.display()
                        ),
                    )
                })?;
            }
            (PromptSource::Tuned { dir }, Quality::Expert)
        }
        _ => {
            return Err(field(
                "prompt.backend",
                &backend,
                "dataset, diffuser or tuned".into(),
            ));
        }
    };
    if let Some(&task) = tasks
        .iter()
        .find(|&&t| !pd_data::dataset_path(&data, DatasetKey::new(suite, t, quality)).is_file())
    {
        let key = DatasetKey::new(suite, task, quality);
        return Err(field(
            "prompt.data",
            &data.display(),
            format!(
                "a data root holding {} for the prompts of task {task} (relative paths start at the launch file's folder; make the file with `{} --out DIR`)",
                pd_data::dataset_path(Path::new(""), key).display(),
                key.collect_command()
            ),
        ));
    }
    Ok(PromptSpec {
        source,
        data,
        quality,
        seed,
    })
}

/// `<file stem>-<pid>[-<index>]`, cut to the characters and length a run id
/// allows, so two launches of one file at once get two runs.
fn run_id_for(file: &Path, index: Option<usize>) -> RunId {
    let stem = file.file_stem().and_then(|s| s.to_str()).unwrap_or("run");
    let pid = std::process::id();
    let clean: String = stem
        .to_lowercase()
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' || c == '_' {
                c
            } else {
                '-'
            }
        })
        .collect();
    let suffix = match index {
        Some(i) => format!("-{pid}-{i}"),
        None => format!("-{pid}"),
    };
    let keep = pd_protocol::names::MAX_RUN_ID_LEN - suffix.len();
    let head: String = clean
        .trim_start_matches(['-', '_'])
        .chars()
        .take(keep)
        .collect();
    RunId::new(&format!(
        "{}{suffix}",
        if head.is_empty() { "run" } else { &head }
    ))
    .unwrap_or_else(|_| RunId::new(&format!("run{suffix}")).expect("run-<pid> is a valid run id"))
}

fn process(
    file: &Path,
    name: &'static str,
    s: &ProcessSection,
    folder: &Path,
) -> Result<ProcessPlan, LaunchError> {
    let cpus = s.cpus.clone().unwrap_or_default();
    // SAFETY: sysconf only reads a system setting.
    let online = unsafe { libc::sysconf(libc::_SC_NPROCESSORS_ONLN) }.max(1) as usize;
    let out_of_range = cpus
        .iter()
        .find(|&&c| c >= online.min(libc::CPU_SETSIZE as usize));
    if s.cpus.as_ref().is_some_and(Vec::is_empty) || out_of_range.is_some() {
        let field = match name {
            "env" => "env.cpus",
            "policy" => "policy.cpus",
            "prompt" => "prompt.cpus",
            _ => "viewer.cpus",
        };
        return Err(LaunchError::Field {
            path: file.to_path_buf(),
            field,
            value: format!("{cpus:?}"),
            expected: format!(
                "a non-empty list of CPU indices of this machine (0 to {}), or no cpus field to run on any",
                online - 1
            ),
        });
    }
    let restart = match s.restart {
        Restart::Never => RestartPolicy::Never,
        Restart::OnFailure => RestartPolicy::OnFailure {
            max_restarts: s.max_restarts,
            backoff: Duration::from_millis(s.backoff_ms),
        },
    };
    let program = match &s.program {
        Some(program) => folder.join(program),
        None => crate::service_binary(&format!("pd-{name}"))?,
    };
    Ok(ProcessPlan {
        name,
        program,
        args: s.args.clone(),
        restart,
        essential: true,
        cpus,
    })
}

/// The `[viewer]` section's output as pd-viewer's flags: exactly one of
/// save, spawn, connect and serve_web.
fn viewer_output(
    file: &Path,
    v: &ViewerSection,
    folder: &Path,
) -> Result<Vec<String>, LaunchError> {
    let mut outputs = Vec::new();
    if let Some(save) = &v.save {
        if save.extension().is_none_or(|e| e != "rrd") {
            return Err(LaunchError::Field {
                path: file.to_path_buf(),
                field: "viewer.save",
                value: save.display().to_string(),
                expected: "a file name ending in .rrd".into(),
            });
        }
        outputs.push(vec![
            "--save".to_string(),
            folder.join(save).display().to_string(),
        ]);
    }
    if v.spawn {
        outputs.push(vec!["--spawn".to_string()]);
    }
    if let Some(url) = &v.connect {
        outputs.push(vec!["--connect".to_string(), url.clone()]);
    }
    if v.serve_web {
        outputs.push(vec!["--serve-web".to_string()]);
    }
    match outputs.len() {
        1 => Ok(outputs.remove(0)),
        n => Err(LaunchError::Field {
            path: file.to_path_buf(),
            field: "viewer",
            value: format!("{n} outputs"),
            expected: "exactly one of save = \"FILE.rrd\", spawn = true, connect = \"URL\", serve_web = true".into(),
        }),
    }
}
