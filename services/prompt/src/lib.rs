//! The prompt service: answers a [`PromptRequest`] with the K* tokens of a
//! trajectory prompt for the requested task.
//!
//! A [`PromptBackend`] writes the answer in place and may hand each step of
//! its work to the caller as it goes: [`DiffuserPrompts`] reports every x^k
//! of its reverse chain as a [`DenoiseFrame`], which the `pd-prompt` process
//! publishes on the telemetry topic. [`DatasetPrompts`] is Prompt-DT's own
//! prompt: the tail of an episode from the task's few-shot dataset, of the
//! quality asked for (expert prompts, or random ones as in the paper's
//! Table 2). [`PromptSpec`] names either and builds it.
//!
//! Prompts carry raw values: states and actions as collected, returns-to-go
//! unscaled (the policy normalises with its own statistics).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use pd_data::{
    DataError, Dataset, DatasetKey, HISTORY_LEN, Quality, SegmentConfig, Segments, StateStats,
};
use pd_protocol::{DenoiseFrame, GeneratorId, Prompt, PromptRequest, ProtocolError};
use pd_sim::Suite;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

mod diffuser;
mod process;
mod service;
mod tuned;
pub use diffuser::{
    Condition, DiffuserPrompts, diffuser_dir, parse_temperature, target_return_condition, task_dir,
};
pub use process::{PromptArgs, run_process};
pub use service::{PromptChannels, ShmChannels, serve_prompts};
pub use tuned::TunedPrompts;

#[derive(Debug, thiserror::Error)]
pub enum PromptError {
    #[error(transparent)]
    Data(#[from] DataError),
    #[error(transparent)]
    Protocol(#[from] ProtocolError),
    #[error("prompt request {request_id}: suite id {index} is not a suite (0 to {})", pd_protocol::SUITE_WIRE_NAMES.len() - 1)]
    UnknownSuite { request_id: u64, index: u32 },
    /// Boxed: a model error carries a data error.
    #[error(transparent)]
    Model(Box<pd_model::ModelError>),
    #[error("the diffuser for task {task} ({}): {source}; tune one with `pd tune diffuser --task {task} --out {}`", dir.display(), dir.display())]
    Diffuser {
        dir: PathBuf,
        task: u32,
        source: Box<pd_model::ModelError>,
    },
    #[error("the tuned prompt for task {task} ({}): {source}", dir.display())]
    Tuned {
        dir: PathBuf,
        task: u32,
        source: Box<pd_model::ModelError>,
    },
    #[error("{key}: the dataset has no episodes to take a prompt from")]
    NoEpisodes { key: DatasetKey },
    #[error(
        "prompt request {request_id} asks for {asked} tokens, but the {source_name} for task {task} makes prompts of {made}: use a Prompt-DT checkpoint whose segments.prompt_len is {made}, or a {source_name} made for {asked}"
    )]
    PromptLength {
        request_id: u64,
        task: u32,
        asked: usize,
        made: usize,
        source_name: &'static str,
    },
}

impl PromptError {
    /// Refuses `request` unless it asks for the `made` tokens its answer, from `source_name`, has.
    pub(crate) fn check_length(
        request: &PromptRequest,
        made: usize,
        source_name: &'static str,
    ) -> Result<(), PromptError> {
        let asked = request.prompt_len()?;
        if asked == made {
            Ok(())
        } else {
            Err(PromptError::PromptLength {
                request_id: request.request_id,
                task: request.task,
                asked,
                made,
                source_name,
            })
        }
    }
}

impl From<pd_model::ModelError> for PromptError {
    fn from(e: pd_model::ModelError) -> PromptError {
        PromptError::Model(Box::new(e))
    }
}

/// Makes prompts.
pub trait PromptBackend: Send {
    fn name(&self) -> &'static str;
    /// Writes the prompt answering `request` into `prompt`. A generative
    /// backend passes each intermediate step to `on_frame` as it goes.
    fn generate(
        &mut self,
        request: &PromptRequest,
        on_frame: &mut dyn FnMut(&DenoiseFrame) -> Result<(), ProtocolError>,
        prompt: &mut Prompt,
    ) -> Result<(), PromptError>;
}

/// Which backend answers, with its settings.
#[derive(Debug, Clone, PartialEq)]
pub struct PromptSpec {
    pub source: PromptSource,
    /// The few-shot data root: the dataset prompts, or the diffuser's conditions.
    pub data: PathBuf,
    /// The quality of the dataset prompts, or of the episodes the diffuser's few-shot conditions come from.
    pub quality: Quality,
    pub seed: u64,
}

#[derive(Debug, Clone, PartialEq)]
pub enum PromptSource {
    Dataset,
    /// A diffuser checkpoint folder, or a folder of `task{III}` checkpoints.
    /// `temperature`: β of the reverse chain; `None`, the checkpoint's own.
    Diffuser {
        checkpoint: PathBuf,
        condition: Condition,
        temperature: Option<f64>,
    },
    /// A folder holding a baseline's tuned `prompt.json`, or a folder of `task{III}` ones.
    Tuned {
        dir: PathBuf,
    },
}

