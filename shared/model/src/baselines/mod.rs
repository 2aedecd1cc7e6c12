//! The paper's baselines, each tuning something of the same frozen
//! Prompt-DT on one test task's data (docs/design.md). One module per
//! method, read on its own like CleanRL's files; they share only the PLM,
//! the data and what this module holds.
//!
//! - [`soft_prompt`]: the prompt tensor itself, tuned with AdamW.
//! - [`adaptor`]: per-layer bottleneck modules with FiLM; the PLM frozen.
//! - [`prompt_dt_ft`]: every weight (Prompt-DT-FT, and -FT-Full on the task's full data).
//! - [`prompt_tuning_dt`]: the prompt, gradient-free, by ranked Gaussian perturbations.
//!
//! A tuned prompt is kept as a [`TunedPrompt`] (`prompt.json`), which the
//! prompt service's `tuned` source serves; the two weight-tuning methods
//! write a Prompt-DT checkpoint folder, which the policy loads as any other.

pub mod adaptor;
pub mod prompt_dt_ft;
pub mod prompt_tuning_dt;
pub mod soft_prompt;

use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use pd_data::{Dataset, Segments};
use pd_sim::Suite;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::ModelError;
use crate::checkpoint::{WEIGHTS_FILE, read_json};
use crate::prompt_dt::Tokens;
use crate::train_dt::DtCheckpoint;

/// The optimisation settings the gradient baselines share.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TuneSettings {
    pub steps: usize,
    pub batch_size: usize,
    pub lr: f64,
    pub weight_decay: f64,
    pub clip_norm: f64,
    pub seed: u64,
}

impl TuneSettings {
    /// The paper's fine-tuning optimiser (AdamW, lr and weight decay 1e-4,
    /// clip 0.25, batch 32) for `steps` steps.
    pub fn paper(steps: usize, seed: u64) -> TuneSettings {
        TuneSettings {
            steps,
            batch_size: 32,
            lr: 1e-4,
            weight_decay: 1e-4,
            clip_norm: 0.25,
            seed,
        }
    }
}

/// What a tuning run reports: its size beside the PLM's, and its loss.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TuneReport {
    /// Parameters the method changes.
    pub tuned_parameters: usize,
    /// Parameters of the PLM it tunes.
    pub plm_parameters: usize,
    /// The offline action loss on the task's data before and after (mean
    /// over the first and the last tenth of the steps).
    pub first_loss: f64,
    pub final_loss: f64,
}

/// The number of values in a checkpoint's weights file.
pub fn parameter_count(dir: &Path) -> Result<usize, ModelError> {
    let path = dir.join(WEIGHTS_FILE);
    let tensors = candle_core::safetensors::load(&path, &Device::Cpu).map_err(|e| {
        ModelError::Checkpoint {
            path: path.clone(),
            reason: e.to_string(),
        }
    })?;
    Ok(tensors.values().map(Tensor::elem_count).sum())
}

/// The prompt a prompt-tuning method starts from: the tail of one episode
/// of `dataset` (the task's expert, medium or random few-shot data), the
/// episode drawn by `seed`, in the PLM's units (states normalised,
/// returns-to-go scaled).
pub fn initial_prompt(
    dataset: &Dataset,
    plm: &DtCheckpoint,
    seed: u64,
) -> Result<Segments, ModelError> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let episode = dataset
        .episode(rng.random_range(0..dataset.num_episodes().max(1)))
        .ok_or_else(|| ModelError::Prompt {
            reason: format!("{}: no episodes to start a prompt from", dataset.key()),
        })?;
    Ok(Segments::prompt(&episode, &plm.state_stats, &plm.segments)?)
}

/// The mean of the first and of the last tenth of `losses`.
pub fn first_and_final(losses: &[f64]) -> (f64, f64) {
    let tenth = (losses.len() / 10).max(1);
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
    (
        mean(&losses[..tenth.min(losses.len())]),
        mean(&losses[losses.len().saturating_sub(tenth)..]),
    )
}

/// The folder's tuned prompt file.
pub const PROMPT_FILE: &str = "prompt.json";

/// One task's tuned prompt in raw units, as the prompt service sends
/// prompts: states as observed, returns-to-go unscaled. Only real tokens
/// (no padding) are kept.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TunedPrompt {
    pub suite: Suite,
    pub task: usize,
    /// The method that tuned it.
    pub method: String,
    pub returns_to_go: Vec<f32>,
    /// `[K*, obs_dim]`, row-major.
    pub states: Vec<f32>,
    /// `[K*, act_dim]`, row-major.
    pub actions: Vec<f32>,
    pub timesteps: Vec<u32>,
}

