//! Multi-task pre-training of Prompt-DT: history segments of the training
//! tasks' data (expert, or replay: a learner's whole history), each with a
//! prompt from the same task's expert data, action MSE, AdamW with linear
//! warm-up and a global gradient-norm clip (docs/design.md). A run writes
//! `model.safetensors` and `config.json` into its folder; [`load_checkpoint`] refuses one of another suite or code version.

use std::path::{Path, PathBuf};
use std::time::Instant;

use candle_core::backprop::GradStore;
use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{ParamsAdamW, VarBuilder, VarMap};
use pd_data::{
    Dataset, DatasetKey, Quality, SegmentConfig, SegmentSampler, StateStats, dataset_path,
};
use pd_sim::Suite;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::ModelError;
use crate::checkpoint::{CONFIG_FILE, WEIGHTS_FILE, read_json, save_checkpoint, write_config};
use crate::prompt_dt::{Mode, PromptDt, PromptDtConfig, Tokens, tokens_from_segments};
use crate::stopped_run::{self, RunOf, RunState, STOPPED_RUN_FILE, SaveClock, named_vars};
use pd_numerics::adamw::AdamW;
use pd_numerics::adamw::clip_grad_norm;
use pd_numerics::seeded_init::seeded_var_builder;

/// How much training a run gets.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Scale {
    /// Seconds: checks the mechanics (CI).
    Smoke,
    /// What finishes within an hour for one suite on a 2-core machine.
    Cpu,
    /// The paper's budget.
    Paper,
}

impl Scale {
    pub const ALL: [Scale; 3] = [Scale::Smoke, Scale::Cpu, Scale::Paper];

    /// Its name on the command line and in checkpoints.
    pub fn name(self) -> &'static str {
        match self {
            Scale::Smoke => "smoke",
            Scale::Cpu => "cpu",
            Scale::Paper => "paper",
        }
    }
}

impl std::str::FromStr for Scale {
    type Err = ModelError;

    fn from_str(name: &str) -> Result<Scale, ModelError> {
        Scale::ALL
            .into_iter()
            .find(|s| s.name() == name)
            .ok_or_else(|| ModelError::UnknownScale {
                name: name.to_string(),
            })
    }
}

/// The optimisation settings of a run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DtTrainConfig {
    pub suite: Suite,
    pub scale: Scale,
    pub steps: usize,
    pub batch_size: usize,
    pub lr: f64,
    pub weight_decay: f64,
    pub warmup_steps: usize,
    pub clip_norm: f64,
    pub seed: u64,
    /// Prompt-DT (true) or MT-ORL, the same network trained without prompts.
    pub prompted: bool,
    /// The share of history segments drawn from episodes' first steps (0:
    /// Prompt-DT's sampler; see `SegmentSampler::with_episode_starts`).
    #[serde(default)]
    pub episode_start_share: f64,
    /// Prompt-DT's batching: `batch_size` segments from every training task
    /// at each step (false: `batch_size` in all, each from a task drawn
    /// uniformly).
    #[serde(default)]
    pub per_task: bool,
    /// The quality of the history segments' data; prompts always come from
    /// the tasks' expert data, as Prompt-DT's prompt trajectories do.
    #[serde(default = "expert_quality")]
    pub history_quality: Quality,
}

fn expert_quality() -> Quality {
    Quality::Expert
}

impl DtTrainConfig {
    pub fn new(suite: Suite, scale: Scale, prompted: bool, seed: u64) -> DtTrainConfig {
        let (steps, batch_size, warmup_steps) = match scale {
            Scale::Smoke => (20, 4, 5),
            // 4 segments from every training task (140 a step on
            // cheetah-vel), the warm-up the original's fifth of the run: the
            // A/B of docs/prompt-dt.md, 36-51 min on one core.
            Scale::Cpu => (2_000, 4, 400),
            // Prompt-DT's own recipe: 5 000 iterations of 10 steps, each a
            // batch of 16 segments from every training task.
            Scale::Paper => (50_000, 16, 10_000),
        };
        let per_task = scale != Scale::Smoke;
        DtTrainConfig {
            suite,
            scale,
            steps,
            batch_size,
            lr: 1e-4,
            weight_decay: 1e-4,
            warmup_steps,
            clip_norm: 0.25,
            seed,
            prompted,
            episode_start_share: 0.0,
            per_task,
            history_quality: Quality::Expert,
        }
    }

