//! `pd experiment`'s library side: each of the paper's experiments as a
//! grid of cells (method × suite × test task × seed, and the experiment's
//! own variable), each cell tuned on its task's data where the method tunes
//! anything, then rolled out with [`evaluate`]; its raw result is one JSON
//! file, so a finished cell is never run again.
//!
//! Every method runs on the same frozen Prompt-DT of the suite. The models
//! a suite's cells share (the Prompt-DT, the MT-ORL network and the
//! pre-trained diffuser) come from the checkpoint root at `cpu` and
//! `paper` scale; at `smoke` scale they are trained in seconds from the
//! few-shot data, so the smoke runs need nothing but the committed data.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use pd_data::{Dataset, DatasetKey, PROMPT_LEN, Quality, SuiteManifest, dataset_path};
use pd_model::baselines::{
    TuneReport, TuneSettings, adaptor, first_and_final, parameter_count, prompt_dt_ft,
    prompt_tuning_dt, soft_prompt,
};
use pd_model::{
    DiffuserData, DiffuserEvent, DiffuserTrainConfig, DiffuserTrainer, DtTrainConfig, FrozenPlm,
    GeneratorKind, Guidance, Scale, Stage, read_dt_config, run_diffuser_training, with_prompt_len,
};
use pd_policy::{BackendKind, BackendSpec};
use pd_prompt::{Condition, PromptSource, PromptSpec};
use pd_sim::Suite;
use serde::{Deserialize, Serialize};

use crate::{EvalConfig, HarnessError, MissingCheckpoint, evaluate};

/// The methods of the paper's Table 1, in its column order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Method {
    PromptDtRandom,
    PromptDtExpert,
    MtOrl,
    SoftPrompt,
    Adaptor,
    PromptDtFt,
    PromptTuningDt,
    PromptDiffuser,
    PromptDtFtFull,
}

impl Method {
    pub const ALL: [Method; 9] = [
        Method::PromptDtRandom,
        Method::PromptDtExpert,
        Method::MtOrl,
        Method::SoftPrompt,
        Method::Adaptor,
        Method::PromptDtFt,
        Method::PromptTuningDt,
        Method::PromptDiffuser,
        Method::PromptDtFtFull,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Method::PromptDtRandom => "prompt-dt-random",
            Method::PromptDtExpert => "prompt-dt-expert",
            Method::MtOrl => "mt-orl",
            Method::SoftPrompt => soft_prompt::METHOD,
            Method::Adaptor => adaptor::METHOD,
            Method::PromptDtFt => prompt_dt_ft::METHOD,
            Method::PromptTuningDt => prompt_tuning_dt::METHOD,
            Method::PromptDiffuser => "prompt-diffuser",
            Method::PromptDtFtFull => prompt_dt_ft::METHOD_FULL,
        }
    }

    /// The paper's name for it.
    pub fn label(self) -> &'static str {
        match self {
            Method::PromptDtRandom => "Prompt-DT-Random",
            Method::PromptDtExpert => "Prompt-DT-Expert",
            Method::MtOrl => "MT-ORL",
            Method::SoftPrompt => "Soft Prompt",
            Method::Adaptor => "Adaptor",
            Method::PromptDtFt => "Prompt-DT-FT",
            Method::PromptTuningDt => "Prompt-Tuning DT",
            Method::PromptDiffuser => "Prompt Diffuser",
            Method::PromptDtFtFull => "Prompt-DT-FT-Full",
        }
    }

    /// The parameter-efficient tuning methods the paper ranks Prompt Diffuser against.
    pub fn parameter_efficient(self) -> bool {
        matches!(
            self,
            Method::SoftPrompt | Method::Adaptor | Method::PromptTuningDt
        )
    }
}

/// The experiments `pd experiment` runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Experiment {
    /// Every method on the four suites' test tasks (the paper's Table 1).
    Table1,
    /// Cheetah-vel: prompt initialisation × tuning-data quality, Prompt-Tuning DT against Prompt Diffuser (Table 2).
    Table2,
    /// The four update variants of the diffuser's guidance (Figure 4).
    Guidance,
    /// Ant-dir's out-of-distribution tasks, few-shot and zero-shot (Table 3).
    Ood,
    /// λ, the weight of the PLM's gradient, on cheetah-vel.
    Lambda,
    /// The prompt generator: the diffusion model against a VAE of about the same size, trained the same way.
    Generator,
    /// K*, the prompt's length (2, 5, 10, 40): Prompt-DT with expert prompts against Prompt Diffuser, the same frozen weights read with K* tokens.
    PromptLength,
    /// How long the diffuser is tuned (1, 5 and 20 times the scale's steps; 20 is the paper's 2 000 at `cpu` scale): `dm` and `projected` against Prompt-DT's expert prompts, on cheetah-vel; at the longest length `projected` also at the sweep's largest λ.
    TuningLength,
}

