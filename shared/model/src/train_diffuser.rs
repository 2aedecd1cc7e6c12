//! Training the prompt diffuser against a frozen Prompt-DT: pre-training on
//! the training tasks' prompts ([`train_diffuser`]) and fine-tuning on one
//! test task's few-shot data ([`tune_diffuser`]), both one loop of
//! [`DiffuserTrainer::step`].
//!
//! A step draws B (history segment, prompt) pairs as Prompt-DT's training
//! does (the prompt the tail of an episode of the same task). L_DM is the
//! noise-prediction loss on the prompts; L_DT samples B prompts through the
//! whole reverse chain with gradients kept, conditioned on the drawn
//! prompts' returns-to-go and timesteps, hands them to the frozen PLM with
//! the history segments and takes its action MSE. [`GuidedUpdate`] merges
//! the two gradients. The same loop trains the VAE of the generator
//! ablation ([`GeneratorKind::Vae`]), its negative ELBO in L_DM's place. The PLM is loaded as plain tensors: nothing can
//! update it.

use std::path::{Path, PathBuf};
use std::time::Instant;

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{ParamsAdamW, VarMap};
use pd_data::{Dataset, Quality, SegmentConfig, SegmentSampler, Segments};
use pd_sim::Suite;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::ModelError;
use crate::checkpoint::{CONFIG_FILE, read_json, save_checkpoint};
use crate::frozen_plm::FrozenPlm;
use crate::generator::PromptGenerator;
use crate::guided_update::{Guidance, GuidanceStats, GuidedUpdate};
use crate::prompt_diffuser::GeneratorKind;
use crate::prompt_diffuser::{DiffuserConfig, MinMax, NoiseSchedule, PromptBatch, PromptScaling};
use crate::prompt_dt::{Mode, tokens_from_segments};
use crate::prompt_vae::vae_config;
use crate::stopped_run::{self, RunOf, RunState, STOPPED_RUN_FILE, SaveClock, named_vars};
use crate::train_dt::{DtTrainConfig, Scale, build_on_weights};
use pd_numerics::seeded_init::seeded_var_builder;

/// The version that must match between the code and a diffuser checkpoint.
pub const DIFFUSER_VERSION: &str = concat!(
    "pd-model ",
    env!("CARGO_PKG_VERSION"),
    " prompt-diffuser v1"
);

/// Pre-training (all training tasks) or fine-tuning (one test task).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Stage {
    Pretrain,
    Tune,
}

/// The optimisation settings of a run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DiffuserTrainConfig {
    pub suite: Suite,
    pub stage: Stage,
    pub scale: Scale,
    pub steps: usize,
    pub batch_size: usize,
    pub lr: f64,
    pub betas: (f64, f64),
    pub weight_decay: f64,
    pub clip_norm: f64,
    pub guidance: Guidance,
    /// λ, the weight of g_DT.
    pub lambda: f64,
    /// β of the reverse chains L_DT samples through, and of generation.
    pub temperature: f64,
    pub seed: u64,
    /// The model a fresh run builds (a run from a checkpoint must match it).
    #[serde(default)]
    pub generator: GeneratorKind,
    /// The noise schedule a fresh run builds (a run from a checkpoint must match it).
    #[serde(default)]
    pub schedule: NoiseSchedule,
}

impl DiffuserTrainConfig {
    /// The paper's fine-tuning settings (20 epochs × 100 steps, batch 32,
    /// lr 1e-4, betas (0.9, 0.95), clip 0.25, wd 1e-4) at `paper` scale;
    /// `cpu` tunes for 2 epochs. Pre-training is 100 000 steps at both
    /// (~6 min of L_DM alone on one core here; the paper gives no budget).
    pub fn new(
        suite: Suite,
        stage: Stage,
        scale: Scale,
        guidance: Guidance,
        lambda: f64,
        seed: u64,
    ) -> DiffuserTrainConfig {
        let steps = match (stage, scale) {
            (_, Scale::Smoke) => 4,
            (Stage::Tune, Scale::Cpu) => 200,
            (Stage::Tune, Scale::Paper) => 2_000,
            (Stage::Pretrain, Scale::Cpu | Scale::Paper) => 100_000,
        };
        let batch_size = if scale == Scale::Smoke { 4 } else { 32 };
        DiffuserTrainConfig {
            suite,
            stage,
            scale,
            steps,
            batch_size,
            lr: 1e-4,
            betas: (0.9, 0.95),
            weight_decay: 1e-4,
            clip_norm: 0.25,
            guidance,
            lambda,
            temperature: 0.5,
            seed,
            generator: GeneratorKind::Diffusion,
            schedule: NoiseSchedule::Cosine,
        }
    }
}