    /// The learning rate at `step` (counted from 0): linear warm-up, then flat.
    pub fn lr_at(&self, step: usize) -> f64 {
        self.lr * ((step + 1) as f64 / self.warmup_steps.max(1) as f64).min(1.0)
    }
}

/// What a checkpoint's `config.json` holds: enough to rebuild the model and
/// feed it the way it was trained.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DtCheckpoint {
    pub code_version: String,
    pub suite: Suite,
    pub model: PromptDtConfig,
    pub training: DtTrainConfig,
    pub segments: SegmentConfig,
    pub state_stats: StateStats,
    /// The training tasks and where their data came from.
    pub tasks: Vec<usize>,
    pub data_root: PathBuf,
    /// The return an evaluation episode starts from ([`eval_target_return`]).
    pub target_return: f64,
    pub final_loss: f64,
    /// The Adaptor baseline's modules, stored beside the PLM's weights.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub adaptor: Option<crate::prompt_dt::AdaptorConfig>,
}

/// The return-to-go an evaluation episode starts from (docs/design.md):
/// cheetah-dir 1500, cheetah-vel 0, the ant 500; for reach, the best expert
/// episode of the training data.
pub fn eval_target_return(suite: Suite, datasets: &[Dataset]) -> f64 {
    match suite {
        Suite::CheetahDir => 1500.0,
        Suite::CheetahVel => 0.0,
        Suite::AntDir | Suite::AntDirOod => 500.0,
        Suite::Reach => datasets
            .iter()
            .flat_map(|d| d.episodes().map(|e| e.episode_return()))
            .fold(f64::NEG_INFINITY, f64::max),
    }
}

/// The version that must match between the code and a checkpoint.
pub const CODE_VERSION: &str = concat!("pd-model ", env!("CARGO_PKG_VERSION"), " prompt-dt v1");

#[derive(Debug, Clone)]
pub enum DtEvent {
    /// Every `report_every` steps: the mean loss since the last report.
    Progress {
        step: usize,
        steps: usize,
        loss: f64,
        grad_norm: f64,
        lr: f64,
        segments_per_s: f64,
    },
    /// A stopped run's state was read back: the run goes on at `step`.
    Resumed {
        step: usize,
        path: PathBuf,
    },
    Saved {
        dir: PathBuf,
    },
}

/// The expert datasets of `tasks` under `root`.
pub fn load_expert_data(
    root: &Path,
    suite: Suite,
    tasks: &[usize],
) -> Result<Vec<Dataset>, ModelError> {
    load_data(root, suite, tasks, Quality::Expert)
}

/// The datasets of `quality` of `tasks` under `root`.
pub fn load_data(
    root: &Path,
    suite: Suite,
    tasks: &[usize],
    quality: Quality,
) -> Result<Vec<Dataset>, ModelError> {
    tasks
        .iter()
        .map(|&task| {
            let key = DatasetKey::new(suite, task, quality);
            Ok(Dataset::load(&dataset_path(root, key), Some(key))?)
        })
        .collect()
}

/// A pre-training's data: the history segments' datasets and the expert
/// datasets its prompts come from (the same files when the history is
/// expert data).
pub struct DtData {
    pub history: Vec<Dataset>,
    /// `None`: the prompts come from `history`.
    pub prompts: Option<Vec<Dataset>>,
}

impl DtData {
    /// The data of `config` for `tasks` under `root`: its history quality,
    /// with the tasks' expert data for the prompts.
    pub fn load(
        root: &Path,
        config: &DtTrainConfig,
        tasks: &[usize],
    ) -> Result<DtData, ModelError> {
        let history = load_data(root, config.suite, tasks, config.history_quality)?;
        let prompts = (config.history_quality != Quality::Expert)
            .then(|| load_expert_data(root, config.suite, tasks))
            .transpose()?;
        Ok(DtData { history, prompts })
    }

