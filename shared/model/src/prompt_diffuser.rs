//! Prompt Diffuser's generator (Hu et al. 2024): a conditional DDPM over the
//! K* tokens of a trajectory prompt. Read top to bottom: the config, the
//! noise schedule, the min/max normaliser, the noise model ε_θ, and the
//! diffuser with its two uses, the noise-prediction loss L_DM and the
//! reverse chain.
//!
//! x⁰ is the prompt's K* × (state, action, reward) tokens, each feature
//! scaled to [−1, 1] by its min and max over the training prompts; the
//! condition y is the K* × (return-to-go, timestep) of the same steps, scaled
//! the same way. ε_θ is a 3-layer MLP (256 hidden, Mish) on [x^k, y, e(k)],
//! e(k) a sinusoidal embedding of the step. The schedule is improved-
//! diffusion's cosine one (or its linear one); the reverse chain uses the small (posterior)
//! variance, times a temperature β (below 1: low-temperature sampling;
//! 0: deterministic given x^N).
//!
//! The reverse chain is ordinary candle operations: built on a `VarMap`'s
//! variables it keeps the graph, so a loss on the sampled x⁰ reaches every
//! ε_θ call of the chain (L_DT); built on plain tensors it is inference only.

use candle_core::{Device, Result, Tensor};
use candle_nn::VarBuilder;
use rand::Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use crate::fused::{Linear, mish};

/// The smallest and largest number of diffusion steps a model may have.
pub const STEPS_RANGE: std::ops::RangeInclusive<usize> = 5..=1000;

/// Which model writes the prompts.
#[derive(
    Debug, Clone, Copy, Default, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize,
)]
#[serde(rename_all = "lowercase")]
pub enum GeneratorKind {
    /// The conditional DDPM (Prompt Diffuser).
    #[default]
    Diffusion,
    /// A conditional VAE (the ablation).
    Vae,
}

impl GeneratorKind {
    pub const ALL: [GeneratorKind; 2] = [GeneratorKind::Diffusion, GeneratorKind::Vae];

    pub fn name(self) -> &'static str {
        match self {
            GeneratorKind::Diffusion => "diffusion",
            GeneratorKind::Vae => "vae",
        }
    }
}

impl std::fmt::Display for GeneratorKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for GeneratorKind {
    type Err = String;

    fn from_str(name: &str) -> std::result::Result<GeneratorKind, String> {
        GeneratorKind::ALL
            .into_iter()
            .find(|g| g.name() == name)
            .ok_or_else(|| format!("unknown generator '{name}': expected diffusion or vae"))
    }
}

/// The noise schedule β_1..β_N.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum NoiseSchedule {
    /// improved-diffusion's cosine schedule, β capped at 0.999.
    #[default]
    Cosine,
    /// DDPM's linear schedule as improved-diffusion scales it to N steps
    /// (its default): β from 0.1/N to 20/N.
    Linear,
}

impl NoiseSchedule {
    pub const ALL: [NoiseSchedule; 2] = [NoiseSchedule::Cosine, NoiseSchedule::Linear];

    pub fn name(self) -> &'static str {
        match self {
            NoiseSchedule::Cosine => "cosine",
            NoiseSchedule::Linear => "linear",
        }
    }
}

impl std::fmt::Display for NoiseSchedule {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for NoiseSchedule {
    type Err = String;

    fn from_str(name: &str) -> std::result::Result<NoiseSchedule, String> {
        NoiseSchedule::ALL
            .into_iter()
            .find(|g| g.name() == name)
            .ok_or_else(|| format!("unknown noise schedule '{name}': expected cosine or linear"))
    }
}

/// The generator's shape (docs/design.md).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DiffuserConfig {
    pub obs_dim: usize,
    pub act_dim: usize,
    /// K*, the prompt's length in steps.
    pub prompt_len: usize,
    pub hidden: usize,
    /// N, the number of diffusion steps.
    pub steps: usize,
    /// Width of the sinusoidal step embedding.
    pub step_embedding: usize,
    /// The model that writes the prompts (absent in checkpoints made before the VAE ablation: diffusion).
    #[serde(default)]
    pub generator: GeneratorKind,
    /// β's schedule (absent in checkpoints made before the linear one: cosine).
    #[serde(default)]
    pub schedule: NoiseSchedule,
}