/// What a diffuser checkpoint's `config.json` holds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DiffuserCheckpoint {
    pub code_version: String,
    pub suite: Suite,
    pub model: DiffuserConfig,
    pub scaling: PromptScaling,
    /// The frozen Prompt-DT it writes prompts for.
    pub plm: PathBuf,
    pub training: DiffuserTrainConfig,
    /// The tasks trained on: the training tasks, or the one tuned task.
    pub tasks: Vec<usize>,
    pub data_root: PathBuf,
    /// The checkpoint whose weights it went on from (`pd tune diffuser
    /// --diffuser`, `pd train diffuser --from`); none for a fresh model.
    /// Checkpoints made before it was recorded read as none.
    #[serde(default)]
    pub start: Option<PathBuf>,
    /// The qualities of the episodes x⁰ and y were drawn from (in tuning,
    /// the initial trajectory's).
    #[serde(default)]
    pub prompt_qualities: Vec<Quality>,
    /// The qualities the prompt scaler was fitted on (kept from the start
    /// checkpoint when there is one); empty in checkpoints made before it
    /// was recorded, whose scalers were fitted on expert data.
    #[serde(default)]
    pub scaling_qualities: Vec<Quality>,
    /// The mean losses of the run's last report.
    pub final_dm_loss: Option<f64>,
    pub final_dt_loss: Option<f64>,
}

/// The distinct qualities of `datasets`, in their order.
fn qualities_of(datasets: &[&Dataset]) -> Vec<Quality> {
    let mut found = Vec::new();
    for quality in datasets.iter().map(|d| d.quality()) {
        if !found.contains(&quality) {
            found.push(quality);
        }
    }
    found
}

/// One optimisation step's numbers.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct StepLog {
    pub dm_loss: Option<f64>,
    pub dt_loss: Option<f64>,
    pub guidance: GuidanceStats,
}

/// What a diffuser run learns from, task by task.
#[derive(Clone, Copy)]
pub struct DiffuserData<'a> {
    /// The history segments L_DT scores the sampled prompts on.
    pub history: &'a [&'a Dataset],
    /// The episodes whose tails give x⁰ (L_DM's target) and the condition y
    /// (of L_DM and of L_DT's reverse chain): in tuning, the initial
    /// trajectory τ*_initial of Algorithm 1.
    pub prompts: &'a [&'a Dataset],
    /// A fresh model's scaler is fitted on these episodes' tails: every
    /// quality whose condition the diffuser will be given, so that none
    /// lies outside [−1, 1]. Not read when the run starts from a checkpoint,
    /// whose scaler it keeps.
    pub scaling: &'a [&'a Dataset],
}

impl<'a> DiffuserData<'a> {
    /// History, prompts and scaler all from `datasets`.
    pub fn all(datasets: &'a [&'a Dataset]) -> DiffuserData<'a> {
        DiffuserData {
            history: datasets,
            prompts: datasets,
            scaling: datasets,
        }
    }
}

/// Every episode tail of `datasets` (the prompt Prompt-DT sees of each
/// episode) as the diffuser's raw x⁰ and y, one row per episode.
pub fn episode_tail_prompts(
    plm: &FrozenPlm,
    datasets: &[&Dataset],
) -> Result<PromptBatch, ModelError> {
    let config = plm.checkpoint.segments;
    let tails: Vec<Segments> = datasets
        .iter()
        .flat_map(|d| d.episodes())
        .map(|e| Segments::prompt(&e, &plm.checkpoint.state_stats, &config))
        .collect::<Result<_, _>>()?;
    plm.raw_prompts(&Segments::concat(&tails.iter().collect::<Vec<_>>()))
}

/// The per-feature ranges of every episode tail in `datasets`.
pub fn fit_scaling(plm: &FrozenPlm, datasets: &[&Dataset]) -> Result<PromptScaling, ModelError> {
    let batch = episode_tail_prompts(plm, datasets)?;
    let rows = |t: &Tensor| -> Result<(Vec<f32>, usize), ModelError> {
        Ok((t.flatten_all()?.to_vec1()?, t.dim(2)?))
    };
    let ((x, x_width), (y, y_width)) = (rows(&batch.x0)?, rows(&batch.y)?);
    Ok(PromptScaling {
        x: MinMax::fit(&x, x_width),
        y: MinMax::fit(&y, y_width),
    })
}