impl Experiment {
    pub const ALL: [Experiment; 8] = [
        Experiment::Table1,
        Experiment::Table2,
        Experiment::Guidance,
        Experiment::Ood,
        Experiment::Lambda,
        Experiment::Generator,
        Experiment::PromptLength,
        Experiment::TuningLength,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Experiment::Table1 => "table1",
            Experiment::Table2 => "table2",
            Experiment::Guidance => "guidance",
            Experiment::Ood => "ood",
            Experiment::Lambda => "lambda",
            Experiment::Generator => "generator",
            Experiment::PromptLength => "prompt-length",
            Experiment::TuningLength => "tuning-length",
        }
    }

    /// The suites it runs on.
    pub fn suites(self) -> Vec<Suite> {
        match self {
            Experiment::Table1 | Experiment::Guidance | Experiment::Generator => vec![
                Suite::CheetahDir,
                Suite::CheetahVel,
                Suite::AntDir,
                Suite::Reach,
            ],
            Experiment::Table2 | Experiment::Lambda | Experiment::TuningLength => {
                vec![Suite::CheetahVel]
            }
            Experiment::Ood => vec![Suite::AntDirOod],
            // The paper's suite, and cheetah-vel, whose data every experiment here has.
            Experiment::PromptLength => vec![Suite::AntDirOod, Suite::CheetahVel],
        }
    }

    /// The λ values of the sweep.
    pub const LAMBDAS: [f64; 5] = [0.0, 0.5, 1.0, 2.0, 5.0];

    /// The prompt lengths K* of the prompt-length ablation (the paper's).
    pub const PROMPT_LENGTHS: [usize; 4] = [2, 5, 10, 40];

    /// The tuning lengths of the tuning-length ablation, in multiples of the budget's tuning steps.
    pub const TUNING_FACTORS: [usize; 3] = [1, 5, 20];

    /// The tuning-length ablation's second λ for `projected`, at its longest
    /// length only: the sweep's largest (the paper's upper bound), where the
    /// PLM's gradient weighs most against the diffusion loss's pull towards
    /// the few-shot prompts themselves.
    pub const TUNING_LAMBDA: f64 = Experiment::LAMBDAS[Experiment::LAMBDAS.len() - 1];

    /// The tuning-length ablation's longest tuning under `budget`.
    pub fn longest_tuning(budget: &Budget) -> usize {
        Experiment::TUNING_FACTORS[Experiment::TUNING_FACTORS.len() - 1] * budget.tune_steps
    }

    /// Its cells on `suite`'s `tasks` for `seeds`, under `budget`.
    pub fn cells(self, suite: Suite, tasks: &[usize], seeds: &[u64], budget: &Budget) -> Vec<Cell> {
        let base = |method: Method, task: usize, seed: u64| Cell {
            experiment: self,
            suite,
            method,
            task,
            seed,
            init: Quality::Expert,
            data: Quality::Expert,
            guidance: Guidance::Projected,
            lambda: 1.0,
            zero_shot: false,
            generator: GeneratorKind::Diffusion,
            prompt_len: PROMPT_LEN,
            tune_steps: None,
        };
        let mut cells = Vec::new();
        for &task in tasks {
            for &seed in seeds {
                let cell = |method| base(method, task, seed);
                match self {
                    Experiment::Table1 => cells.extend(Method::ALL.map(cell)),
                    Experiment::Table2 => {
                        for method in [Method::PromptTuningDt, Method::PromptDiffuser] {
                            for init in Quality::ALL {
                                cells.extend(Quality::ALL.map(|data| Cell {
                                    init,
                                    data,
                                    ..cell(method)
                                }));
                            }
                        }
                    }
                    Experiment::Guidance => cells.extend(Guidance::ALL.map(|guidance| Cell {
                        guidance,
                        ..cell(Method::PromptDiffuser)
                    })),
                    Experiment::Ood => {
                        cells.extend(
                            [
                                Method::PromptDtExpert,
                                Method::PromptTuningDt,
                                Method::PromptDiffuser,
                            ]
                            .map(cell),
                        );
                        cells.push(Cell {
                            zero_shot: true,
                            ..cell(Method::PromptDiffuser)
                        });
                    }
                    Experiment::Lambda => cells.extend(Experiment::LAMBDAS.map(|lambda| Cell {
                        lambda,
                        ..cell(Method::PromptDiffuser)
                    })),
                    Experiment::Generator => {
                        cells.extend(GeneratorKind::ALL.map(|generator| Cell {
                            generator,
                            ..cell(Method::PromptDiffuser)
                        }))
                    }
                    Experiment::PromptLength => {
                        for prompt_len in Experiment::PROMPT_LENGTHS {
                            cells.extend([Method::PromptDtExpert, Method::PromptDiffuser].map(
                                |method| Cell {
                                    prompt_len,
                                    ..cell(method)
                                },
                            ));
                        }
                    }
                    Experiment::TuningLength => {
                        cells.push(cell(Method::PromptDtExpert));
                        for factor in Experiment::TUNING_FACTORS {
                            let tune_steps = Some(factor * budget.tune_steps);
                            cells.extend([Guidance::Dm, Guidance::Projected].map(|guidance| {
                                Cell {
                                    guidance,
                                    tune_steps,
                                    ..cell(Method::PromptDiffuser)
                                }
                            }));
                        }
                        cells.push(Cell {
                            lambda: Experiment::TUNING_LAMBDA,
                            tune_steps: Some(Experiment::longest_tuning(budget)),
                            ..cell(Method::PromptDiffuser)
                        });
                    }
                }
            }
        }
        // The longest tuning costs 20 times the shortest: a run stopped
        // part-way leaves the shorter lengths done on every task and seed,
        // and within a length the method (`projected`, at λ = 1 first) before its ablation.
        cells.sort_by_key(|c| {
            (
                c.tune_steps,
                c.guidance != Guidance::Projected,
                c.lambda != 1.0,
            )
        });
        cells
    }
}