impl DiffuserConfig {
    /// K* = 5 tokens, 256 hidden, N = 100 steps.
    pub fn new(obs_dim: usize, act_dim: usize) -> DiffuserConfig {
        DiffuserConfig {
            obs_dim,
            act_dim,
            prompt_len: pd_data::PROMPT_LEN,
            hidden: 256,
            steps: 100,
            step_embedding: 32,
            generator: GeneratorKind::Diffusion,
            schedule: NoiseSchedule::Cosine,
        }
    }

    /// The number of weights of ε_θ.
    pub fn parameters(&self) -> usize {
        let linear = |inputs: usize, outputs: usize| inputs * outputs + outputs;
        linear(
            self.x_len() + self.y_len() + self.step_embedding,
            self.hidden,
        ) + linear(self.hidden, self.hidden)
            + linear(self.hidden, self.x_len())
    }

    /// Values per token of x⁰: state, action, reward.
    pub fn token_dim(&self) -> usize {
        self.obs_dim + self.act_dim + 1
    }

    /// Values per token of y: return-to-go, timestep.
    pub const CONDITION_DIM: usize = 2;

    fn x_len(&self) -> usize {
        self.prompt_len * self.token_dim()
    }

    fn y_len(&self) -> usize {
        self.prompt_len * Self::CONDITION_DIM
    }
}

/// β_k and the quantities of q(x^k | x⁰) and of the posterior
/// q(x^{k−1} | x^k, x⁰), for k = 1..=N stored at index k − 1.
#[derive(Debug, Clone)]
pub struct Schedule {
    pub betas: Vec<f64>,
    /// ᾱ_k = Π_{j ≤ k} (1 − β_j)
    pub alpha_bars: Vec<f64>,
}

/// improved-diffusion's offset s of the cosine schedule, and its cap on β.
const COSINE_OFFSET: f64 = 0.008;
const MAX_BETA: f64 = 0.999;

/// What sees each step of the reverse chain with its x̂⁰:
/// `(k, x^k, Some(x̂⁰))` for k ≥ 1, then `(0, x⁰, None)`.
pub type OnStepWithEstimate<'a> = dyn FnMut(usize, &Tensor, Option<&Tensor>) -> Result<()> + 'a;

impl Schedule {
    /// The schedule `kind` over `steps` steps.
    pub fn new(kind: NoiseSchedule, steps: usize) -> Schedule {
        match kind {
            NoiseSchedule::Cosine => Schedule::cosine(steps),
            NoiseSchedule::Linear => Schedule::linear(steps),
        }
    }

    /// β_k evenly from 0.0001·1000/N to 0.02·1000/N (improved-diffusion's
    /// `linear`, DDPM's 1000-step schedule scaled to N steps).
    pub fn linear(steps: usize) -> Schedule {
        let scale = 1000.0 / steps as f64;
        let (first, last) = (1e-4 * scale, 0.02 * scale);
        let betas: Vec<f64> = (0..steps)
            .map(|i| first + (last - first) * i as f64 / (steps - 1).max(1) as f64)
            .collect();
        Schedule::from_betas(betas)
    }

    /// ᾱ(t) = cos²((t/N + s)/(1 + s)·π/2) / ᾱ(0), β_k = min(1 − ᾱ(k)/ᾱ(k − 1), 0.999).
    pub fn cosine(steps: usize) -> Schedule {
        let f = |k: usize| {
            ((k as f64 / steps as f64 + COSINE_OFFSET) / (1.0 + COSINE_OFFSET)
                * std::f64::consts::FRAC_PI_2)
                .cos()
                .powi(2)
        };
        let betas: Vec<f64> = (1..=steps)
            .map(|k| (1.0 - f(k) / f(k - 1)).min(MAX_BETA))
            .collect();
        Schedule::from_betas(betas)
    }

    fn from_betas(betas: Vec<f64>) -> Schedule {
        let alpha_bars = betas.iter().scan(1.0, |product, beta| {
            *product *= 1.0 - beta;
            Some(*product)
        });
        Schedule {
            alpha_bars: alpha_bars.collect(),
            betas,
        }
    }

    pub fn steps(&self) -> usize {
        self.betas.len()
    }

