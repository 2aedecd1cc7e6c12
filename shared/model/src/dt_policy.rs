//! Prompt-DT as a policy: one forward pass for a whole batch of
//! environments, each with its own context (its last K steps of normalised
//! states, actions, scaled returns-to-go and timesteps) and its own prompt,
//! encoded once when its episode starts ([`PromptDt::encode_prompt`]).
//!
//! An episode starts at the checkpoint's target return; after each step the
//! return-to-go drops by the reward just received (Prompt-DT's evaluation).
//! The step being decided carries a zero action token, which the prediction
//! never sees: the action is read from the state token, and attention is
//! causal over (R, s, a).
//!
//! `pd eval` and the policy service's Prompt-DT backend both act through this
//! type, so the two give the same numbers.

use std::path::Path;

use candle_core::Device;
use pd_data::Segments;
use pd_sim::Suite;

use crate::ModelError;
use crate::baselines::adaptor::{FilmAdaptors, load_adaptors};
use crate::prompt_dt::{Adaptor, EncodedPrompt, PromptDt, tokens_from_segments};
use crate::train_dt::{DtCheckpoint, load_frozen};

/// One token of a prompt as the prompt service sends it: raw state, the
/// return-to-go unscaled.
#[derive(Debug, Clone, Copy)]
pub struct PromptStep<'a> {
    pub return_to_go: f32,
    pub timestep: u32,
    pub state: &'a [f32],
    pub action: &'a [f32],
}

/// What one environment reports before its next action.
#[derive(Debug, Clone, Copy)]
pub struct Observed<'a> {
    /// The raw observation.
    pub observation: &'a [f32],
    /// The reward of the step that led to it (ignored at an episode's start).
    pub reward: f32,
    /// Whether this observation is the first of an episode.
    pub episode_start: bool,
}

/// The last K steps of one environment's episode.
#[derive(Debug, Clone, Default)]
struct Context {
    states: Vec<f32>,
    actions: Vec<f32>,
    returns_to_go: Vec<f32>,
    timesteps: Vec<u32>,
    /// Steps taken in the episode.
    steps: u32,
    prompt: Option<EncodedPrompt>,
}

/// A loaded Prompt-DT checkpoint and the contexts of a batch of environments.
pub struct DtPolicy {
    model: PromptDt,
    /// The Adaptor baseline's modules, where the checkpoint has them.
    adaptors: Option<FilmAdaptors>,
    checkpoint: DtCheckpoint,
    contexts: Vec<Context>,
}

impl DtPolicy {
    /// The checkpoint in `dir`, which must be one for `suite`.
    pub fn load(dir: &Path, suite: Suite) -> Result<DtPolicy, ModelError> {
        pd_numerics::heap::keep_tensors_on_the_heap();
        let (checkpoint, model) = load_frozen(dir, suite)?;
        let adaptors = load_adaptors(dir, &checkpoint)?;
        Ok(DtPolicy {
            model,
            adaptors,
            checkpoint,
            contexts: Vec::new(),
        })
    }

    fn adaptors(&self) -> Option<&dyn Adaptor> {
        self.adaptors.as_ref().map(|a| a as &dyn Adaptor)
    }

    pub fn checkpoint(&self) -> &DtCheckpoint {
        &self.checkpoint
    }

    /// Starts later episodes from `target` instead of the checkpoint's target return.
    pub fn set_target_return(&mut self, target: f64) {
        self.checkpoint.target_return = target;
    }

    /// Whether the model was trained with prompts (Prompt-DT) or without (MT-ORL).
    pub fn prompted(&self) -> bool {
        self.checkpoint.training.prompted
    }

    /// The model's prompt tensor rows for `steps` (at most K*; a longer
    /// prompt keeps its last K* tokens): states normalised with the
    /// checkpoint's statistics, returns-to-go scaled, left-padded.
    pub fn prompt_segments(&self, steps: &[PromptStep]) -> Result<Segments, ModelError> {
        let (obs_dim, act_dim) = (
            self.checkpoint.model.state_dim,
            self.checkpoint.model.act_dim,
        );
        let len = self.checkpoint.segments.prompt_len;
        let mut segments = Segments::padded(1, len, obs_dim, act_dim);
        let steps = &steps[steps.len().saturating_sub(len)..];
        let first = len - steps.len();
        for (offset, step) in steps.iter().enumerate() {
            let k = first + offset;
            if step.action.len() != act_dim {
                return Err(ModelError::Width {
                    what: "prompt action",
                    found: step.action.len(),
                    expected: act_dim,
                });
            }
            self.checkpoint.state_stats.normalise_into(
                step.state,
                &mut segments.states[k * obs_dim..(k + 1) * obs_dim],
            )?;
            segments.actions[k * act_dim..(k + 1) * act_dim].copy_from_slice(step.action);
            segments.returns_to_go[k] = step.return_to_go / self.checkpoint.segments.rtg_scale;
            segments.timesteps[k] = checked_timestep(
                "prompt timestep (timestep table)",
                step.timestep,
                self.checkpoint.model.max_ep_len,
            )?;
            segments.mask[k] = 1.0;
        }
        Ok(segments)
    }