    /// Expert data for both history and prompts.
    pub fn expert(datasets: Vec<Dataset>) -> DtData {
        DtData {
            history: datasets,
            prompts: None,
        }
    }

    pub fn history_refs(&self) -> Vec<&Dataset> {
        self.history.iter().collect()
    }

    pub fn prompt_refs(&self) -> Vec<&Dataset> {
        self.prompts
            .as_ref()
            .unwrap_or(&self.history)
            .iter()
            .collect()
    }
}

/// The segments of a training batch that go forward and backward together
/// on one thread ([`loss_and_gradients`]).
pub const SEGMENTS_PER_PART: usize = 16;

/// The action loss of the batch `history` (with `prompt`) and its gradient
/// for `vars`, data-parallel: the batch is cut into parts of
/// [`SEGMENTS_PER_PART`] consecutive segments, each part's loss (its
/// squared errors over the whole batch's count) goes forward and backward
/// on one of rayon's threads with dropout drawn from a generator of its
/// own, seeded from `rng`, and the parts' gradients are summed in order.
/// The parts depend on the batch size alone, so a run gives the same
/// weights on any number of threads.
fn loss_and_gradients(
    model: &PromptDt,
    vars: &[Var],
    history: &Tokens,
    prompt: Option<&Tokens>,
    rng: &mut ChaCha8Rng,
) -> candle_core::Result<(f64, GradStore)> {
    let segments = history.mask.dim(0)?;
    let parts = segments.div_ceil(SEGMENTS_PER_PART).max(1);
    let seeds: Vec<u64> = (0..parts).map(|_| rng.random()).collect();
    let terms = model.action_terms(history)?;
    let run_part = |(part, &seed): (usize, &u64)| -> candle_core::Result<(f64, Vec<Option<Tensor>>, Option<GradStore>)> {
        let (start, end) = (part * segments / parts, (part + 1) * segments / parts);
        let prompt = prompt.map(|p| p.rows(start, end - start)).transpose()?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let loss = (model.action_squared_error(&history.rows(start, end - start)?, prompt.as_ref(), None, &mut Mode::Train(&mut rng))? / terms)?;
        // A store holds every node's gradient: the first part's is kept
        // to return the sums in (candle gives no empty one), the others
        // only for their variables'.
        let grads = loss.backward()?;
        let of_vars = vars.iter().map(|var| grads.get(var).cloned()).collect::<Vec<_>>();
        Ok((f64::from(loss.to_scalar::<f32>()?), of_vars, (part == 0).then_some(grads)))
    };
    // On one thread (`pd experiment`'s cells, side by side) the parts run
    // on the caller's: rayon's one worker would take every cell's in turn.
    let per_part = if pd_numerics::threads::candle_threads() > 1 {
        seeds
            .par_iter()
            .enumerate()
            .map(run_part)
            .collect::<candle_core::Result<Vec<_>>>()?
    } else {
        seeds
            .iter()
            .enumerate()
            .map(run_part)
            .collect::<candle_core::Result<Vec<_>>>()?
    };
    let mut loss = 0.0;
    let mut sums: Vec<Option<Tensor>> = vec![None; vars.len()];
    let mut store = None;
    for (part_loss, part_grads, part_store) in per_part {
        loss += part_loss;
        store = store.or(part_store);
        for (sum, g) in sums.iter_mut().zip(part_grads) {
            *sum = match (sum.take(), g) {
                (Some(total), Some(g)) => Some((total + g)?),
                (total, g) => total.or(g),
            };
        }
    }
    let mut grads = store.ok_or_else(|| candle_core::Error::Msg("a batch of no parts".into()))?;
    for (var, sum) in vars.iter().zip(sums) {
        if let Some(sum) = sum {
            grads.insert(var, sum);
        }
    }
    Ok((loss, grads))
}