    /// ᾱ_k, with ᾱ_0 = 1.
    pub fn alpha_bar(&self, k: usize) -> f64 {
        if k == 0 { 1.0 } else { self.alpha_bars[k - 1] }
    }

    /// The posterior q(x^{k−1} | x^k, x⁰) = N(c₀·x⁰ + c_k·x^k, σ²): (c₀, c_k, σ²).
    pub fn posterior(&self, k: usize) -> (f64, f64, f64) {
        let (beta, bar, bar_prev) = (self.betas[k - 1], self.alpha_bar(k), self.alpha_bar(k - 1));
        (
            beta * bar_prev.sqrt() / (1.0 - bar),
            (1.0 - bar_prev) * (1.0 - beta).sqrt() / (1.0 - bar),
            beta * (1.0 - bar_prev) / (1.0 - bar),
        )
    }
}

/// Per-feature min/max scaling to [−1, 1]; a feature that never varies maps to 0 and back to its value.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MinMax {
    pub min: Vec<f32>,
    pub max: Vec<f32>,
}

impl MinMax {
    /// The ranges of `rows` (each `width` values).
    pub fn fit(rows: &[f32], width: usize) -> MinMax {
        let mut scaler = MinMax {
            min: vec![f32::INFINITY; width],
            max: vec![f32::NEG_INFINITY; width],
        };
        for row in rows.chunks_exact(width) {
            for (i, &v) in row.iter().enumerate() {
                scaler.min[i] = scaler.min[i].min(v);
                scaler.max[i] = scaler.max[i].max(v);
            }
        }
        scaler
    }

    /// `[1, 1, width]` tensors: the centre, and the half range (with
    /// `floor_zero`, 1 where the range is 0, so dividing by it is safe).
    fn affine(&self, device: &Device, floor_zero: bool) -> Result<(Tensor, Tensor)> {
        let width = self.min.len();
        let centre: Vec<f32> = self
            .min
            .iter()
            .zip(&self.max)
            .map(|(lo, hi)| (hi + lo) / 2.0)
            .collect();
        let half: Vec<f32> = self
            .min
            .iter()
            .zip(&self.max)
            .map(|(lo, hi)| (hi - lo) / 2.0)
            .map(|h| if floor_zero && h == 0.0 { 1.0 } else { h })
            .collect();
        Ok((
            Tensor::from_vec(centre, (1, 1, width), device)?,
            Tensor::from_vec(half, (1, 1, width), device)?,
        ))
    }

    /// `raw [B, T, width]` scaled to [−1, 1].
    pub fn normalise(&self, raw: &Tensor) -> Result<Tensor> {
        let (centre, half) = self.affine(raw.device(), true)?;
        raw.broadcast_sub(&centre)?.broadcast_div(&half)
    }

    /// The inverse of [`MinMax::normalise`], differentiable in `scaled`.
    pub fn denormalise(&self, scaled: &Tensor) -> Result<Tensor> {
        let (centre, half) = self.affine(scaled.device(), false)?;
        scaled.broadcast_mul(&half)?.broadcast_add(&centre)
    }
}

/// A batch of prompts: `x0 [B, K*, obs+act+1]` (state, action, reward) and
/// the condition `y [B, K*, 2]` (return-to-go, timestep), all raw values.
#[derive(Debug, Clone)]
pub struct PromptBatch {
    pub x0: Tensor,
    pub y: Tensor,
}

/// The normalisers of a trained diffuser, from its training prompts.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PromptScaling {
    pub x: MinMax,
    pub y: MinMax,
}

/// ε_θ: 3 linear layers, Mish between them.
struct NoiseModel {
    layers: [Linear; 3],
}

impl NoiseModel {
    fn new(config: &DiffuserConfig, vb: VarBuilder) -> Result<NoiseModel> {
        let inputs = config.x_len() + config.y_len() + config.step_embedding;
        Ok(NoiseModel {
            layers: [
                Linear::new(inputs, config.hidden, vb.pp("fc1"))?,
                Linear::new(config.hidden, config.hidden, vb.pp("fc2"))?,
                Linear::new(config.hidden, config.x_len(), vb.pp("fc3"))?,
            ],
        })
    }