impl PromptSpec {
    pub fn dataset(data: &Path, quality: Quality, seed: u64) -> PromptSpec {
        PromptSpec {
            source: PromptSource::Dataset,
            data: data.to_path_buf(),
            quality,
            seed,
        }
    }

    pub fn build(&self) -> Box<dyn PromptBackend> {
        match &self.source {
            PromptSource::Dataset => {
                Box::new(DatasetPrompts::new(&self.data, self.quality, self.seed))
            }
            PromptSource::Diffuser {
                checkpoint,
                condition,
                temperature,
            } => Box::new(
                DiffuserPrompts::new(checkpoint, &self.data, self.quality, *condition, self.seed)
                    .at_temperature(*temperature),
            ),
            PromptSource::Tuned { dir } => Box::new(TunedPrompts::new(dir)),
        }
    }

    /// A few words for logs: "dataset (expert)", "diffuser (few-shot)".
    pub fn describe(&self) -> String {
        match &self.source {
            PromptSource::Dataset => format!("dataset ({})", self.quality),
            PromptSource::Diffuser {
                checkpoint,
                condition,
                temperature,
            } => {
                let at = temperature
                    .map(|t| format!(", temperature {t}"))
                    .unwrap_or_default();
                format!(
                    "diffuser {} ({condition}, {}{at})",
                    checkpoint.display(),
                    self.quality
                )
            }
            PromptSource::Tuned { dir } => format!("tuned {}", dir.display()),
        }
    }
}

/// Prompts from the committed few-shot data: for each task, the tail of one
/// episode of `{root}/{suite}/task{III}-{quality}.safetensors`, the episode
/// drawn once per task from `seed` (so a restarted service answers alike).
pub struct DatasetPrompts {
    root: PathBuf,
    quality: Quality,
    seed: u64,
    datasets: BTreeMap<(u32, u32), Dataset>,
}

impl DatasetPrompts {
    pub fn new(root: &Path, quality: Quality, seed: u64) -> DatasetPrompts {
        DatasetPrompts {
            root: root.to_path_buf(),
            quality,
            seed,
            datasets: BTreeMap::new(),
        }
    }

    fn dataset(&mut self, request: &PromptRequest) -> Result<&Dataset, PromptError> {
        let suite = request_suite(request)?;
        let key = DatasetKey::new(suite, request.task as usize, self.quality);
        if !self.datasets.contains_key(&(request.suite, request.task)) {
            let dataset = Dataset::load(&pd_data::dataset_path(&self.root, key), Some(key))?;
            self.datasets.insert((request.suite, request.task), dataset);
        }
        Ok(&self.datasets[&(request.suite, request.task)])
    }
}

impl PromptBackend for DatasetPrompts {
    fn name(&self) -> &'static str {
        "dataset"
    }

    fn generate(
        &mut self,
        request: &PromptRequest,
        _on_frame: &mut dyn FnMut(&DenoiseFrame) -> Result<(), ProtocolError>,
        prompt: &mut Prompt,
    ) -> Result<(), PromptError> {
        let seed = pd_protocol::episode_seed(self.seed, request.suite as usize, request.task);
        let dataset = self.dataset(request)?;
        let key = dataset.key();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let episode = dataset
            .episode(rng.random_range(0..dataset.num_episodes().max(1)))
            .ok_or(PromptError::NoEpisodes { key })?;
        let (obs_dim, act_dim) = (episode.obs_dim(), episode.act_dim());
        // The identity normalisation and scale 1: the raw values, cut and padded by pd-data's rule.
        let raw = StateStats {
            suite: key.suite,
            mean: vec![0.0; obs_dim],
            std: vec![1.0; obs_dim],
        };
        let config = SegmentConfig {
            history_len: HISTORY_LEN,
            prompt_len: request.prompt_len()?,
            rtg_scale: 1.0,
        };
        let tokens = Segments::prompt(&episode, &raw, &config)?;
        prompt.reset(
            request.request_id,
            request.suite,
            request.task,
            GeneratorId::Dataset,
            obs_dim,
            act_dim,
        )?;
        for t in (0..tokens.len).filter(|&t| tokens.mask[t] > 0.0) {
            prompt.push_token(
                tokens.returns_to_go[t],
                &tokens.states[t * obs_dim..(t + 1) * obs_dim],
                &tokens.actions[t * act_dim..(t + 1) * act_dim],
                tokens.timesteps[t],
            )?;
        }
        Ok(())
    }
}

/// The suite a prompt request names by its wire id.
pub(crate) fn request_suite(request: &PromptRequest) -> Result<Suite, PromptError> {
    pd_protocol::suite_wire_name(request.suite)
        .and_then(|name| name.parse().ok())
        .ok_or(PromptError::UnknownSuite {
            request_id: request.request_id,
            index: request.suite,
        })
}