impl std::fmt::Display for Experiment {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Experiment {
    type Err = String;

    fn from_str(name: &str) -> Result<Experiment, String> {
        Experiment::ALL
            .into_iter()
            .find(|e| e.name() == name)
            .ok_or_else(|| {
                let known: Vec<&str> = Experiment::ALL.iter().map(|e| e.name()).collect();
                format!(
                    "unknown experiment '{name}': expected one of {}",
                    known.join(", ")
                )
            })
    }
}

/// One run: a method on one task and seed, with the experiment's settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Cell {
    pub experiment: Experiment,
    pub suite: Suite,
    pub method: Method,
    pub task: usize,
    pub seed: u64,
    /// The few-shot data a prompt-tuning method starts from, or the diffuser's conditions come from.
    pub init: Quality,
    /// The few-shot data the tuning runs on.
    pub data: Quality,
    /// The diffuser's update variant.
    pub guidance: Guidance,
    pub lambda: f64,
    /// No few-shot data at all: the diffuser untuned, conditioned on the target return.
    pub zero_shot: bool,
    /// The model that writes Prompt Diffuser's prompts (absent in cells made before the generator experiment: diffusion).
    #[serde(default)]
    pub generator: GeneratorKind,
    /// K*: the tokens of every prompt the cell's PLM reads (absent in cells made before the prompt-length experiment: 5).
    #[serde(default = "paper_prompt_len")]
    pub prompt_len: usize,
    /// Tuning steps instead of the budget's (absent in every experiment but the tuning-length one).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tune_steps: Option<usize>,
}

fn paper_prompt_len() -> usize {
    PROMPT_LEN
}

impl Cell {
    /// The tuning steps it runs under `budget`: its own, else the budget's.
    pub fn tuning_steps(&self, budget: &Budget) -> usize {
        self.tune_steps.unwrap_or(budget.tune_steps)
    }

    /// Its file name (without `.json`): every setting that tells it apart.
    pub fn id(&self) -> String {
        let mut id = format!(
            "{}-task{:03}-seed{}",
            self.method.name(),
            self.task,
            self.seed
        );
        if self.experiment == Experiment::Table2 {
            id.push_str(&format!("-init-{}-data-{}", self.init, self.data));
        }
        if self.experiment == Experiment::Guidance {
            id.push_str(&format!("-{}", self.guidance));
        }
        if self.experiment == Experiment::Lambda {
            id.push_str(&format!("-lambda{}", self.lambda));
        }
        if self.zero_shot {
            id.push_str("-zero-shot");
        }
        if self.experiment == Experiment::Generator {
            id.push_str(&format!("-{}", self.generator));
        }
        if self.experiment == Experiment::PromptLength {
            id.push_str(&format!("-k{}", self.prompt_len));
        }
        if let Some(steps) = self.tune_steps {
            id.push_str(&format!("-{}", self.guidance));
            if self.lambda != 1.0 {
                id.push_str(&format!("-lambda{}", self.lambda));
            }
            id.push_str(&format!("-steps{steps}"));
        }
        id
    }
}

/// How much tuning and evaluation a cell gets.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Budget {
    pub scale: Scale,
    /// Evaluation episodes per cell.
    pub episodes: usize,
    /// Optimisation steps of every gradient method on the few-shot data (Soft Prompt, Adaptor, Prompt-DT-FT, Prompt Diffuser).
    pub tune_steps: usize,
    /// Prompt-DT-FT-Full's steps on the task's full data.
    pub full_steps: usize,
    /// Prompt-Tuning DT's iterations.
    pub rank_iterations: usize,
    pub batch_size: usize,
}

impl Budget {
    /// `paper`: the paper's 20 epochs × 100 steps (100 epochs for FT-Full);
    /// `cpu`: one epoch (five for FT-Full), about 10 core-minutes per task
    /// and seed of Table 1 on the cheetah (docs/experiments.md gives the measured
    /// seconds per method); `smoke`: seconds.
    pub fn for_scale(scale: Scale) -> Budget {
        match scale {
            Scale::Smoke => Budget {
                scale,
                episodes: 1,
                tune_steps: 2,
                full_steps: 2,
                rank_iterations: 2,
                batch_size: 4,
            },
            Scale::Cpu => Budget {
                scale,
                episodes: 5,
                tune_steps: 100,
                full_steps: 500,
                rank_iterations: 50,
                batch_size: 32,
            },
            Scale::Paper => Budget {
                scale,
                episodes: 10,
                tune_steps: 2_000,
                full_steps: 10_000,
                rank_iterations: 2_000,
                batch_size: 32,
            },
        }
    }
}