/// A run's diffuser, optimiser, frozen PLM and batches.
pub struct DiffuserTrainer<'a> {
    config: DiffuserTrainConfig,
    plm: &'a FrozenPlm,
    sampler: SegmentSampler<'a>,
    task: Option<usize>,
    start: Option<PathBuf>,
    diffuser: PromptGenerator,
    varmap: VarMap,
    scaling: PromptScaling,
    prompt_qualities: Vec<Quality>,
    scaling_qualities: Vec<Quality>,
    /// The trained variables and their names, in name order (as the update holds them).
    vars: Vec<Var>,
    names: Vec<String>,
    update: GuidedUpdate,
    rng: ChaCha8Rng,
    /// The step [`run`](DiffuserTrainer::run) takes next (from 0).
    next_step: usize,
    window: Window,
}

/// The losses and projections since the last report.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
struct Window {
    dm_losses: Vec<f64>,
    dt_losses: Vec<f64>,
    projected: usize,
}

/// What a stopped run must match to go on, and where it was.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct StoppedRun {
    #[serde(flatten)]
    run: RunOf<DiffuserTrainConfig>,
    /// The frozen Prompt-DT's training and final loss: which PLM it tuned for.
    plm_training: DtTrainConfig,
    plm_final_loss: f64,
    scaling: PromptScaling,
    step: usize,
    optimiser_steps: usize,
    /// The ChaCha8 stream's position ([`stopped_run::stream_position`]).
    rng_word_pos: String,
    window: Window,
}

impl RunState for StoppedRun {
    fn refusal(&self, saved: &StoppedRun) -> Option<String> {
        if let Some(reason) = self.run.refusal(&saved.run) {
            Some(reason)
        } else if saved.plm_training != self.plm_training
            || saved.plm_final_loss.to_bits() != self.plm_final_loss.to_bits()
        {
            Some("a run for another Prompt-DT: give the --plm it was started with".to_string())
        } else if saved.scaling != self.scaling {
            Some(
                "a run from another starting diffuser or data (its prompt scaling differs)"
                    .to_string(),
            )
        } else {
            None
        }
    }

    fn optimiser_steps(&self) -> usize {
        self.optimiser_steps
    }
}