/// One run's model, optimiser and batches: [`train_dt`] steps it to the
/// end; the training benchmark times its steps.
pub struct DtTrainer<'a> {
    config: DtTrainConfig,
    model_config: PromptDtConfig,
    stats: &'a StateStats,
    sampler: SegmentSampler<'a>,
    varmap: VarMap,
    /// The trained variables and their names, in name order: the
    /// optimiser's moments and the gradient norm's sum follow it, whatever
    /// the order of the var map's hash.
    vars: Vec<Var>,
    names: Vec<String>,
    model: PromptDt,
    opt: AdamW,
    rng: ChaCha8Rng,
    /// The step [`run`](DtTrainer::run) takes next.
    next_step: usize,
    /// The losses and gradient norms since the last report.
    window: (Vec<f64>, Vec<f64>),
    /// The mean loss of the last report, for a run that stops right after one.
    last_report: f64,
}

/// What a stopped run must match to go on, and where it was.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct StoppedRun {
    #[serde(flatten)]
    run: RunOf<DtTrainConfig>,
    step: usize,
    optimiser_steps: usize,
    /// The ChaCha8 stream's position ([`stopped_run::stream_position`]).
    rng_word_pos: String,
    window_losses: Vec<f64>,
    window_norms: Vec<f64>,
}

impl RunState for StoppedRun {
    fn refusal(&self, saved: &StoppedRun) -> Option<String> {
        self.run.refusal(&saved.run)
    }

    fn optimiser_steps(&self) -> usize {
        self.optimiser_steps
    }
}

