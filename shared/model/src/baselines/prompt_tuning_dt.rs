//! Prompt-Tuning DT (Hu et al. 2023), offline: the prompt's values are
//! tuned without gradients. Each iteration draws `population / 2` Gaussian
//! directions ε_i and scores the antithetic candidates p ± σ·ε_i by the
//! frozen Prompt-DT's action loss on one batch of the task's few-shot
//! segments (the same batch for all, so only the prompts differ). The
//! candidates are ranked, the ranks mapped to centred utilities u ∈
//! [−0.5, 0.5] (the best +0.5), and the prompt moves along the
//! rank-weighted directions: p ← p + lr · Σ u_i ε_i / (n σ). Ranking, not
//! the raw losses, is what makes the step a preference-ranking one.

use std::path::Path;

use candle_core::{Device, Tensor};
use pd_data::{Dataset, SegmentSampler, Segments};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

use super::{
    TuneReport, TunedPrompt, first_and_final, initial_prompt, parameter_count, prompt_tokens,
    prompt_values, real_tokens,
};
use crate::ModelError;
use crate::frozen_plm::FrozenPlm;
use crate::prompt_dt::{Mode, tokens_from_segments};

pub const METHOD: &str = "prompt-tuning-dt";

/// The search's settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RankSettings {
    pub iterations: usize,
    /// Candidates per iteration (even: antithetic pairs).
    pub population: usize,
    /// The perturbations' scale, in the PLM's units.
    pub sigma: f64,
    pub lr: f64,
    /// History segments each candidate is scored on.
    pub batch_size: usize,
    pub seed: u64,
}

impl RankSettings {
    pub fn new(iterations: usize, seed: u64) -> RankSettings {
        RankSettings {
            iterations,
            population: 16,
            sigma: 0.1,
            lr: 0.1,
            batch_size: 16,
            seed,
        }
    }
}

/// Centred rank utilities: `losses[i]`'s rank mapped linearly to +0.5 (lowest loss) … −0.5 (highest).
pub fn rank_utilities(losses: &[f64]) -> Vec<f64> {
    let n = losses.len();
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&a, &b| losses[a].total_cmp(&losses[b]));
    let mut utilities = vec![0.0; n];
    for (rank, &i) in order.iter().enumerate() {
        utilities[i] = if n > 1 {
            0.5 - rank as f64 / (n - 1) as f64
        } else {
            0.0
        };
    }
    utilities
}

/// The PLM's action loss on `history` for each candidate prompt (rows of
/// `candidates`, each `[R·width]`), in one forward pass.
fn score(
    plm: &FrozenPlm,
    history: &Segments,
    candidates: &[Vec<f32>],
    like: &Segments,
) -> Result<Vec<f64>, ModelError> {
    let width = like.obs_dim + like.act_dim + 1;
    let b = history.count;
    let history_rows: Vec<&Segments> = std::iter::repeat_n(history, candidates.len()).collect();
    let history = tokens_from_segments(&Segments::concat(&history_rows), &Device::Cpu)?;
    let prompts = candidates
        .iter()
        .map(|c| {
            prompt_tokens(
                &Tensor::from_slice(c, (c.len() / width, width), &Device::Cpu)?,
                like,
                b,
            )
        })
        .collect::<Result<Vec<_>, ModelError>>()?;
    let cat = |f: fn(&crate::Tokens) -> &Tensor| {
        Tensor::cat(&prompts.iter().map(f).collect::<Vec<_>>(), 0)
    };
    let prompt = crate::Tokens {
        states: cat(|t| &t.states)?,
        actions: cat(|t| &t.actions)?,
        returns_to_go: cat(|t| &t.returns_to_go)?,
        timesteps: cat(|t| &t.timesteps)?,
        mask: cat(|t| &t.mask)?,
    };
    let predicted = plm
        .model
        .forward(&history, Some(&prompt), None, &mut Mode::Eval)?;
    let mask = history.mask.unsqueeze(2)?;
    let squared = (predicted - &history.actions)?
        .sqr()?
        .broadcast_mul(&mask)?;
    // Per candidate: its B rows' squared error over their unmasked values.
    let per_row: Vec<f32> = squared.sum((1, 2))?.to_vec1()?;
    let counts: Vec<f32> = mask.sum((1, 2))?.to_vec1()?;
    let act_dim = like.act_dim as f64;
    Ok(per_row
        .chunks(b)
        .zip(counts.chunks(b))
        .map(|(e, n)| {
            e.iter().map(|&v| f64::from(v)).sum::<f64>()
                / (n.iter().map(|&v| f64::from(v)).sum::<f64>() * act_dim).max(1.0)
        })
        .collect())
}

/// Tunes a prompt for `task` of the PLM in `plm_dir`, starting from an episode of `init`.
pub fn tune(
    plm_dir: &Path,
    task: usize,
    data: &Dataset,
    init: &Dataset,
    settings: &RankSettings,
) -> Result<(TunedPrompt, TuneReport), ModelError> {
    pd_numerics::heap::keep_tensors_on_the_heap();
    if settings.population < 2 || !settings.population.is_multiple_of(2) {
        return Err(ModelError::Prompt {
            reason: format!(
                "Prompt-Tuning DT needs an even population of at least 2, not {}",
                settings.population
            ),
        });
    }
    let plm = FrozenPlm::load(plm_dir, data.suite())?;
    let checkpoint = &plm.checkpoint;
    let sampler = SegmentSampler::new(
        checkpoint.segments,
        &checkpoint.state_stats,
        &[data],
        &[data],
    )?;
    let start = initial_prompt(init, checkpoint, settings.seed)?;
    let mut prompt = prompt_values(&start);
    let mut rng = ChaCha8Rng::seed_from_u64(settings.seed);
    let mut losses = Vec::with_capacity(settings.iterations);
    let pairs = settings.population / 2;
    for _ in 0..settings.iterations {
        let batch = sampler.sample_task(task, settings.batch_size, &mut rng)?;
        let directions: Vec<Vec<f32>> = (0..pairs)
            .map(|_| {
                (0..prompt.len())
                    .map(|_| StandardNormal.sample(&mut rng))
                    .collect()
            })
            .collect();
        let mut candidates = vec![prompt.clone()];
        for d in &directions {
            for sign in [1.0f32, -1.0] {
                candidates.push(
                    prompt
                        .iter()
                        .zip(d)
                        .map(|(p, e)| p + sign * settings.sigma as f32 * e)
                        .collect(),
                );
            }
        }
        let scores = score(&plm, &batch.history, &candidates, &start)?;
        losses.push(scores[0]);
        let utilities = rank_utilities(&scores[1..]);
        let step = settings.lr / (settings.population as f64 * settings.sigma);
        for (pair, d) in directions.iter().enumerate() {
            let weight = (utilities[2 * pair] - utilities[2 * pair + 1]) * step;
            prompt
                .iter_mut()
                .zip(d)
                .for_each(|(p, e)| *p += (weight * f64::from(*e)) as f32);
        }
    }
    let (first_loss, final_loss) = first_and_final(&losses);
    let report = TuneReport {
        tuned_parameters: real_tokens(&start) * (start.obs_dim + start.act_dim + 1),
        plm_parameters: parameter_count(plm_dir)?,
        first_loss,
        final_loss,
    };
    Ok((
        TunedPrompt::from_model_units(checkpoint, task, METHOD, &prompt, &start),
        report,
    ))
}
