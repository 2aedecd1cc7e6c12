//! The generator ablation: a conditional VAE over the same prompt tokens x⁰
//! and condition y as [`crate::prompt_diffuser`], of about the same size,
//! trained and guided by the same code. Read top to bottom: the size
//! matching, the encoder and decoder, the loss, sampling.
//!
//! q(z | x⁰, y) is a Gaussian from an MLP on [x⁰, y]; p(x⁰ | z, y) an MLP
//! on [z, y] whose output is the prompt itself. The loss is BCQ's form of
//! the ELBO: the mean squared reconstruction error plus half the mean KL
//! divergence to N(0, I). Sampling decodes z ~ N(0, β·I), β the same
//! temperature the diffuser's reverse chain takes (0: z = 0, deterministic).
//! Decoding is one pass, so a loss on the sample (L_DT) reaches the decoder
//! directly.

use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;
use rand::Rng;

use crate::fused::{Linear, mish};
use crate::prompt_diffuser::GeneratorKind;
use crate::prompt_diffuser::{DiffuserConfig, gaussian};

/// Width of z.
pub const LATENT_DIM: usize = 16;

/// The KL term's weight beside the mean reconstruction error (BCQ's VAE).
const KL_WEIGHT: f64 = 0.5;

/// BCQ's range for log σ of q(z | x⁰, y), so a collapsed or exploding
/// posterior cannot make the loss non-finite.
const LOG_STD_RANGE: (f64, f64) = (-4.0, 15.0);

/// The number of weights of a VAE of hidden width `hidden` for `config`'s prompts.
fn vae_parameters(config: &DiffuserConfig, hidden: usize) -> usize {
    let (x, y, z, h) = (
        config.prompt_len * config.token_dim(),
        config.prompt_len * DiffuserConfig::CONDITION_DIM,
        LATENT_DIM,
        hidden,
    );
    let linear = |inputs: usize, outputs: usize| inputs * outputs + outputs;
    linear(x + y, h)
        + linear(h, h)
        + linear(h, 2 * z)
        + linear(z + y, h)
        + linear(h, h)
        + linear(h, x)
}

/// The VAE for `diffuser`'s prompts with the widest hidden layer that has
/// no more weights than that diffuser (the ablation compares generators of
/// the same size).
pub fn vae_config(diffuser: &DiffuserConfig) -> DiffuserConfig {
    let budget = diffuser.parameters();
    let hidden = (1..=diffuser.hidden)
        .rev()
        .find(|&h| vae_parameters(diffuser, h) <= budget)
        .unwrap_or(1);
    DiffuserConfig {
        generator: GeneratorKind::Vae,
        hidden,
        ..diffuser.clone()
    }
}

/// The number of weights of the VAE `config` describes.
pub fn parameters(config: &DiffuserConfig) -> usize {
    vae_parameters(config, config.hidden)
}

/// Three linear layers, Mish between them.
struct Mlp {
    layers: [Linear; 3],
}

impl Mlp {
    fn new(inputs: usize, hidden: usize, outputs: usize, vb: VarBuilder) -> Result<Mlp> {
        Ok(Mlp {
            layers: [
                Linear::new(inputs, hidden, vb.pp("fc1"))?,
                Linear::new(hidden, hidden, vb.pp("fc2"))?,
                Linear::new(hidden, outputs, vb.pp("fc3"))?,
            ],
        })
    }

    fn forward(&self, input: &Tensor) -> Result<Tensor> {
        let h = mish(&self.layers[0].forward(input)?)?;
        let h = mish(&self.layers[1].forward(&h)?)?;
        self.layers[2].forward(&h)
    }
}

/// The conditional VAE (its `config.hidden` is its own width; see [`vae_config`]).
pub struct PromptVae {
    config: DiffuserConfig,
    encoder: Mlp,
    decoder: Mlp,
}

impl PromptVae {
    pub fn new(config: DiffuserConfig, vb: VarBuilder) -> Result<PromptVae> {
        let (x, y) = (
            config.prompt_len * config.token_dim(),
            config.prompt_len * DiffuserConfig::CONDITION_DIM,
        );
        let encoder = Mlp::new(x + y, config.hidden, 2 * LATENT_DIM, vb.pp("encoder"))?;
        let decoder = Mlp::new(LATENT_DIM + y, config.hidden, x, vb.pp("decoder"))?;
        Ok(PromptVae {
            config,
            encoder,
            decoder,
        })
    }

    pub fn config(&self) -> &DiffuserConfig {
        &self.config
    }

    /// The prompt `[B, K*, D]` (scaled) that `z [B, LATENT_DIM]` decodes to under `y [B, K*, 2]` (scaled).
    pub fn decode(&self, z: &Tensor, y: &Tensor) -> Result<Tensor> {
        let b = z.dim(0)?;
        self.decoder
            .forward(&Tensor::cat(&[z, &y.flatten_from(1)?], 1)?)?
            .reshape((b, self.config.prompt_len, self.config.token_dim()))
    }

    /// The negative ELBO (BCQ's weighting) of scaled `x0` given scaled `y`.
    pub fn loss(&self, x0: &Tensor, y: &Tensor, rng: &mut impl Rng) -> Result<Tensor> {
        let b = x0.dim(0)?;
        let stats = self.encoder.forward(&Tensor::cat(
            &[&x0.flatten_from(1)?, &y.flatten_from(1)?],
            1,
        )?)?;
        let mean = stats.narrow(1, 0, LATENT_DIM)?;
        let log_std = stats
            .narrow(1, LATENT_DIM, LATENT_DIM)?
            .clamp(LOG_STD_RANGE.0, LOG_STD_RANGE.1)?;
        let std = log_std.exp()?;
        let z = (&mean + (&std * gaussian(rng, &[b, LATENT_DIM], x0.device())?)?)?;
        let reconstruction = (self.decode(&z, y)? - x0)?.sqr()?.mean_all()?;
        // KL(N(μ, σ²) ‖ N(0, 1)) = ½(μ² + σ² − 1) − log σ, per latent value.
        let kl = (((mean.sqr()? + std.sqr()?)? - 1.0)? * 0.5 - log_std)?.mean_all()?;
        reconstruction + (kl * KL_WEIGHT)?
    }

    /// A prompt (scaled) for each row of `y [B, K*, 2]` (scaled): z ~ N(0,
    /// `temperature`·I) decoded; `on_step(0, x⁰)` sees it, as the
    /// diffuser's last step.
    pub fn sample(
        &self,
        y: &Tensor,
        temperature: f64,
        rng: &mut impl Rng,
        on_step: &mut dyn FnMut(usize, &Tensor) -> Result<()>,
    ) -> Result<Tensor> {
        crate::prompt_diffuser::check_temperature(temperature)?;
        let z = (gaussian(rng, &[y.dim(0)?, LATENT_DIM], y.device())? * temperature.sqrt())?;
        let x0 = self.decode(&z, y)?;
        on_step(0, &x0)?;
        Ok(x0)
    }
}