impl<'a> DiffuserTrainer<'a> {
    /// A trainer on `data`, fine-tuning one `task` or pre-training on all;
    /// `start` is a checkpoint to continue from (its weights and scaling),
    /// or a fresh model scaled to `data.scaling`.
    pub fn new(
        config: &DiffuserTrainConfig,
        plm: &'a FrozenPlm,
        data: DiffuserData<'a>,
        task: Option<usize>,
        start: Option<&Path>,
    ) -> Result<DiffuserTrainer<'a>, ModelError> {
        pd_numerics::heap::keep_tensors_on_the_heap();
        let segments: SegmentConfig = plm.checkpoint.segments;
        let sampler = SegmentSampler::new(
            segments,
            &plm.checkpoint.state_stats,
            data.history,
            data.prompts,
        )?;
        let info = config.suite.info();
        let mut varmap = VarMap::new();
        let diffusion = DiffuserConfig {
            prompt_len: segments.prompt_len,
            schedule: config.schedule,
            ..DiffuserConfig::new(info.obs_dim, info.act_dim)
        };
        let model_config = match config.generator {
            GeneratorKind::Diffusion => diffusion,
            GeneratorKind::Vae => vae_config(&diffusion),
        };
        let (diffuser, scaling, scaling_qualities) = match start {
            Some(dir) => {
                let checkpoint = read_diffuser_config(dir, config.suite)?;
                if checkpoint.model.generator != config.generator {
                    return Err(ModelError::Checkpoint {
                        path: dir.join(CONFIG_FILE),
                        reason: format!(
                            "a {} generator, and the run asks for {}: start from a {} checkpoint",
                            checkpoint.model.generator, config.generator, config.generator
                        ),
                    });
                }
                if checkpoint.model.schedule != config.schedule {
                    return Err(ModelError::Checkpoint {
                        path: dir.join(CONFIG_FILE),
                        reason: format!(
                            "a diffuser of the {} noise schedule, and the run asks for {}: start from a {} checkpoint",
                            checkpoint.model.schedule, config.schedule, config.schedule
                        ),
                    });
                }
                if checkpoint.model.prompt_len != segments.prompt_len {
                    return Err(ModelError::Checkpoint {
                        path: dir.join(CONFIG_FILE),
                        reason: format!(
                            "makes prompts of {} tokens, and the Prompt-DT reads {}: start from a diffuser pre-trained for this Prompt-DT",
                            checkpoint.model.prompt_len, segments.prompt_len
                        ),
                    });
                }
                (
                    build_on_weights(dir, Some(&mut varmap), |vb| {
                        PromptGenerator::new(checkpoint.model.clone(), vb)
                    })?,
                    checkpoint.scaling,
                    checkpoint.scaling_qualities,
                )
            }
            None => (
                PromptGenerator::new(model_config, seeded_var_builder(&varmap, config.seed))?,
                fit_scaling(plm, data.scaling)?,
                qualities_of(data.scaling),
            ),
        };
        let params = ParamsAdamW {
            lr: config.lr,
            beta1: config.betas.0,
            beta2: config.betas.1,
            weight_decay: config.weight_decay,
            ..Default::default()
        };
        let (names, vars) = named_vars(&varmap);
        let update = GuidedUpdate::new(
            vars.clone(),
            params,
            config.guidance,
            config.lambda,
            config.clip_norm,
        )?;
        let rng = ChaCha8Rng::seed_from_u64(config.seed);
        Ok(DiffuserTrainer {
            config: config.clone(),
            plm,
            sampler,
            task,
            start: start.map(Path::to_path_buf),
            diffuser,
            varmap,
            scaling,
            prompt_qualities: qualities_of(data.prompts),
            scaling_qualities,
            vars,
            names,
            update,
            rng,
            next_step: 0,
            window: Window::default(),
        })
    }

    pub fn diffuser(&self) -> &PromptGenerator {
        &self.diffuser
    }

    /// One guided update on a fresh batch.
    pub fn step(&mut self) -> Result<StepLog, ModelError> {
        let batch = match self.task {
            Some(task) => self
                .sampler
                .sample_task(task, self.config.batch_size, &mut self.rng)?,
            None => self.sampler.sample(self.config.batch_size, &mut self.rng),
        };
        let prompts = self.plm.raw_prompts(&batch.prompt)?;
        let y = self.scaling.y.normalise(&prompts.y)?;
        let guidance = self.config.guidance;
        let dm = if guidance.uses_dm() {
            Some(self.diffuser.generative_loss(
                &self.scaling.x.normalise(&prompts.x0)?,
                &y,
                &mut self.rng,
            )?)
        } else {
            None
        };
        let dt = if guidance.uses_dt() {
            Some(self.dt_loss(&batch.history, &batch.prompt, &y)?)
        } else {
            None
        };
        let dm_grads = dm.as_ref().map(|l| l.backward()).transpose()?;
        let dt_grads = dt.as_ref().map(|(l, _)| l.backward()).transpose()?;
        let mut stats = self.update.step(dm_grads.as_ref(), dt_grads.as_ref())?;
        if let (Some((_, probe)), Some(grads)) = (&dt, &dt_grads) {
            stats.prompt_norm = grads.get(probe).map_or(Ok(0.0), |g| {
                g.sqr()?
                    .sum_all()?
                    .sqrt()?
                    .to_scalar::<f32>()
                    .map(f64::from)
            })?;
        }
        let scalar =
            |l: Option<&Tensor>| l.map(|l| l.to_scalar::<f32>().map(f64::from)).transpose();
        Ok(StepLog {
            dm_loss: scalar(dm.as_ref())?,
            dt_loss: scalar(dt.as_ref().map(|(l, _)| l))?,
            guidance: stats,
        })
    }

    /// L_DT: the frozen PLM's action MSE on `history` with prompts sampled
    /// through the reverse chain (gradients kept) from the condition `y`;
    /// with a zero variable added to the sampled prompts x⁰, whose gradient
    /// is L_DT's in x⁰ (candle's backward keeps only the variables').
    fn dt_loss(
        &mut self,
        history: &Segments,
        drawn: &Segments,
        y: &Tensor,
    ) -> Result<(Tensor, Tensor), ModelError> {
        let sampled = self.diffuser.sample(
            y,
            self.config.temperature,
            &mut self.rng,
            &mut |_, _| Ok(()),
        )?;
        let probe = Var::zeros(sampled.shape(), DType::F32, &Device::Cpu)?;
        let x0 = (sampled + probe.as_tensor())?;
        let like = tokens_from_segments(drawn, &Device::Cpu)?;
        let prompt = self
            .plm
            .prompt_tokens(&self.scaling.x.denormalise(&x0)?, &like)?;
        let history = tokens_from_segments(history, &Device::Cpu)?;
        Ok((
            self.plm
                .model
                .action_loss(&history, Some(&prompt), None, &mut Mode::Eval)?,
            probe.as_tensor().clone(),
        ))
    }

    /// Writes the checkpoint of the current weights into `out`.
    pub fn save(
        &self,
        plm_dir: &Path,
        data_root: &Path,
        out: &Path,
        final_dm_loss: Option<f64>,
        final_dt_loss: Option<f64>,
    ) -> Result<DiffuserCheckpoint, ModelError> {
        let checkpoint = DiffuserCheckpoint {
            code_version: DIFFUSER_VERSION.to_string(),
            suite: self.config.suite,
            model: self.diffuser.config().clone(),
            scaling: self.scaling.clone(),
            plm: plm_dir.to_path_buf(),
            training: self.config.clone(),
            tasks: self.tasks(),
            data_root: data_root.to_path_buf(),
            start: self.start.clone(),
            prompt_qualities: self.prompt_qualities.clone(),
            scaling_qualities: self.scaling_qualities.clone(),
            final_dm_loss,
            final_dt_loss,
        };
        save_checkpoint(&self.varmap, &checkpoint, out)?;
        Ok(checkpoint)
    }
}

