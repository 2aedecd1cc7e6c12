//! The frozen pre-trained Prompt-DT every tuning method here adapts to a
//! task: loaded once, never updated, with the conversions between its
//! normalised prompt tokens and raw prompts (what the diffuser writes).

use std::path::Path;

use candle_core::{Device, Tensor};
use pd_data::Segments;
use pd_sim::Suite;

use crate::ModelError;
use crate::checkpoint::CONFIG_FILE;
use crate::prompt_diffuser::{DiffuserConfig, PromptBatch};
use crate::prompt_dt::{PromptDt, Tokens};
use crate::train_dt::{DtCheckpoint, load_frozen};

/// A frozen Prompt-DT and its checkpoint.
pub struct FrozenPlm {
    pub checkpoint: DtCheckpoint,
    pub model: PromptDt,
}

impl FrozenPlm {
    pub fn load(dir: &Path, suite: Suite) -> Result<FrozenPlm, ModelError> {
        let (checkpoint, model) = load_frozen(dir, suite)?;
        if !checkpoint.training.prompted {
            return Err(ModelError::Checkpoint {
                path: dir.join(CONFIG_FILE),
                reason: "an MT-ORL model takes no prompt: give a Prompt-DT checkpoint".into(),
            });
        }
        Ok(FrozenPlm { checkpoint, model })
    }

    /// The raw prompts of a sampled batch (the sampler normalises states
    /// with the PLM's statistics and scales returns-to-go; this undoes it).
    pub fn raw_prompts(&self, prompt: &Segments) -> Result<PromptBatch, ModelError> {
        let (obs_dim, act_dim) = (prompt.obs_dim, prompt.act_dim);
        let stats = &self.checkpoint.state_stats;
        let scale = self.checkpoint.segments.rtg_scale;
        let steps = prompt.count * prompt.len;
        let mut x = Vec::with_capacity(steps * (obs_dim + act_dim + 1));
        let mut y = Vec::with_capacity(steps * DiffuserConfig::CONDITION_DIM);
        for k in 0..steps {
            x.extend(
                prompt.states[k * obs_dim..(k + 1) * obs_dim]
                    .iter()
                    .zip(stats.mean.iter().zip(&stats.std))
                    .map(|(s, (m, d))| s * d + m),
            );
            x.extend_from_slice(&prompt.actions[k * act_dim..(k + 1) * act_dim]);
            x.push(prompt.rewards[k]);
            y.extend([prompt.returns_to_go[k] * scale, prompt.timesteps[k] as f32]);
        }
        let dims = |width: usize| (prompt.count, prompt.len, width);
        Ok(PromptBatch {
            x0: Tensor::from_vec(x, dims(obs_dim + act_dim + 1), &Device::Cpu)?,
            y: Tensor::from_vec(y, dims(DiffuserConfig::CONDITION_DIM), &Device::Cpu)?,
        })
    }

    /// The PLM's prompt tokens for generated raw prompts `x0 [B, K*, D]`
    /// (gradients flow through their states and actions) with the returns-to-go,
    /// timesteps and mask of `like` (the prompts the condition came from).
    pub fn prompt_tokens(&self, x0: &Tensor, like: &Tokens) -> Result<Tokens, ModelError> {
        let stats = &self.checkpoint.state_stats;
        let obs_dim = stats.mean.len();
        let act_dim = self.checkpoint.model.act_dim;
        let mean = Tensor::from_slice(&stats.mean, (1, 1, obs_dim), &Device::Cpu)?;
        let std = Tensor::from_slice(&stats.std, (1, 1, obs_dim), &Device::Cpu)?;
        Ok(Tokens {
            states: x0
                .narrow(2, 0, obs_dim)?
                .broadcast_sub(&mean)?
                .broadcast_div(&std)?,
            actions: x0.narrow(2, obs_dim, act_dim)?,
            returns_to_go: like.returns_to_go.clone(),
            timesteps: like.timesteps.clone(),
            mask: like.mask.clone(),
        })
    }
}
