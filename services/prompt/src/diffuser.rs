//! The diffusion backend: a prompt generated from noise by a tuned prompt
//! diffuser, every step of its reverse chain published as a
//! [`DenoiseFrame`]: x^k, and beside it the x̂⁰ the denoiser estimates from
//! it (none at k = 0, where x^0 is the prompt).
//!
//! The condition y (each token's return-to-go and timestep) comes from the
//! tail of a few-shot expert episode of the task, the episode chosen by the
//! seed as [`DatasetPrompts`] chooses it, so the generated prompt replaces
//! exactly the dataset prompt Prompt-DT would have had; or, zero-shot, from
//! the request's target return alone (spread evenly over the horizon).
//! The prompt's states and actions are the generated x⁰.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use pd_data::Quality;
use pd_model::{DiffuserCheckpoint, GeneratorKind, PromptGenerator, load_diffuser};
use pd_protocol::{DenoiseFrame, GeneratorId, Message, Prompt, PromptRequest, ProtocolError};
use pd_sim::Suite;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::{DatasetPrompts, PromptBackend, PromptError};

/// Where the condition y comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Condition {
    /// The returns-to-go and timesteps of a few-shot expert episode's tail.
    FewShot,
    /// The request's target return alone.
    TargetReturn,
}

impl std::fmt::Display for Condition {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Condition::FewShot => "few-shot",
            Condition::TargetReturn => "target-return",
        })
    }
}

impl std::str::FromStr for Condition {
    type Err = String;

    fn from_str(name: &str) -> Result<Condition, String> {
        match name {
            "few-shot" => Ok(Condition::FewShot),
            "target-return" => Ok(Condition::TargetReturn),
            _ => Err(format!(
                "unknown condition '{name}': expected few-shot or target-return"
            )),
        }
    }
}

/// A sampling temperature β given as text (`--temperature`): a number with
/// 0 ≤ β ≤ 1.
pub fn parse_temperature(text: &str) -> Result<f64, String> {
    let value: f64 = text.parse().map_err(|_| {
        format!("'{text}' is not a number: expected a sampling temperature β, 0 ≤ β ≤ 1")
    })?;
    pd_model::prompt_diffuser::check_temperature(value).map_err(|e| e.to_string())?;
    Ok(value)
}

/// The checkpoint folder for `task` under `dir`: `dir` itself if it is one
/// (one diffuser for every task), else `dir/task{III}` (one tuned per task).
pub fn diffuser_dir(dir: &Path, task: usize) -> PathBuf {
    task_dir(dir, task, "config.json")
}

/// `dir` itself if it holds `file` (one for every task), else `dir/task{III}`.
pub fn task_dir(dir: &Path, task: usize, file: &str) -> PathBuf {
    if dir.join(file).is_file() {
        dir.to_path_buf()
    } else {
        dir.join(format!("task{task:03}"))
    }
}

/// Prompts by the diffusers under one folder.
pub struct DiffuserPrompts {
    dir: PathBuf,
    condition: Condition,
    /// β of the reverse chain; `None`: each checkpoint's own (the one it was tuned with).
    temperature: Option<f64>,
    seed: u64,
    /// The few-shot prompts whose conditions the diffuser gets.
    few_shot: DatasetPrompts,
    models: BTreeMap<(u32, u32), (DiffuserCheckpoint, PromptGenerator)>,
    frame: Box<DenoiseFrame>,
}

impl DiffuserPrompts {
    /// Diffusers from `dir` (see [`diffuser_dir`]), few-shot conditions from
    /// the `quality` data under `data` (expert, except in the paper's
    /// Table 2 ablation).
    pub fn new(
        dir: &Path,
        data: &Path,
        quality: Quality,
        condition: Condition,
        seed: u64,
    ) -> DiffuserPrompts {
        pd_numerics::heap::keep_tensors_on_the_heap();
        DiffuserPrompts {
            dir: dir.to_path_buf(),
            condition,
            temperature: None,
            seed,
            few_shot: DatasetPrompts::new(data, quality, seed),
            models: BTreeMap::new(),
            frame: Box::new(DenoiseFrame::zeroed()),
        }
    }

    /// Samples at `temperature` instead of each checkpoint's own (`None` keeps those).
    pub fn at_temperature(self, temperature: Option<f64>) -> DiffuserPrompts {
        DiffuserPrompts {
            temperature,
            ..self
        }
    }

    /// Loads (once) the diffuser of the request's task.
    fn load(&mut self, request: &PromptRequest) -> Result<(), PromptError> {
        let suite = crate::request_suite(request)?;
        if !self.models.contains_key(&(request.suite, request.task)) {
            let dir = diffuser_dir(&self.dir, request.task as usize);
            let loaded = load_diffuser(&dir, suite).map_err(|source| PromptError::Diffuser {
                dir: dir.clone(),
                task: request.task,
                source: Box::new(source),
            })?;
            self.models.insert((request.suite, request.task), loaded);
        }
        Ok(())
    }