/// Progress of a training run, every `report_every` steps: the mean losses since the last report and the last step's guidance numbers.
#[derive(Debug, Clone)]
pub struct DiffuserProgress {
    pub step: usize,
    pub steps: usize,
    pub dm_loss: Option<f64>,
    pub dt_loss: Option<f64>,
    pub guidance: GuidanceStats,
    /// Share of the steps since the last report where the projection fired.
    pub projected_share: f64,
    pub steps_per_s: f64,
}

#[derive(Debug, Clone)]
pub enum DiffuserEvent {
    Progress(DiffuserProgress),
    /// A stopped run's state was read back: the run goes on at `step`.
    Resumed {
        step: usize,
        path: PathBuf,
    },
}

fn mean(v: &[f64]) -> Option<f64> {
    if v.is_empty() {
        None
    } else {
        Some(v.iter().sum::<f64>() / v.len() as f64)
    }
}

impl DiffuserTrainer<'_> {
    /// Runs the steps from where the trainer is up to `until` (at most the
    /// config's), reporting every `report_every` steps; with `stopped_run`,
    /// saves its state there at least every minute and when it returns
    /// before the end, so a later [`resume`](DiffuserTrainer::resume) goes on from there.
    pub fn run(
        &mut self,
        until: usize,
        report_every: usize,
        stopped_run: Option<&Path>,
        on_event: &mut dyn FnMut(&DiffuserEvent),
    ) -> Result<(), ModelError> {
        let steps = self.config.steps;
        let (mut since, mut clock) = (Instant::now(), SaveClock::start());
        let mut timed = 0;
        let until = until.min(steps);
        for step in self.next_step..until {
            let log = self.step()?;
            self.window.dm_losses.extend(log.dm_loss);
            self.window.dt_losses.extend(log.dt_loss);
            self.window.projected += usize::from(log.guidance.projected);
            self.next_step = step + 1;
            timed += 1;
            if (step + 1) % report_every.max(1) == 0 || step + 1 == steps {
                let done = self
                    .window
                    .dm_losses
                    .len()
                    .max(self.window.dt_losses.len())
                    .max(1);
                let progress = DiffuserProgress {
                    step: step + 1,
                    steps,
                    dm_loss: mean(&self.window.dm_losses),
                    dt_loss: mean(&self.window.dt_losses),
                    guidance: log.guidance,
                    projected_share: self.window.projected as f64 / done as f64,
                    steps_per_s: timed as f64 / since.elapsed().as_secs_f64(),
                };
                on_event(&DiffuserEvent::Progress(progress));
                if step + 1 < steps {
                    (since, timed, self.window) = (Instant::now(), 0, Window::default());
                }
            }
            if let Some(path) = stopped_run.filter(|_| clock.due(step + 1, until, steps)) {
                self.save_stopped_run(path)?;
            }
        }
        Ok(())
    }

    fn stopped_run(&mut self) -> StoppedRun {
        StoppedRun {
            run: RunOf {
                code_version: DIFFUSER_VERSION.to_string(),
                training: self.config.clone(),
                tasks: self.tasks(),
            },
            plm_training: self.plm.checkpoint.training.clone(),
            plm_final_loss: self.plm.checkpoint.final_loss,
            scaling: self.scaling.clone(),
            step: self.next_step,
            optimiser_steps: self.update.optimiser().steps(),
            rng_word_pos: stopped_run::stream_position(&self.rng),
            window: self.window.clone(),
        }
    }

    fn save_stopped_run(&mut self, path: &Path) -> Result<(), ModelError> {
        let state = self.stopped_run();
        stopped_run::save(
            path,
            &self.names,
            &self.vars,
            self.update.optimiser(),
            &state,
        )
    }

    /// Goes on from the stopped run saved at `path` if there is one: its
    /// weights, moments, random stream and step. `Ok(None)` when there is
    /// no such file; an error, naming what differs, when it is a run of
    /// other settings, tasks, PLM, starting point or code.
    pub fn resume(&mut self, path: &Path) -> Result<Option<usize>, ModelError> {
        let here = self.stopped_run();
        let Some(saved) = stopped_run::resume(
            path,
            &self.names,
            &self.vars,
            self.update.optimiser(),
            &here,
        )?
        else {
            return Ok(None);
        };
        stopped_run::restore_stream(&mut self.rng, &saved.rng_word_pos, path)?;
        self.next_step = saved.step;
        self.window = saved.window;
        Ok(Some(saved.step))
    }

    /// The tasks it trains on: the training tasks, or the one tuned task.
    fn tasks(&self) -> Vec<usize> {
        self.task.map_or_else(|| self.sampler.tasks(), |t| vec![t])
    }
}