/// One cell's raw result.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CellResult {
    pub cell: Cell,
    pub budget: Budget,
    /// What the method tuned (absent for the untuned methods).
    pub tuning: Option<TuneReport>,
    pub returns: Vec<f64>,
    pub mean_return: f64,
    pub expert_return: Option<f64>,
    pub random_return: Option<f64>,
    pub normalised: Option<f64>,
    pub tune_seconds: f64,
    pub eval_seconds: f64,
    /// [`checkpoint_digest`] of the models the cell was made from (absent at
    /// smoke scale, and in cells made before the digest was recorded).
    #[serde(default)]
    pub checkpoints: Option<String>,
    /// The guided update over a diffuser's tuning steps (absent for the
    /// other methods, and in cells made before it was recorded).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub guidance: Option<GuidanceSummary>,
    /// A tuned diffuser's x⁰ and y came from the initial prompt's episodes
    /// (Algorithm 1's τ*_initial); false in cells made before, whose
    /// diffusers were tuned on the tuning data's own prompts and only
    /// sampled at the initialisation's y.
    #[serde(default)]
    pub init_gives_prompts: bool,
}

/// What a diffuser's guided updates did over its tuning steps
/// ([`pd_model::GuidanceStats`]). The gradient through the reverse chain
/// spikes on some steps (by orders of magnitude on the ant and reach), so
/// the norms are medians, with the largest g_DT beside them; a norm is 0
/// where the variant computes no such gradient (`dm` has no g_DT, `dt` no
/// g_DM).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GuidanceSummary {
    pub dm_norm_median: f64,
    pub dt_norm_median: f64,
    pub dt_norm_max: f64,
    /// Share of the steps where ‖g_DT‖ > ‖g_DM‖.
    pub dt_larger_share: f64,
    /// The mean cosine between g_DM and g_DT.
    pub cosine: f64,
    /// Share of the steps where the projection fired.
    pub projected_share: f64,
    /// The mean cosine between the merged update and g_DM: 1 when the
    /// update is the diffusion loss's alone.
    pub merged_dm_cosine: f64,
    /// The median ‖∂L_DT/∂x⁰‖, L_DT's gradient in the sampled prompts (0
    /// without g_DT; absent in cells made before it was recorded).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub prompt_norm_median: Option<f64>,
}

impl GuidanceSummary {
    fn of(steps: &[pd_model::GuidanceStats]) -> Option<GuidanceSummary> {
        let mean = |f: &dyn Fn(&pd_model::GuidanceStats) -> f64| {
            steps.iter().map(f).sum::<f64>() / steps.len() as f64
        };
        let median = |f: &dyn Fn(&pd_model::GuidanceStats) -> f64| {
            crate::evaluate::median(steps.iter().map(f).collect())
        };
        (!steps.is_empty()).then(|| GuidanceSummary {
            dm_norm_median: median(&|s| s.dm_norm),
            dt_norm_median: median(&|s| s.dt_norm),
            dt_norm_max: steps.iter().map(|s| s.dt_norm).fold(0.0, f64::max),
            dt_larger_share: mean(&|s| f64::from(u8::from(s.dt_norm > s.dm_norm))),
            cosine: mean(&|s| s.cosine),
            projected_share: mean(&|s| f64::from(u8::from(s.projected))),
            merged_dm_cosine: mean(&|s| s.merged_dm_cosine),
            prompt_norm_median: Some(median(&|s| s.prompt_norm)),
        })
    }
}

/// One SHA-256 (its first 16 hex digits) over the weights of the
/// checkpoints in `<root>/<suite>/` that cells read (Prompt-DT, MT-ORL and
/// the pre-trained generators of [`ExperimentConfig::suite_models`]) at
/// cpu and paper scale: what a suite's cells are made from, so a cell
/// recorded under another digest is stale. Other folders beside them (a
/// guided or tuned diffuser) do not count. None at smoke scale, whose
/// models are each run's own.
pub fn checkpoint_digest(
    root: &Path,
    suite: Suite,
    scale: Scale,
) -> Result<Option<String>, HarnessError> {
    use sha2::{Digest, Sha256};
    if scale == Scale::Smoke {
        return Ok(None);
    }
    let dir = root.join(suite.name());
    // No folder: no models, a digest no cell has (the run then says what to train).
    let entries = match std::fs::read_dir(&dir) {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => None,
        entries => Some(entries.map_err(|source| HarnessError::Read {
            path: dir.clone(),
            source,
        })?),
    };
    let mut models: Vec<(std::ffi::OsString, PathBuf)> = entries
        .into_iter()
        .flatten()
        .filter_map(|e| {
            e.ok()
                .map(|e| (e.file_name(), e.path().join("model.safetensors")))
        })
        .filter(|(name, p)| name.to_str().is_some_and(is_cell_model) && p.is_file())
        .collect();
    models.sort();
    let mut hasher = Sha256::new();
    for (name, model) in &models {
        hasher.update(name.as_encoded_bytes());
        hasher.update(std::fs::read(model).map_err(|source| HarnessError::Read {
            path: model.clone(),
            source,
        })?);
    }
    Ok(Some(
        hasher
            .finalize()
            .iter()
            .take(8)
            .map(|b| format!("{b:02x}"))
            .collect(),
    ))
}