impl<'a> DtTrainer<'a> {
    /// A fresh model for `config.suite`: history segments from `history`,
    /// each with a prompt from `prompts` of the same task.
    pub fn new(
        config: &DtTrainConfig,
        history: &[&'a Dataset],
        prompts: &[&'a Dataset],
        stats: &'a StateStats,
    ) -> Result<DtTrainer<'a>, ModelError> {
        DtTrainer::build(config, history, prompts, stats, None)
    }

    /// The weights of the checkpoint in `start` as trainable variables
    /// (Prompt-DT-FT), history and prompts from `datasets`; `stats` must be
    /// that checkpoint's statistics.
    pub fn from_checkpoint(
        config: &DtTrainConfig,
        datasets: &[&'a Dataset],
        stats: &'a StateStats,
        start: &Path,
    ) -> Result<DtTrainer<'a>, ModelError> {
        DtTrainer::build(config, datasets, datasets, stats, Some(start))
    }

    fn build(
        config: &DtTrainConfig,
        history: &[&'a Dataset],
        prompts: &[&'a Dataset],
        stats: &'a StateStats,
        start: Option<&Path>,
    ) -> Result<DtTrainer<'a>, ModelError> {
        pd_numerics::heap::keep_tensors_on_the_heap();
        let segments = SegmentConfig::for_suite(config.suite);
        let sampler = SegmentSampler::new(segments, stats, history, prompts)?
            .with_episode_starts(config.episode_start_share)?;
        let info = config.suite.info();
        let model_config = PromptDtConfig::new(info.obs_dim, info.act_dim);
        let mut varmap = VarMap::new();
        let model = match start {
            Some(dir) => build_on_weights(dir, Some(&mut varmap), |vb| {
                PromptDt::new(model_config.clone(), vb)
            })?,
            None => PromptDt::new(
                model_config.clone(),
                seeded_var_builder(&varmap, config.seed),
            )?,
        };
        let (names, vars) = named_vars(&varmap);
        let opt = AdamW::new(
            vars.clone(),
            ParamsAdamW {
                lr: config.lr_at(0),
                weight_decay: config.weight_decay,
                ..Default::default()
            },
        )?;
        let rng = ChaCha8Rng::seed_from_u64(config.seed);
        Ok(DtTrainer {
            config: config.clone(),
            model_config,
            stats,
            sampler,
            varmap,
            vars,
            names,
            model,
            opt,
            rng,
            next_step: 0,
            window: Default::default(),
            last_report: f64::NAN,
        })
    }

    /// Optimisation step `step` (from 0) on a fresh batch: the loss and the gradient norm before clipping.
    pub fn step(&mut self, step: usize) -> Result<(f64, f64), ModelError> {
        let batch = if self.config.per_task {
            self.sampler
                .sample_per_task(self.config.batch_size, &mut self.rng)
        } else {
            self.sampler.sample(self.config.batch_size, &mut self.rng)
        };
        let history = tokens_from_segments(&batch.history, &Device::Cpu)?;
        let prompt = if self.config.prompted {
            Some(tokens_from_segments(&batch.prompt, &Device::Cpu)?)
        } else {
            None
        };
        let (loss, mut grads) = loss_and_gradients(
            &self.model,
            &self.vars,
            &history,
            prompt.as_ref(),
            &mut self.rng,
        )?;
        let norm = clip_grad_norm(&self.vars, &mut grads, self.config.clip_norm)?;
        self.opt.set_learning_rate(self.config.lr_at(step));
        self.opt.step(&grads)?;
        Ok((loss, norm))
    }

    /// Runs the steps from where the trainer is up to `until` (at most the
    /// config's), reporting through `on_event`; with `stopped_run`, saves
    /// its state there at least every minute and when it returns, so a
    /// later [`resume`](DtTrainer::resume) goes on from there. Gives the
    /// mean loss of the last report window.
    pub fn run(
        &mut self,
        until: usize,
        report_every: usize,
        stopped_run: Option<&Path>,
        on_event: &dyn Fn(DtEvent),
    ) -> Result<f64, ModelError> {
        let steps = self.config.steps;
        let until = until.min(steps);
        let (mut since, mut clock) = (Instant::now(), SaveClock::start());
        let mut timed = self.window.0.len();
        for step in self.next_step..until {
            let (loss, norm) = self.step(step)?;
            self.window.0.push(loss);
            self.window.1.push(norm);
            self.next_step = step + 1;
            if (step + 1) % report_every.max(1) == 0 || step + 1 == steps {
                let (losses, norms) = &self.window;
                let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
                let segments_per_s = ((losses.len() - timed) * self.segments_per_step()) as f64
                    / since.elapsed().as_secs_f64();
                on_event(DtEvent::Progress {
                    step: step + 1,
                    steps,
                    loss: mean(losses),
                    grad_norm: mean(norms),
                    lr: self.config.lr_at(step),
                    segments_per_s,
                });
                if step + 1 < steps {
                    self.last_report = mean(losses);
                    (since, timed, self.window) = (Instant::now(), 0, Default::default());
                }
            }
            if let Some(path) = stopped_run.filter(|_| clock.due(step + 1, until, steps)) {
                self.save_stopped_run(path)?;
            }
        }
        Ok(self.window_loss())
    }

    /// The mean loss of the current report window, or of the last report
    /// when the window has just been reported.
    fn window_loss(&self) -> f64 {
        match self.window.0.len() {
            0 => self.last_report,
            n => self.window.0.iter().sum::<f64>() / n as f64,
        }
    }

    /// The history segments of one step's batch.
    pub fn segments_per_step(&self) -> usize {
        if self.config.per_task {
            self.config.batch_size * self.sampler.tasks().len()
        } else {
            self.config.batch_size
        }
    }

    fn stopped_run(&self) -> StoppedRun {
        StoppedRun {
            run: RunOf {
                code_version: CODE_VERSION.to_string(),
                training: self.config.clone(),
                tasks: self.sampler.tasks(),
            },
            step: self.next_step,
            optimiser_steps: self.opt.steps(),
            rng_word_pos: stopped_run::stream_position(&self.rng),
            window_losses: self.window.0.clone(),
            window_norms: self.window.1.clone(),
        }
    }

    fn save_stopped_run(&self, path: &Path) -> Result<(), ModelError> {
        stopped_run::save(
            path,
            &self.names,
            &self.vars,
            &self.opt,
            &self.stopped_run(),
        )
    }

    /// Goes on from the stopped run saved at `path` if there is one: its
    /// weights, moments, random stream and step. `Ok(None)` when there is
    /// no such file; an error, naming the setting that differs, when it is a
    /// run of other settings, data or code.
    pub fn resume(&mut self, path: &Path) -> Result<Option<usize>, ModelError> {
        let here = self.stopped_run();
        let Some(saved) = stopped_run::resume(path, &self.names, &self.vars, &mut self.opt, &here)?
        else {
            return Ok(None);
        };
        stopped_run::restore_stream(&mut self.rng, &saved.rng_word_pos, path)?;
        self.next_step = saved.step;
        self.window = (saved.window_losses, saved.window_norms);
        Ok(Some(saved.step))
    }

    /// Writes the current weights and `checkpoint` into `out`.
    pub fn save(&self, checkpoint: &DtCheckpoint, out: &Path) -> Result<(), ModelError> {
        save_checkpoint(&self.varmap, checkpoint, out)
    }
}

/// Trains a Prompt-DT on `datasets` (the training tasks' expert data) and
/// writes the checkpoint into `out`. A run stopped part-way (killed, out
/// of time) left its state in `out/`[`STOPPED_RUN_FILE`]; the next call
/// with the same settings goes on from there and ends with the weights
/// an unbroken run would have.
pub fn train_dt(
    config: &DtTrainConfig,
    data: &DtData,
    data_root: &Path,
    out: &Path,
    report_every: usize,
    on_event: &dyn Fn(DtEvent),
) -> Result<DtCheckpoint, ModelError> {
    train_dt_with_snapshots(config, data, data_root, out, report_every, 0, on_event)
}

/// The folder of the snapshot [`train_dt_with_snapshots`] writes at `step`.
pub fn snapshot_dir(out: &Path, step: usize) -> PathBuf {
    out.join(format!("step-{step:06}"))
}

/// [`train_dt`], also writing a checkpoint of the weights every
/// `snapshot_every` steps (0: none) into [`snapshot_dir`], so a long run
/// can be scored while it goes on. The learning rate is flat after the
/// warm-up, so the snapshot at step k holds the weights a run of k steps ends with.
pub fn train_dt_with_snapshots(
    config: &DtTrainConfig,
    data: &DtData,
    data_root: &Path,
    out: &Path,
    report_every: usize,
    snapshot_every: usize,
    on_event: &dyn Fn(DtEvent),
) -> Result<DtCheckpoint, ModelError> {
    let (history, prompts) = (data.history_refs(), data.prompt_refs());
    let stats = StateStats::from_datasets(&history)?;
    let mut trainer = DtTrainer::new(config, &history, &prompts, &stats)?;
    let stopped_run = out.join(STOPPED_RUN_FILE);
    if let Some(step) = trainer.resume(&stopped_run)? {
        on_event(DtEvent::Resumed {
            step,
            path: stopped_run.clone(),
        });
    }
    let checkpoint_at = |trainer: &DtTrainer, final_loss: f64| DtCheckpoint {
        code_version: CODE_VERSION.to_string(),
        suite: config.suite,
        model: trainer.model_config.clone(),
        training: config.clone(),
        segments: *trainer.sampler.config(),
        state_stats: trainer.stats.clone(),
        tasks: trainer.sampler.tasks(),
        data_root: data_root.to_path_buf(),
        target_return: eval_target_return(
            config.suite,
            data.prompts.as_ref().unwrap_or(&data.history),
        ),
        final_loss,
        adaptor: None,
    };
    let resumed_on_a_snapshot = snapshot_every > 0
        && trainer.next_step > 0
        && trainer.next_step < config.steps
        && trainer.next_step % snapshot_every == 0;
    if resumed_on_a_snapshot && !snapshot_dir(out, trainer.next_step).is_dir() {
        // Killed between the stopped run's save and the snapshot's.
        let dir = snapshot_dir(out, trainer.next_step);
        trainer.save(&checkpoint_at(&trainer, trainer.window_loss()), &dir)?;
        on_event(DtEvent::Saved { dir });
    }
    let checkpoint = loop {
        let until = match snapshot_every {
            0 => config.steps,
            every => ((trainer.next_step / every + 1) * every).min(config.steps),
        };
        let loss = trainer.run(until, report_every, Some(&stopped_run), on_event)?;
        if until == config.steps {
            break checkpoint_at(&trainer, loss);
        }
        let dir = snapshot_dir(out, until);
        trainer.save(&checkpoint_at(&trainer, loss), &dir)?;
        on_event(DtEvent::Saved { dir });
    };
    trainer.save(&checkpoint, out)?;
    match std::fs::remove_file(&stopped_run) {
        Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
            return Err(ModelError::Write {
                path: stopped_run,
                source: e,
            });
        }
        _ => {}
    }
    on_event(DtEvent::Saved {
        dir: out.to_path_buf(),
    });
    Ok(checkpoint)
}

/// `dir`'s `config.json`, checked against the code's version and `suite`.
pub fn read_dt_config(dir: &Path, suite: Suite) -> Result<DtCheckpoint, ModelError> {
    let config_path = dir.join(CONFIG_FILE);
    let checkpoint: DtCheckpoint = read_json(
        &config_path,
        &format!("train one with `pd train dt --suite {suite}`"),
    )?;
    if checkpoint.code_version != CODE_VERSION {
        return Err(ModelError::Checkpoint {
            path: config_path,
            reason: format!(
                "made by {}, this is {CODE_VERSION}: retrain with `pd train dt --suite {suite}`",
                checkpoint.code_version
            ),
        });
    }
    if checkpoint.suite != suite {
        return Err(ModelError::Checkpoint {
            path: config_path,
            reason: format!("a {} model, not one for {suite}", checkpoint.suite),
        });
    }
    Ok(checkpoint)
}

/// Copies the checkpoint in `dir` into `out` as one that reads prompts of
/// `prompt_len` tokens (K*): the same weights, which fit any K* because
/// Prompt-DT has no positional embedding, and `segments.prompt_len` changed,
/// so every reader of the copy (the policy, the diffuser's trainer, the
/// baselines) asks for and builds prompts of that length. The prompt-length
/// ablation tunes and evaluates on such copies.
pub fn with_prompt_len(
    dir: &Path,
    suite: Suite,
    prompt_len: usize,
    out: &Path,
) -> Result<DtCheckpoint, ModelError> {
    let mut checkpoint = read_dt_config(dir, suite)?;
    checkpoint.segments.prompt_len = prompt_len;
    checkpoint.segments.check()?;
    let (from, to) = (dir.join(WEIGHTS_FILE), out.join(WEIGHTS_FILE));
    let weights = std::fs::read(&from).map_err(|e| ModelError::Checkpoint {
        path: from.clone(),
        reason: e.to_string(),
    })?;
    pd_numerics::atomic::write_atomically(&to, &weights).map_err(|source| ModelError::Write {
        path: to.clone(),
        source,
    })?;
    write_config(&checkpoint, out)?;
    Ok(checkpoint)
}

/// A model built by `build` on the weights in `dir`: as variables of
/// `varmap` (trainable), or with no var map as plain tensors (frozen: no
/// gradient is ever computed for them).
pub(crate) fn build_on_weights<M>(
    dir: &Path,
    varmap: Option<&mut VarMap>,
    build: impl FnOnce(VarBuilder) -> candle_core::Result<M>,
) -> Result<M, ModelError> {
    let weights = dir.join(WEIGHTS_FILE);
    let bad = |e: candle_core::Error| ModelError::Checkpoint {
        path: weights.clone(),
        reason: e.to_string(),
    };
    match varmap {
        Some(varmap) => {
            let model = build(VarBuilder::from_varmap(varmap, DType::F32, &Device::Cpu))?;
            varmap.load(&weights).map_err(bad)?;
            Ok(model)
        }
        None => {
            let tensors = candle_core::safetensors::load(&weights, &Device::Cpu).map_err(bad)?;
            build(VarBuilder::from_tensors(tensors, DType::F32, &Device::Cpu)).map_err(bad)
        }
    }
}

/// Loads a checkpoint written by [`train_dt`] for `suite`, its weights as
/// trainable variables of the returned model.
pub fn load_checkpoint(dir: &Path, suite: Suite) -> Result<(DtCheckpoint, PromptDt), ModelError> {
    let checkpoint = read_dt_config(dir, suite)?;
    let model = build_on_weights(dir, Some(&mut VarMap::new()), |vb| {
        PromptDt::new(checkpoint.model.clone(), vb)
    })?;
    Ok((checkpoint, model))
}

/// Loads a checkpoint with its weights as plain tensors: no gradient is
/// ever computed for them (inference, and the frozen PLM of the diffuser).
pub fn load_frozen(dir: &Path, suite: Suite) -> Result<(DtCheckpoint, PromptDt), ModelError> {
    let checkpoint = read_dt_config(dir, suite)?;
    let model = build_on_weights(dir, None, |vb| PromptDt::new(checkpoint.model.clone(), vb))?;
    Ok((checkpoint, model))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tokens(batch: usize, steps: usize, config: &PromptDtConfig) -> Tokens {
        let dev = Device::Cpu;
        let mask: Vec<f32> = (0..batch * steps)
            .map(|i| {
                if i % steps < (i / steps) % 3 {
                    0.0
                } else {
                    1.0
                }
            })
            .collect();
        Tokens {
            states: Tensor::randn(0f32, 1.0, (batch, steps, config.state_dim), &dev).unwrap(),
            actions: Tensor::rand(-1f32, 1.0, (batch, steps, config.act_dim), &dev).unwrap(),
            returns_to_go: Tensor::randn(0f32, 1.0, (batch, steps, 1), &dev).unwrap(),
            timesteps: Tensor::arange(0u32, steps as u32, &dev)
                .unwrap()
                .unsqueeze(0)
                .unwrap()
                .repeat((batch, 1))
                .unwrap(),
            mask: Tensor::from_vec(mask, (batch, steps), &dev).unwrap(),
        }
    }

    /// A batch of 70 segments (parts of 23, 23 and 24), left-padded
    /// differently, some steps masked: without dropout, the summed parts
    /// are the whole batch's loss and gradient; with it, one thread and two
    /// give the same values bit for bit.
    #[test]
    fn the_parts_gradients_sum_to_the_whole_batchs() {
        let config = PromptDtConfig {
            dropout: 0.0,
            ..PromptDtConfig::new(5, 3)
        };
        let varmap = VarMap::new();
        let model = PromptDt::new(config.clone(), seeded_var_builder(&varmap, 3)).unwrap();
        let (_, vars) = named_vars(&varmap);
        let (history, prompt) = (tokens(70, 7, &config), tokens(70, 2, &config));
        let whole = model
            .action_loss(&history, Some(&prompt), None, &mut Mode::Eval)
            .unwrap();
        let whole_grads = whole.backward().unwrap();
        let (loss, grads) = loss_and_gradients(
            &model,
            &vars,
            &history,
            Some(&prompt),
            &mut ChaCha8Rng::seed_from_u64(0),
        )
        .unwrap();
        let whole = f64::from(whole.to_scalar::<f32>().unwrap());
        assert!(
            (loss - whole).abs() < 1e-5 * whole,
            "parts' loss {loss}, the whole batch's {whole}"
        );
        for var in &vars {
            let (ours, theirs) = (grads.get(var).unwrap(), whole_grads.get(var).unwrap());
            let scale = theirs
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap()
                .max(1e-6);
            let diff = (ours - theirs)
                .unwrap()
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            assert!(
                diff <= 1e-4 * scale,
                "a gradient of shape {:?} differs by {diff} (largest value {scale})",
                var.dims()
            );
        }

        let dropped =
            PromptDt::new(PromptDtConfig::new(5, 3), seeded_var_builder(&varmap, 3)).unwrap();
        let on = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| {
                loss_and_gradients(
                    &dropped,
                    &vars,
                    &history,
                    Some(&prompt),
                    &mut ChaCha8Rng::seed_from_u64(1),
                )
                .unwrap()
            })
        };
        let ((one_loss, one), (two_loss, two)) = (on(1), on(2));
        assert_eq!(one_loss, two_loss);
        for var in &vars {
            assert_eq!(
                one.get(var)
                    .unwrap()
                    .flatten_all()
                    .unwrap()
                    .to_vec1::<f32>()
                    .unwrap(),
                two.get(var)
                    .unwrap()
                    .flatten_all()
                    .unwrap()
                    .to_vec1::<f32>()
                    .unwrap()
            );
        }
    }
}