    /// Environment `env` begins an episode with `prompt` (from
    /// [`DtPolicy::prompt_segments`]; `None` for an MT-ORL model).
    pub fn start_episode(
        &mut self,
        env: usize,
        prompt: Option<Segments>,
    ) -> Result<(), ModelError> {
        match (&prompt, self.prompted()) {
            (None, true) => {
                return Err(ModelError::Prompt {
                    reason: "this Prompt-DT checkpoint needs a prompt at every episode start"
                        .into(),
                });
            }
            (Some(_), false) => {
                return Err(ModelError::Prompt {
                    reason: "this checkpoint was trained without prompts (MT-ORL): it takes none"
                        .into(),
                });
            }
            _ => {}
        }
        let prompt = prompt
            .map(|p| {
                self.model
                    .encode_prompt(&tokens_from_segments(&p, &Device::Cpu)?, self.adaptors())
            })
            .transpose()?;
        if self.contexts.len() <= env {
            self.contexts.resize_with(env + 1, Context::default);
        }
        self.contexts[env] = Context {
            prompt,
            ..Context::default()
        };
        Ok(())
    }

    /// The actions of every environment of the batch (`act_dim` per row of
    /// `actions`), one forward pass for all; environment `i` is `observed[i]`.
    pub fn act(&mut self, observed: &[Observed], actions: &mut [f32]) -> Result<(), ModelError> {
        let (obs_dim, act_dim) = (
            self.checkpoint.model.state_dim,
            self.checkpoint.model.act_dim,
        );
        let k_len = self.checkpoint.segments.history_len;
        let scale = self.checkpoint.segments.rtg_scale;
        let target = (self.checkpoint.target_return as f32) / scale;
        if actions.len() != observed.len() * act_dim {
            return Err(ModelError::Width {
                what: "action buffer",
                found: actions.len(),
                expected: observed.len() * act_dim,
            });
        }
        if self.contexts.len() < observed.len() {
            return Err(ModelError::Prompt {
                reason: format!(
                    "{} environments act but only {} have started an episode",
                    observed.len(),
                    self.contexts.len()
                ),
            });
        }
        let mut history = Segments::padded(observed.len(), k_len, obs_dim, act_dim);
        for (env, seen) in observed.iter().enumerate() {
            let max_ep_len = self.checkpoint.model.max_ep_len;
            let context = &mut self.contexts[env];
            let return_to_go = if seen.episode_start || context.steps == 0 {
                let prompt = context.prompt.take();
                *context = Context {
                    prompt,
                    ..Context::default()
                };
                target
            } else {
                context.returns_to_go.last().copied().unwrap_or(target) - seen.reward / scale
            };
            checked_timestep("episode step (timestep table)", context.steps, max_ep_len)?;
            let mut state = vec![0.0; obs_dim];
            self.checkpoint
                .state_stats
                .normalise_into(seen.observation, &mut state)?;
            context.states.extend_from_slice(&state);
            context.actions.extend(std::iter::repeat_n(0.0, act_dim));
            context.returns_to_go.push(return_to_go);
            context.timesteps.push(context.steps);
            context.steps += 1;
            if context.timesteps.len() > k_len {
                context.states.drain(..obs_dim);
                context.actions.drain(..act_dim);
                context.returns_to_go.remove(0);
                context.timesteps.remove(0);
            }
            let n = context.timesteps.len();
            let first = env * k_len + (k_len - n);
            history.states[first * obs_dim..(first + n) * obs_dim].copy_from_slice(&context.states);
            history.actions[first * act_dim..(first + n) * act_dim]
                .copy_from_slice(&context.actions);
            history.returns_to_go[first..first + n].copy_from_slice(&context.returns_to_go);
            history.timesteps[first..first + n].copy_from_slice(&context.timesteps);
            history.mask[first..first + n].fill(1.0);
        }
        let history = tokens_from_segments(&history, &Device::Cpu)?;
        let prompt = if self.prompted() {
            let rows = self.contexts[..observed.len()]
                .iter()
                .enumerate()
                .map(|(env, c)| {
                    c.prompt.as_ref().ok_or_else(|| ModelError::Prompt {
                        reason: format!(
                            "environment {env} acts before its episode started with a prompt"
                        ),
                    })
                })
                .collect::<Result<Vec<&EncodedPrompt>, ModelError>>()?;
            Some(EncodedPrompt::stack(&rows)?)
        } else {
            None
        };
        let last: Vec<f32> = self
            .model
            .next_action(&history, prompt.as_ref(), self.adaptors())?
            .flatten_all()?
            .to_vec1()?;
        actions.copy_from_slice(&last);
        for (env, action) in last.chunks_exact(act_dim).enumerate() {
            let context = &mut self.contexts[env];
            let n = context.actions.len();
            context.actions[n - act_dim..].copy_from_slice(action);
        }
        Ok(())
    }
}

/// `timestep` if the model's timestep table has a row for it.
fn checked_timestep(
    what: &'static str,
    timestep: u32,
    max_ep_len: usize,
) -> Result<u32, ModelError> {
    if timestep as usize >= max_ep_len {
        return Err(ModelError::Width {
            what,
            found: timestep as usize,
            expected: max_ep_len,
        });
    }
    Ok(timestep)
}