/// Whether cells read the checkpoint folder `name`: `prompt-dt`, `mt-orl`,
/// or a pre-trained generator's [`generator_folder`] of any K*.
fn is_cell_model(name: &str) -> bool {
    let prompt_len = name
        .rsplit_once("-k")
        .and_then(|(_, k)| k.parse().ok())
        .unwrap_or(PROMPT_LEN);
    matches!(name, "prompt-dt" | "mt-orl")
        || GeneratorKind::ALL
            .into_iter()
            .any(|kind| name == generator_folder(kind, prompt_len))
}

/// The folder of a pre-trained generator of `kind` writing prompts of
/// `prompt_len` tokens: `diffuser` (or `vae`) at the paper's K*, else one
/// per length, `diffuser-k<K*>`.
fn generator_folder(kind: GeneratorKind, prompt_len: usize) -> String {
    let kind_name = match kind {
        GeneratorKind::Diffusion => "diffuser",
        GeneratorKind::Vae => "vae",
    };
    if prompt_len == PROMPT_LEN {
        kind_name.to_string()
    } else {
        format!("{kind_name}-k{prompt_len}")
    }
}

/// Where a run reads and writes.
#[derive(Debug, Clone)]
pub struct ExperimentConfig {
    pub budget: Budget,
    /// The few-shot data: tuning data, prompts and the normalised score's returns.
    pub data: PathBuf,
    /// The tasks' full datasets (Prompt-DT-FT-Full) and, for a missing pre-trained diffuser, the training tasks' data.
    pub full_data: PathBuf,
    /// `<suite>/prompt-dt`, `<suite>/mt-orl` and `<suite>/diffuser` at cpu and paper scale.
    pub checkpoints: PathBuf,
    /// Results go to `<out>/<experiment>/<suite>/<cell>.json`; work files to `<out>/.work`.
    pub out: PathBuf,
}

/// The models every cell of a suite shares.
#[derive(Debug, Clone)]
pub struct SuiteModels {
    pub plm: PathBuf,
    /// The MT-ORL network, or why there is none (only its cells need it).
    pub mt_orl: Result<PathBuf, MissingCheckpoint>,
    pub diffuser: PathBuf,
    /// Their [`checkpoint_digest`].
    pub digest: Option<String>,
    /// Where the models made for them (a generator pre-trained here, a PLM read with another K*) live.
    work: PathBuf,
    /// One lock per model of those, by name, held while a cell looks for or
    /// makes it: cells run side by side make each only once, and a cell
    /// that needs another model does not wait for it.
    making: Arc<Mutex<HashMap<String, Arc<Mutex<()>>>>>,
}

impl SuiteModels {
    /// The lock of the model named `model`.
    fn making(&self, model: &str) -> Arc<Mutex<()>> {
        self.making
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .entry(model.to_string())
            .or_default()
            .clone()
    }
}

impl ExperimentConfig {
    pub fn result_path(&self, cell: &Cell) -> PathBuf {
        self.out
            .join(cell.experiment.name())
            .join(cell.suite.name())
            .join(format!("{}.json", cell.id()))
    }

    fn work_dir(&self) -> PathBuf {
        self.out.join(".work")
    }

    /// Whether `cell` has a result made from the models of `digest`.
    pub fn is_done(&self, cell: &Cell, digest: &Option<String>) -> bool {
        let path = self.result_path(cell);
        let recorded = std::fs::read_to_string(&path)
            .ok()
            .and_then(|text| serde_json::from_str::<CellResult>(&text).ok());
        recorded.is_some_and(|r| &r.checkpoints == digest)
    }

    fn dataset(
        &self,
        root: &Path,
        suite: Suite,
        task: usize,
        quality: Quality,
    ) -> Result<Dataset, HarnessError> {
        let key = DatasetKey::new(suite, task, quality);
        Ok(Dataset::load(&dataset_path(root, key), Some(key))?)
    }