    /// `input [B, x + y + e]` → ε `[B, x]`.
    fn forward(&self, input: &Tensor) -> Result<Tensor> {
        let h = mish(&self.layers[0].forward(input)?)?;
        let h = mish(&self.layers[1].forward(&h)?)?;
        self.layers[2].forward(&h)
    }
}

/// Standard normal values from `rng` (candle's own `randn` is not seedable).
pub fn gaussian(rng: &mut impl Rng, shape: &[usize], device: &Device) -> Result<Tensor> {
    let n = shape.iter().product();
    let values: Vec<f32> = (0..n).map(|_| rng.sample(StandardNormal)).collect();
    Tensor::from_vec(values, shape, device)
}

/// The generator: ε_θ, its schedule and its step embeddings.
pub struct PromptDiffuser {
    config: DiffuserConfig,
    schedule: Schedule,
    /// Row k − 1 embeds step k: `[N, step_embedding]`.
    step_embeddings: Tensor,
    model: NoiseModel,
}

/// Each reverse step's x̂⁰ is clipped to the data's range, as DDPM does.
/// The clip passes its gradient straight through: a plain clamp has none
/// where it clips, which at the first, noisiest steps is nearly everywhere
/// (a fresh model at N = 100: 1 of 4320 values of ε at k = 100 got any
/// L_DT gradient), so the guidance would not reach those ε_θ calls.
const CLIP_X0: f64 = 1.0;

impl PromptDiffuser {
    pub fn new(config: DiffuserConfig, vb: VarBuilder) -> Result<PromptDiffuser> {
        if !STEPS_RANGE.contains(&config.steps) {
            candle_core::bail!(
                "{} diffusion steps: expected {} to {}",
                config.steps,
                STEPS_RANGE.start(),
                STEPS_RANGE.end()
            );
        }
        let half = config.step_embedding / 2;
        let embeddings: Vec<f32> = (1..=config.steps)
            .flat_map(|k| {
                (0..half).flat_map(move |i| {
                    let angle = k as f64 * (-(10_000f64.ln()) * i as f64 / half as f64).exp();
                    [angle.sin() as f32, angle.cos() as f32]
                })
            })
            .collect();
        let step_embeddings = Tensor::from_vec(embeddings, (config.steps, 2 * half), vb.device())?;
        let model = NoiseModel::new(
            &DiffuserConfig {
                step_embedding: 2 * half,
                ..config.clone()
            },
            vb,
        )?;
        Ok(PromptDiffuser {
            schedule: Schedule::new(config.schedule, config.steps),
            config,
            step_embeddings,
            model,
        })
    }

    pub fn config(&self) -> &DiffuserConfig {
        &self.config
    }

    pub fn schedule(&self) -> &Schedule {
        &self.schedule
    }

    /// ε_θ(x^k, y, k) for `x [B, K*, D]`, `y [B, K*, 2]` (both scaled) and one step per row.
    pub fn epsilon(&self, x: &Tensor, y: &Tensor, steps: &[usize]) -> Result<Tensor> {
        let b = x.dim(0)?;
        let rows: Vec<u32> = steps.iter().map(|&k| (k - 1) as u32).collect();
        let embedding = self
            .step_embeddings
            .index_select(&Tensor::from_vec(rows, b, x.device())?, 0)?;
        let input = Tensor::cat(&[&x.flatten_from(1)?, &y.flatten_from(1)?, &embedding], 1)?;
        self.model.forward(&input)?.reshape(x.shape())
    }

    /// x^k = √ᾱ_k·x⁰ + √(1 − ᾱ_k)·ε, per row.
    pub fn noised(&self, x0: &Tensor, steps: &[usize], noise: &Tensor) -> Result<Tensor> {
        let b = x0.dim(0)?;
        let signal: Vec<f32> = steps
            .iter()
            .map(|&k| self.schedule.alpha_bar(k).sqrt() as f32)
            .collect();
        let spread: Vec<f32> = steps
            .iter()
            .map(|&k| (1.0 - self.schedule.alpha_bar(k)).sqrt() as f32)
            .collect();
        let column = |v: Vec<f32>| Tensor::from_vec(v, (b, 1, 1), x0.device());
        x0.broadcast_mul(&column(signal)?)? + noise.broadcast_mul(&column(spread)?)?
    }

