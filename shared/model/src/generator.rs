//! The prompt generator a trainer tunes and the prompt service runs: the
//! diffusion model (Prompt Diffuser) or, for the paper's generator
//! ablation, a VAE of about the same size. Both map the condition y to a
//! prompt x⁰ with gradients kept, so the same guided update trains either.

use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;
use rand::Rng;

use crate::prompt_diffuser::GeneratorKind;
use crate::prompt_diffuser::{DiffuserConfig, OnStepWithEstimate, PromptDiffuser};
use crate::prompt_vae::PromptVae;

/// A generator of either kind.
pub enum PromptGenerator {
    Diffusion(PromptDiffuser),
    Vae(PromptVae),
}

impl PromptGenerator {
    /// The kind `config.generator` names.
    pub fn new(config: DiffuserConfig, vb: VarBuilder) -> Result<PromptGenerator> {
        Ok(match config.generator {
            GeneratorKind::Diffusion => {
                PromptGenerator::Diffusion(PromptDiffuser::new(config, vb)?)
            }
            GeneratorKind::Vae => PromptGenerator::Vae(PromptVae::new(config, vb)?),
        })
    }

    pub fn config(&self) -> &DiffuserConfig {
        match self {
            PromptGenerator::Diffusion(d) => d.config(),
            PromptGenerator::Vae(v) => v.config(),
        }
    }

    /// The generative loss on scaled prompts `x0` given scaled `y`: L_DM, or the VAE's negative ELBO.
    pub fn generative_loss(&self, x0: &Tensor, y: &Tensor, rng: &mut impl Rng) -> Result<Tensor> {
        match self {
            PromptGenerator::Diffusion(d) => d.dm_loss(x0, y, rng),
            PromptGenerator::Vae(v) => v.loss(x0, y, rng),
        }
    }

    /// Scaled prompts for scaled `y`; `on_step(k, x^k)` sees every step of the chain (the VAE has one, k = 0).
    pub fn sample(
        &self,
        y: &Tensor,
        temperature: f64,
        rng: &mut impl Rng,
        on_step: &mut dyn FnMut(usize, &Tensor) -> Result<()>,
    ) -> Result<Tensor> {
        match self {
            PromptGenerator::Diffusion(d) => d.sample(y, temperature, rng, on_step),
            PromptGenerator::Vae(v) => v.sample(y, temperature, rng, on_step),
        }
    }

    /// [`Self::sample`] with the diffuser's x̂⁰ beside each x^k
    /// ([`crate::PromptDiffuser::sample_with_estimates`]); the VAE's one
    /// step has none.
    pub fn sample_with_estimates(
        &self,
        y: &Tensor,
        temperature: f64,
        rng: &mut impl Rng,
        on_step: &mut OnStepWithEstimate<'_>,
    ) -> Result<Tensor> {
        match self {
            PromptGenerator::Diffusion(d) => d.sample_with_estimates(y, temperature, rng, on_step),
            PromptGenerator::Vae(v) => {
                v.sample(y, temperature, rng, &mut |k, x| on_step(k, x, None))
            }
        }
    }

    /// The steps before x⁰ that `sample` shows: N, or 0 for the VAE.
    pub fn chain_steps(&self) -> usize {
        match self {
            PromptGenerator::Diffusion(d) => d.config().steps,
            PromptGenerator::Vae(_) => 0,
        }
    }
}