    /// The suite's shared models, whose [`checkpoint_digest`] is `digest`:
    /// from the checkpoint root (cpu, paper), pre-training the diffuser
    /// where the root has none; or, at smoke scale, trained in seconds on
    /// the few-shot data of `tasks`. `note` hears how a pre-training goes,
    /// every 5 % of its steps.
    pub fn suite_models(
        &self,
        suite: Suite,
        tasks: &[usize],
        digest: Option<String>,
        note: &dyn Fn(&str),
    ) -> Result<SuiteModels, HarnessError> {
        // Models made from other checkpoints are never reused.
        let work = self.work_dir().join(match &digest {
            Some(d) => format!("{suite}-{d}"),
            None => suite.name().to_string(),
        });
        if self.budget.scale == Scale::Smoke {
            let data =
                pd_model::DtData::expert(pd_model::load_expert_data(&self.data, suite, tasks)?);
            let plm = work.join("prompt-dt");
            for (out, prompted) in [(plm.clone(), true), (work.join("mt-orl"), false)] {
                if !out.join("config.json").is_file() {
                    pd_model::train_dt(
                        &DtTrainConfig::new(suite, Scale::Smoke, prompted, 0),
                        &data,
                        &self.data,
                        &out,
                        usize::MAX,
                        &|_| {},
                    )?;
                }
            }
            let diffuser =
                self.pretrained(suite, GeneratorKind::Diffusion, &plm, tasks, &work, note)?;
            return Ok(SuiteModels {
                plm,
                mt_orl: Ok(work.join("mt-orl")),
                diffuser,
                digest,
                work,
                making: Default::default(),
            });
        }
        let root = self.checkpoints.join(suite.name());
        let need = |model: &'static str, command: String| -> Result<PathBuf, MissingCheckpoint> {
            let dir = root.join(model);
            if dir.join("config.json").is_file() {
                Ok(dir)
            } else {
                Err(MissingCheckpoint {
                    suite,
                    model,
                    dir,
                    command,
                })
            }
        };
        let plm = need(
            "prompt-dt",
            format!("pd train dt --suite {suite} --scale cpu --data datasets"),
        )?;
        let mt_orl = need(
            "mt-orl",
            format!("pd train dt --suite {suite} --scale cpu --method mt-orl --data datasets"),
        );
        let diffuser =
            self.pretrained(suite, GeneratorKind::Diffusion, &plm, tasks, &work, note)?;
        Ok(SuiteModels {
            plm,
            mt_orl,
            diffuser,
            digest,
            work,
            making: Default::default(),
        })
    }

    /// The suite's pre-trained generator of `kind` (the diffuser, or the
    /// generator ablation's VAE): `<checkpoints>/<suite>/diffuser` (or
    /// `vae`) at cpu and paper scale if it exists, else pre-trained once
    /// into `work` by its generative loss alone, on the training
    /// tasks' full data (at smoke scale: on `smoke_tasks`' few-shot data).
    fn pretrained(
        &self,
        suite: Suite,
        kind: GeneratorKind,
        plm_dir: &Path,
        smoke_tasks: &[usize],
        work: &Path,
        note: &dyn Fn(&str),
    ) -> Result<PathBuf, HarnessError> {
        // A generator writes prompts of its PLM's K*.
        let prompt_len = read_dt_config(plm_dir, suite)?.segments.prompt_len;
        let name = generator_folder(kind, prompt_len);
        let committed = self.checkpoints.join(suite.name()).join(&name);
        if self.budget.scale != Scale::Smoke && committed.join("config.json").is_file() {
            return Ok(committed);
        }
        let dir = work.join(&name);
        if !dir.join("config.json").is_file() {
            let model_err = |source| HarnessError::Pretraining {
                suite,
                generator: name.clone(),
                source: Box::new(source),
            };
            let (root, tasks) = if self.budget.scale == Scale::Smoke {
                (&self.data, smoke_tasks.to_vec())
            } else {
                (&self.full_data, suite.train_tasks())
            };
            let datasets = pd_model::load_expert_data(root, suite, &tasks).map_err(model_err)?;
            let plm = FrozenPlm::load(plm_dir, suite).map_err(model_err)?;
            let refs: Vec<&Dataset> = datasets.iter().collect();
            // Every quality of the suite's few-shot data (Table 2 conditions on each), so
            // that no condition falls outside the scaler's range.
            let manifest =
                SuiteManifest::load(&self.data, suite).map_err(|e| model_err(e.into()))?;
            let few_shot_qualities = Quality::ALL.into_iter().filter(|&q| {
                suite
                    .test_tasks()
                    .iter()
                    .all(|&t| manifest.entry(t, q).is_some())
            });
            // Expert data is every suite's, and loaded above already.
            let mut other_qualities = Vec::new();
            for quality in few_shot_qualities.filter(|&q| q != Quality::Expert) {
                other_qualities
                    .extend(pd_model::load_data(root, suite, &tasks, quality).map_err(model_err)?);
            }
            let scaling: Vec<&Dataset> = refs.iter().copied().chain(&other_qualities).collect();
            let data = DiffuserData {
                scaling: &scaling,
                ..DiffuserData::all(&refs)
            };
            let config = DiffuserTrainConfig {
                generator: kind,
                ..DiffuserTrainConfig::new(
                    suite,
                    Stage::Pretrain,
                    self.budget.scale,
                    Guidance::Dm,
                    1.0,
                    0,
                )
            };
            let mut trainer =
                DiffuserTrainer::new(&config, &plm, data, None, None).map_err(model_err)?;
            let report_every = (config.steps / 20).max(1);
            run_diffuser_training(
                &mut trainer,
                plm_dir,
                root,
                &dir,
                report_every,
                &mut |event| {
                    let p = match event {
                        DiffuserEvent::Progress(p) => p,
                        DiffuserEvent::Resumed { step, .. } => {
                            return note(&format!(
                                "pre-training the {suite} {name}: resumed at step {step}"
                            ));
                        }
                    };
                    let loss = p
                        .dm_loss
                        .map_or(String::new(), |l| format!(", generative loss {l:.3}"));
                    note(&format!(
                        "pre-training the {suite} {name}: step {} of {}{loss}, {:.0} steps/s",
                        p.step, p.steps, p.steps_per_s
                    ));
                },
            )
            .map_err(model_err)?;
        }
        Ok(dir)
    }

    /// Tunes (where the method tunes) and evaluates `cell`, writes its JSON
    /// and returns it; `note` hears how a generator it pre-trains first goes.
    pub fn run_cell(
        &self,
        cell: &Cell,
        models: &SuiteModels,
        note: &dyn Fn(&str),
    ) -> Result<CellResult, HarnessError> {
        let work = self
            .work_dir()
            .join(cell.experiment.name())
            .join(cell.suite.name())
            .join(cell.id());
        let started = Instant::now();
        let mut guidance = None;
        let (tuning, policy, source, quality) =
            self.tune(cell, models, &work, note, &mut guidance)?;
        let tune_seconds = started.elapsed().as_secs_f64();
        let started = Instant::now();
        let config = EvalConfig {
            suite: cell.suite,
            tasks: vec![cell.task],
            policy: BackendSpec {
                checkpoint: Some(policy),
                ..BackendSpec::new(BackendKind::PromptDt, 0, 1)
            },
            prompts: PromptSpec {
                source,
                data: self.data.clone(),
                quality,
                seed: cell.seed,
            },
            data: self.data.clone(),
            episodes: self.budget.episodes,
            seeds: vec![cell.seed],
            env_threads: 1,
        };
        let report = evaluate(&config, &mut |_, _| {})?;
        let task = &report.tasks[0];
        let result = CellResult {
            cell: cell.clone(),
            budget: self.budget,
            tuning,
            returns: task.returns.clone(),
            mean_return: task.mean,
            expert_return: task.expert_return,
            random_return: task.random_return,
            normalised: task.normalised,
            tune_seconds,
            eval_seconds: started.elapsed().as_secs_f64(),
            checkpoints: models.digest.clone(),
            guidance,
            init_gives_prompts: cell.method == Method::PromptDiffuser && !cell.zero_shot,
        };
        let path = self.result_path(cell);
        let mut json = serde_json::to_vec_pretty(&result).expect("plain data serialises");
        json.push(b'\n');
        pd_numerics::atomic::write_atomically(&path, &json).map_err(|source| {
            HarnessError::Write {
                path: path.clone(),
                source,
            }
        })?;
        if work.exists() {
            std::fs::remove_dir_all(&work).map_err(|source| HarnessError::Remove {
                path: work.clone(),
                source,
            })?;
        }
        Ok(result)
    }

    /// Makes the models `cell` needs beyond the suite's (a PLM read with
    /// another K*, a generator pre-trained for it), if they are not there:
    /// what `run_cell` would make on its way, so a run can make them first,
    /// side by side, and no cell waits for another's model.
    pub fn prepare(
        &self,
        cell: &Cell,
        models: &SuiteModels,
        note: &dyn Fn(&str),
    ) -> Result<(), HarnessError> {
        let plm = self.plm_for(cell, models)?;
        if cell.method == Method::PromptDiffuser && !cell.zero_shot {
            self.generator_for(cell, models, &plm, note)?;
        }
        Ok(())
    }

    /// The suite's PLM read with the cell's K*: the shared one at the
    /// paper's 5, else a copy that reads `cell.prompt_len` tokens (made once
    /// into the work folder).
    fn plm_for(&self, cell: &Cell, models: &SuiteModels) -> Result<PathBuf, HarnessError> {
        if cell.prompt_len == PROMPT_LEN {
            return Ok(models.plm.clone());
        }
        let name = format!("prompt-dt-k{}", cell.prompt_len);
        let lock = models.making(&name);
        let _making = lock.lock().unwrap_or_else(|p| p.into_inner());
        let dir = models.work.join(name);
        if !dir.join("config.json").is_file() {
            with_prompt_len(&models.plm, cell.suite, cell.prompt_len, &dir).map_err(|source| {
                HarnessError::PromptLength {
                    suite: cell.suite,
                    prompt_len: cell.prompt_len,
                    source: Box::new(source),
                }
            })?;
        }
        Ok(dir)
    }

    /// The pre-trained generator a Prompt Diffuser `cell` tunes, for its
    /// PLM `plm`: the suite's diffuser at the paper's K*, else one
    /// pre-trained for the cell's generator and K* (made once into the work folder).
    fn generator_for(
        &self,
        cell: &Cell,
        models: &SuiteModels,
        plm: &Path,
        note: &dyn Fn(&str),
    ) -> Result<PathBuf, HarnessError> {
        if cell.generator == GeneratorKind::Diffusion && cell.prompt_len == PROMPT_LEN {
            return Ok(models.diffuser.clone());
        }
        let lock = models.making(&format!("{}-k{}", cell.generator, cell.prompt_len));
        let _making = lock.lock().unwrap_or_else(|p| p.into_inner());
        self.pretrained(
            cell.suite,
            cell.generator,
            plm,
            &[cell.task],
            &models.work,
            note,
        )
    }

    /// Runs the method's tuning into `work`: what it tuned, the policy
    /// checkpoint to roll out, and where its prompts come from; a diffuser's
    /// tuning also fills `guidance`.
    fn tune(
        &self,
        cell: &Cell,
        models: &SuiteModels,
        work: &Path,
        note: &dyn Fn(&str),
        guidance: &mut Option<GuidanceSummary>,
    ) -> Result<(Option<TuneReport>, PathBuf, PromptSource, Quality), HarnessError> {
        let model_err = |source| HarnessError::Tuning {
            method: cell.method.name(),
            suite: cell.suite,
            task: cell.task,
            seed: cell.seed,
            source: Box::new(source),
        };
        let budget = &self.budget;
        let tune_steps = cell.tuning_steps(budget);
        let settings = |steps: usize| TuneSettings {
            batch_size: budget.batch_size,
            ..TuneSettings::paper(steps, cell.seed)
        };
        let few_shot = || self.dataset(&self.data, cell.suite, cell.task, cell.data);
        let init = || self.dataset(&self.data, cell.suite, cell.task, cell.init);
        let tuned = PromptSource::Tuned {
            dir: work.to_path_buf(),
        };
        let plm = self.plm_for(cell, models)?;
        Ok(match cell.method {
            Method::PromptDtExpert => (None, plm, PromptSource::Dataset, Quality::Expert),
            Method::PromptDtRandom => (None, plm, PromptSource::Dataset, Quality::Random),
            Method::MtOrl => (
                None,
                models.mt_orl.clone()?,
                PromptSource::Dataset,
                Quality::Expert,
            ),
            Method::SoftPrompt => {
                let (prompt, report) = soft_prompt::tune(
                    &plm,
                    cell.task,
                    &few_shot()?,
                    &init()?,
                    &settings(tune_steps),
                )
                .map_err(model_err)?;
                prompt.save(work).map_err(model_err)?;
                (Some(report), plm, tuned, Quality::Expert)
            }
            Method::PromptTuningDt => {
                let rank = prompt_tuning_dt::RankSettings {
                    batch_size: budget.batch_size.min(16),
                    ..prompt_tuning_dt::RankSettings::new(budget.rank_iterations, cell.seed)
                };
                let (prompt, report) =
                    prompt_tuning_dt::tune(&plm, cell.task, &few_shot()?, &init()?, &rank)
                        .map_err(model_err)?;
                prompt.save(work).map_err(model_err)?;
                (Some(report), plm, tuned, Quality::Expert)
            }
            Method::Adaptor => {
                let report =
                    adaptor::tune(&plm, cell.task, &few_shot()?, &settings(tune_steps), work)
                        .map_err(model_err)?;
                (
                    Some(report),
                    work.to_path_buf(),
                    PromptSource::Dataset,
                    Quality::Expert,
                )
            }
            Method::PromptDtFt => {
                let report = prompt_dt_ft::tune(&plm, &few_shot()?, &settings(tune_steps), work)
                    .map_err(model_err)?;
                (
                    Some(report),
                    work.to_path_buf(),
                    PromptSource::Dataset,
                    Quality::Expert,
                )
            }
            Method::PromptDtFtFull => {
                let full = self.dataset(&self.full_data, cell.suite, cell.task, Quality::Expert)?;
                let report = prompt_dt_ft::tune(&plm, &full, &settings(budget.full_steps), work)
                    .map_err(model_err)?;
                (
                    Some(report),
                    work.to_path_buf(),
                    PromptSource::Dataset,
                    Quality::Expert,
                )
            }
            Method::PromptDiffuser if cell.zero_shot => (
                None,
                plm,
                PromptSource::Diffuser {
                    checkpoint: models.diffuser.clone(),
                    condition: Condition::TargetReturn,
                    temperature: None,
                },
                Quality::Expert,
            ),
            Method::PromptDiffuser => {
                let frozen = FrozenPlm::load(&plm, cell.suite).map_err(model_err)?;
                // Algorithm 1's tuning: x⁰ and y from the initial prompt τ*_initial, L_DT
                // on the tuning data's segments; sampled later at τ*_initial's y too.
                let (history, initial) = (few_shot()?, init()?);
                let (history, prompts) = ([&history], [&initial]);
                let data = DiffuserData {
                    history: &history,
                    prompts: &prompts,
                    scaling: &[],
                };
                let mut config = DiffuserTrainConfig {
                    generator: cell.generator,
                    ..DiffuserTrainConfig::new(
                        cell.suite,
                        Stage::Tune,
                        budget.scale,
                        cell.guidance,
                        cell.lambda,
                        cell.seed,
                    )
                };
                (config.steps, config.batch_size) = (tune_steps, budget.batch_size);
                let start = self.generator_for(cell, models, &plm, note)?;
                let mut trainer =
                    DiffuserTrainer::new(&config, &frozen, data, Some(cell.task), Some(&start))
                        .map_err(model_err)?;
                let (mut losses, mut steps) = (Vec::new(), Vec::new());
                let checkpoint =
                    run_diffuser_training(&mut trainer, &plm, &self.data, work, 1, &mut |event| {
                        if let DiffuserEvent::Progress(p) = event {
                            losses.push(p.dt_loss.or(p.dm_loss).unwrap_or(f64::NAN));
                            steps.push(p.guidance);
                        }
                    })
                    .map_err(model_err)?;
                *guidance = GuidanceSummary::of(&steps);
                let report = TuneReport {
                    tuned_parameters: parameter_count(work).map_err(model_err)?,
                    plm_parameters: parameter_count(&plm).map_err(model_err)?,
                    first_loss: first_and_final(&losses).0,
                    final_loss: checkpoint
                        .final_dt_loss
                        .or(checkpoint.final_dm_loss)
                        .unwrap_or(f64::NAN),
                };
                (
                    Some(report),
                    plm,
                    PromptSource::Diffuser {
                        checkpoint: work.to_path_buf(),
                        condition: Condition::FewShot,
                        temperature: None,
                    },
                    cell.init,
                )
            }
        })
    }
}