    /// L_DM: the noise-prediction MSE at a step drawn uniformly per row, `x0` and `y` scaled.
    pub fn dm_loss(&self, x0: &Tensor, y: &Tensor, rng: &mut impl Rng) -> Result<Tensor> {
        let steps: Vec<usize> = (0..x0.dim(0)?)
            .map(|_| rng.random_range(1..=self.config.steps))
            .collect();
        let noise = gaussian(rng, x0.dims(), x0.device())?;
        let predicted = self.epsilon(&self.noised(x0, &steps, &noise)?, y, &steps)?;
        (predicted - noise)?.sqr()?.mean_all()
    }

    /// x⁰ (scaled) from x^N ~ N(0, I) by the reverse chain, conditioned on
    /// `y [B, K*, 2]` (scaled). `on_step(k, x^k)` sees x^N first and x⁰ last.
    pub fn sample(
        &self,
        y: &Tensor,
        temperature: f64,
        rng: &mut impl Rng,
        on_step: &mut dyn FnMut(usize, &Tensor) -> Result<()>,
    ) -> Result<Tensor> {
        self.sample_with_estimates(y, temperature, rng, &mut |k, x, _| on_step(k, x))
    }

    /// [`Self::sample`], showing with each x^k (k ≥ 1) the clipped x̂⁰ that
    /// ε_θ's prediction at step k makes of it, the estimate step k's
    /// posterior mean is built on: `on_step(k, x^k, Some(x̂⁰))` for k = N … 1,
    /// then `on_step(0, x⁰, None)`. The chain, and every draw from `rng`,
    /// is [`Self::sample`]'s.
    pub fn sample_with_estimates(
        &self,
        y: &Tensor,
        temperature: f64,
        rng: &mut impl Rng,
        on_step: &mut OnStepWithEstimate<'_>,
    ) -> Result<Tensor> {
        check_temperature(temperature)?;
        let b = y.dim(0)?;
        let mut x = gaussian(
            rng,
            &[b, self.config.prompt_len, self.config.token_dim()],
            y.device(),
        )?;
        for k in (1..=self.config.steps).rev() {
            let epsilon = self.epsilon(&x, y, &vec![k; b])?;
            let (x0, next) = self.denoise_parts(&x, &epsilon, k, temperature, rng)?;
            on_step(k, &x, Some(&x0))?;
            x = next;
        }
        on_step(0, &x, None)?;
        Ok(x)
    }

    /// x^{k−1} from x^k and ε_θ's prediction for it: the posterior mean
    /// given the clipped x̂⁰, plus the posterior noise (variance times
    /// `temperature`) unless k = 1.
    pub fn denoise_step(
        &self,
        x: &Tensor,
        epsilon: &Tensor,
        k: usize,
        temperature: f64,
        rng: &mut impl Rng,
    ) -> Result<Tensor> {
        Ok(self.denoise_parts(x, epsilon, k, temperature, rng)?.1)
    }

    /// [`Self::denoise_step`]'s clipped x̂⁰ (its gradient passed straight
    /// through the clip) and x^{k−1}.
    fn denoise_parts(
        &self,
        x: &Tensor,
        epsilon: &Tensor,
        k: usize,
        temperature: f64,
        rng: &mut impl Rng,
    ) -> Result<(Tensor, Tensor)> {
        let bar = self.schedule.alpha_bar(k);
        let raw = ((x * (1.0 / bar).sqrt())? - (epsilon * (1.0 / bar - 1.0).sqrt())?)?;
        let x0 = (&raw + (raw.clamp(-CLIP_X0, CLIP_X0)? - &raw)?.detach())?;
        let (c0, ck, variance) = self.schedule.posterior(k);
        let mean = ((&x0 * c0)? + (x * ck)?)?;
        if k == 1 || temperature == 0.0 {
            return Ok((x0, mean));
        }
        let next =
            (mean + (gaussian(rng, x.dims(), x.device())? * (temperature * variance).sqrt())?)?;
        Ok((x0, next))
    }
}

/// β multiplies the posterior variance: 0 is deterministic given x^N, below
/// 1 is low-temperature sampling, 1 is DDPM's own.
pub fn check_temperature(temperature: f64) -> Result<()> {
    if !(0.0..=1.0).contains(&temperature) {
        candle_core::bail!("sampling temperature {temperature}: expected 0 ≤ β ≤ 1");
    }
    Ok(())
}