impl TunedPrompt {
    /// From prompt values in the PLM's units: `values` is `[K*, obs_dim +
    /// act_dim + 1]` (state, action, return-to-go) of the real tokens of
    /// `like`, whose timesteps it keeps.
    pub fn from_model_units(
        plm: &DtCheckpoint,
        task: usize,
        method: &str,
        values: &[f32],
        like: &Segments,
    ) -> TunedPrompt {
        let (obs_dim, act_dim) = (like.obs_dim, like.act_dim);
        let width = obs_dim + act_dim + 1;
        let stats = &plm.state_stats;
        let real: Vec<usize> = (0..like.len).filter(|&k| like.mask[k] > 0.0).collect();
        let mut prompt = TunedPrompt {
            suite: plm.suite,
            task,
            method: method.to_string(),
            returns_to_go: Vec::new(),
            states: Vec::new(),
            actions: Vec::new(),
            timesteps: Vec::new(),
        };
        for (row, &k) in values.chunks_exact(width).zip(&real) {
            prompt.states.extend(
                row[..obs_dim]
                    .iter()
                    .zip(stats.mean.iter().zip(&stats.std))
                    .map(|(s, (m, d))| s * d + m),
            );
            prompt
                .actions
                .extend_from_slice(&row[obs_dim..obs_dim + act_dim]);
            prompt
                .returns_to_go
                .push(row[obs_dim + act_dim] * plm.segments.rtg_scale);
            prompt.timesteps.push(like.timesteps[k]);
        }
        prompt
    }

    pub fn save(&self, dir: &Path) -> Result<PathBuf, ModelError> {
        let path = dir.join(PROMPT_FILE);
        let mut json = serde_json::to_vec_pretty(self).expect("plain data serialises");
        json.push(b'\n');
        pd_numerics::atomic::write_atomically(&path, &json).map_err(|source| {
            ModelError::Write {
                path: path.clone(),
                source,
            }
        })?;
        Ok(path)
    }

    /// The prompt in `dir`, checked to be one for `suite`'s `task` with consistent widths.
    pub fn load(dir: &Path, suite: Suite, task: usize) -> Result<TunedPrompt, ModelError> {
        let path = dir.join(PROMPT_FILE);
        let prompt: TunedPrompt = read_json(
            &path,
            &format!(
                "tune one with `pd experiment` (soft-prompt or prompt-tuning-dt) for {suite} task {task}"
            ),
        )?;
        let info = suite.info();
        let n = prompt.timesteps.len();
        let bad = |reason: String| {
            Err(ModelError::Checkpoint {
                path: path.clone(),
                reason,
            })
        };
        if prompt.suite != suite || prompt.task != task {
            return bad(format!(
                "a prompt for {} task {}, not for {suite} task {task}",
                prompt.suite, prompt.task
            ));
        }
        if n == 0
            || prompt.returns_to_go.len() != n
            || prompt.states.len() != n * info.obs_dim
            || prompt.actions.len() != n * info.act_dim
        {
            return bad(format!(
                "field widths do not fit {n} tokens of {} state and {} action values",
                info.obs_dim, info.act_dim
            ));
        }
        if !prompt
            .states
            .iter()
            .chain(&prompt.actions)
            .chain(&prompt.returns_to_go)
            .all(|v| v.is_finite())
        {
            return bad("holds a value that is not finite".into());
        }
        Ok(prompt)
    }
}

/// The number of real (unpadded) tokens of a one-prompt `segments`.
fn real_tokens(segments: &Segments) -> usize {
    segments.mask.iter().filter(|&&m| m > 0.0).count()
}

/// The values `[K*, obs_dim + act_dim + 1]` (state, action, return-to-go)
/// of the real tokens of a one-prompt `segments`, in its units.
fn prompt_values(segments: &Segments) -> Vec<f32> {
    let (obs_dim, act_dim) = (segments.obs_dim, segments.act_dim);
    (0..segments.len)
        .filter(|&k| segments.mask[k] > 0.0)
        .flat_map(|k| {
            segments.states[k * obs_dim..(k + 1) * obs_dim]
                .iter()
                .chain(&segments.actions[k * act_dim..(k + 1) * act_dim])
                .chain([&segments.returns_to_go[k]])
                .copied()
                .collect::<Vec<_>>()
        })
        .collect()
}

/// `batch` copies of a prompt whose real tokens' values are `values
/// [R, obs_dim + act_dim + 1]` (a tensor, so gradients may reach it), laid
/// out as `like` (one prompt: its padding, timesteps and mask).
fn prompt_tokens(values: &Tensor, like: &Segments, batch: usize) -> Result<Tokens, ModelError> {
    let (obs_dim, act_dim, len) = (like.obs_dim, like.act_dim, like.len);
    let pad = like.mask.iter().take_while(|&&m| m == 0.0).count();
    let padded = |from: usize, width: usize| -> candle_core::Result<Tensor> {
        let part = values.narrow(1, from, width)?;
        let part = if pad > 0 {
            Tensor::cat(
                &[
                    &Tensor::zeros((pad, width), part.dtype(), part.device())?,
                    &part,
                ],
                0,
            )?
        } else {
            part
        };
        part.unsqueeze(0)?
            .broadcast_as((batch, len, width))?
            .contiguous()
    };
    let repeat = |v: &[f32]| {
        v.iter()
            .copied()
            .cycle()
            .take(v.len() * batch)
            .collect::<Vec<f32>>()
    };
    Ok(Tokens {
        states: padded(0, obs_dim)?,
        actions: padded(obs_dim, act_dim)?,
        returns_to_go: padded(obs_dim + act_dim, 1)?,
        timesteps: Tensor::from_vec(
            like.timesteps
                .iter()
                .copied()
                .cycle()
                .take(len * batch)
                .collect::<Vec<u32>>(),
            (batch, len),
            &Device::Cpu,
        )?,
        mask: Tensor::from_vec(repeat(&like.mask), (batch, len), &Device::Cpu)?,
    })
}