/// Runs `trainer` to its config's last step and saves it into `out`. A run
/// stopped part-way left its state in `out/`[`STOPPED_RUN_FILE`]; the
/// next call with the same settings goes on from there (reported as
/// [`DiffuserEvent::Resumed`]) and ends with the weights an unbroken run would have.
pub fn run_diffuser_training(
    trainer: &mut DiffuserTrainer,
    plm_dir: &Path,
    data_root: &Path,
    out: &Path,
    report_every: usize,
    on_event: &mut dyn FnMut(&DiffuserEvent),
) -> Result<DiffuserCheckpoint, ModelError> {
    let stopped_run = out.join(STOPPED_RUN_FILE);
    if let Some(step) = trainer.resume(&stopped_run)? {
        on_event(&DiffuserEvent::Resumed {
            step,
            path: stopped_run.clone(),
        });
    }
    trainer.run(
        trainer.config.steps,
        report_every,
        Some(&stopped_run),
        on_event,
    )?;
    let checkpoint = trainer.save(
        plm_dir,
        data_root,
        out,
        mean(&trainer.window.dm_losses),
        mean(&trainer.window.dt_losses),
    )?;
    match std::fs::remove_file(&stopped_run) {
        Err(e) if e.kind() != std::io::ErrorKind::NotFound => Err(ModelError::Write {
            path: stopped_run,
            source: e,
        }),
        _ => Ok(checkpoint),
    }
}

/// `dir`'s `config.json`, checked against the code's version and `suite`.
pub fn read_diffuser_config(dir: &Path, suite: Suite) -> Result<DiffuserCheckpoint, ModelError> {
    let path = dir.join(CONFIG_FILE);
    let checkpoint: DiffuserCheckpoint = read_json(
        &path,
        &format!("train one with `pd train diffuser --suite {suite}`"),
    )?;
    if checkpoint.code_version != DIFFUSER_VERSION {
        return Err(ModelError::Checkpoint {
            path,
            reason: format!(
                "made by {}, this is {DIFFUSER_VERSION}: retrain with `pd train diffuser --suite {suite}`",
                checkpoint.code_version
            ),
        });
    }
    if checkpoint.suite != suite {
        return Err(ModelError::Checkpoint {
            path,
            reason: format!("a {} diffuser, not one for {suite}", checkpoint.suite),
        });
    }
    Ok(checkpoint)
}

/// A diffuser checkpoint for generation (plain tensors, no gradients).
pub fn load_diffuser(
    dir: &Path,
    suite: Suite,
) -> Result<(DiffuserCheckpoint, PromptGenerator), ModelError> {
    let checkpoint = read_diffuser_config(dir, suite)?;
    let diffuser = build_on_weights(dir, None, |vb| {
        PromptGenerator::new(checkpoint.model.clone(), vb)
    })?;
    Ok((checkpoint, diffuser))
}