    /// y, raw: K* × (return-to-go, timestep).
    fn condition(
        &mut self,
        request: &PromptRequest,
        prompt: &mut Prompt,
        prompt_len: usize,
    ) -> Result<Vec<f32>, PromptError> {
        match self.condition {
            Condition::FewShot => {
                self.few_shot.generate(request, &mut |_| Ok(()), prompt)?;
                Ok(prompt
                    .tokens()
                    .flat_map(|t| [t.rtg, t.timestep as f32])
                    .collect())
            }
            Condition::TargetReturn => Ok(target_return_condition(
                crate::request_suite(request)?,
                request.target_return,
                prompt_len,
            )),
        }
    }
}

/// The zero-shot y: K* × (return-to-go, timestep) over the window a
/// full-length episode's prompt takes ([`pd_data::prompt_window`]: the
/// timesteps every prompt the PLM learnt from had), the target return
/// spread evenly over the horizon.
pub fn target_return_condition(suite: Suite, target_return: f32, prompt_len: usize) -> Vec<f32> {
    let horizon = suite.info().horizon;
    let per_step = target_return / horizon as f32;
    pd_data::prompt_window(horizon, prompt_len)
        .flat_map(|t| [per_step * (horizon - t) as f32, t as f32])
        .collect()
}

impl PromptBackend for DiffuserPrompts {
    fn name(&self) -> &'static str {
        "diffuser"
    }

    fn generate(
        &mut self,
        request: &PromptRequest,
        on_frame: &mut dyn FnMut(&DenoiseFrame) -> Result<(), ProtocolError>,
        prompt: &mut Prompt,
    ) -> Result<(), PromptError> {
        self.load(request)?;
        let prompt_len = self.models[&(request.suite, request.task)]
            .1
            .config()
            .prompt_len;
        PromptError::check_length(request, prompt_len, "diffuser")?;
        let y = self.condition(request, prompt, prompt_len)?;
        let (checkpoint, diffuser) = &self.models[&(request.suite, request.task)];
        let config = diffuser.config();
        let (obs_dim, act_dim, tokens) = (config.obs_dim, config.act_dim, y.len() / 2);
        let scaling = &checkpoint.scaling;
        let temperature = self.temperature.unwrap_or(checkpoint.training.temperature);
        let y_raw = Tensor::from_vec(y.clone(), (1, tokens, 2), &Device::Cpu)
            .map_err(pd_model::ModelError::from)?;
        let mut rng = ChaCha8Rng::seed_from_u64(pd_protocol::episode_seed(
            self.seed ^ 0xd1ff,
            request.suite as usize,
            request.task,
        ));
        let frame = &mut self.frame;
        // A frame that cannot be published stops the answer, but after the chain: candle's callback carries candle errors only.
        let mut frame_error: Option<ProtocolError> = None;
        let raw = |x: &Tensor| -> candle_core::Result<Vec<f32>> {
            scaling.x.denormalise(x)?.flatten_all()?.to_vec1()
        };
        let mut publish = |k: usize, x: &Tensor, x0: Option<&Tensor>| -> candle_core::Result<()> {
            let values = raw(x)?;
            let estimate = x0.map(raw).transpose()?;
            frame.request_id = request.request_id;
            frame.task = request.task;
            frame.k = k as u32;
            frame.total_steps = diffuser.chain_steps() as u32;
            if frame_error.is_none() {
                frame_error = frame
                    .write(obs_dim, act_dim, &values)
                    .and_then(|()| match &estimate {
                        // A prompt longer than half the frame goes without its x̂⁰.
                        Some(e) if frame.estimate_fits() => frame.write_estimate(e),
                        _ => Ok(()),
                    })
                    .and_then(|()| on_frame(frame))
                    .err();
            }
            Ok(())
        };
        let x0 = scaling
            .y
            .normalise(&y_raw)
            .and_then(|y| diffuser.sample_with_estimates(&y, temperature, &mut rng, &mut publish))
            .and_then(|x0| scaling.x.denormalise(&x0)?.flatten_all()?.to_vec1::<f32>())
            .map_err(pd_model::ModelError::from)?;
        if let Some(e) = frame_error {
            return Err(e.into());
        }
        let generator = match config.generator {
            GeneratorKind::Diffusion => GeneratorId::Diffuser,
            GeneratorKind::Vae => GeneratorId::Vae,
        };
        prompt.reset(
            request.request_id,
            request.suite,
            request.task,
            generator,
            obs_dim,
            act_dim,
        )?;
        let width = obs_dim + act_dim + 1;
        for (token, c) in x0.chunks_exact(width).zip(y.chunks_exact(2)) {
            prompt.push_token(
                c[0],
                &token[..obs_dim],
                &token[obs_dim..obs_dim + act_dim],
                c[1] as u32,
            )?;
        }
        Ok(())
    }
}
