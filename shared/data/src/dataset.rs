//! One offline dataset in memory: the steps of every episode of one (suite,
//! task, quality), stored flat as in the file, and its metadata.
//!
//! A [`Dataset`] is only made by [`Dataset::from_episodes`] (which checks the
//! episodes) or by [`Dataset::load`](crate::format) (which checks the file),
//! so its arrays always agree with each other and with the suite.

use pd_sim::{Suite, TaskParams};
use serde::{Deserialize, Serialize};

use crate::layout::{DatasetKey, Quality};
use crate::{DataError, EpisodeProblem};

/// The version of the file layout this code writes and reads. Raise it when
/// the tensors or the metadata change meaning; files of another version are
/// refused with the command that regenerates them.
pub const FORMAT_VERSION: u32 = 1;

/// What collected a dataset, and how it was set up.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Generator {
    /// e.g. "reach-expert", "random", "prompt-dt".
    pub name: String,
    /// Whatever the generator needs to be run again the same way.
    pub settings: serde_json::Value,
}

/// How far a stated returns summary may be from the one the rewards give:
/// relative, but never tighter than this absolute amount, since returns
/// near 0 (cheetah-vel) have no meaningful relative error.
const RETURNS_TOLERANCE: f64 = 1e-3;

/// The undiscounted returns of a dataset's episodes. `std` is the population
/// standard deviation (divides by the episode count), as numpy's default.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReturnsSummary {
    pub mean: f64,
    pub std: f64,
    pub min: f64,
    pub max: f64,
    pub per_episode: Vec<f64>,
}

impl ReturnsSummary {
    /// The summary of these episode returns; `None` when there are none.
    pub(crate) fn of(per_episode: Vec<f64>) -> Option<ReturnsSummary> {
        if per_episode.is_empty() {
            return None;
        }
        let count = per_episode.len() as f64;
        let mean = per_episode.iter().sum::<f64>() / count;
        let std = (per_episode.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / count).sqrt();
        let min = per_episode.iter().copied().fold(f64::INFINITY, f64::min);
        let max = per_episode
            .iter()
            .copied()
            .fold(f64::NEG_INFINITY, f64::max);
        Some(ReturnsSummary {
            mean,
            std,
            min,
            max,
            per_episode,
        })
    }

    /// The first field of this (stated) summary that is further than the
    /// tolerance from `computed` (the one the rewards give), with both
    /// values: `mean`, `std`, `min`, `max` or `per_episode[i]`. The lengths
    /// are the caller's to check.
    pub(crate) fn disagreement(&self, computed: &ReturnsSummary) -> Option<(String, f64, f64)> {
        let fields = [
            ("mean".to_string(), self.mean, computed.mean),
            ("std".to_string(), self.std, computed.std),
            ("min".to_string(), self.min, computed.min),
            ("max".to_string(), self.max, computed.max),
        ];
        let per_episode = self
            .per_episode
            .iter()
            .zip(&computed.per_episode)
            .enumerate()
            .map(|(i, (&found, &computed))| (format!("per_episode[{i}]"), found, computed));
        fields
            .into_iter()
            .chain(per_episode)
            .find(|(_, found, computed)| {
                (found - computed).abs() > RETURNS_TOLERANCE * computed.abs().max(1.0)
            })
    }
}

/// The JSON stored under the `"pd"` key of the file's `__metadata__`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DatasetMetadata {
    pub format_version: u32,
    pub suite: Suite,
    pub task: usize,
    /// pd-sim's [`TaskParams`] as JSON (it only serialises); on load it must
    /// equal what the code gives for `task` today.
    pub task_params: serde_json::Value,
    pub quality: Quality,
    pub generator: Generator,
    pub seed: u64,
    pub episodes: usize,
    pub returns: ReturnsSummary,
}

impl DatasetMetadata {
    pub fn key(&self) -> DatasetKey {
        DatasetKey::new(self.suite, self.task, self.quality)
    }
}

/// The task parameters of `task` as the metadata stores them.
pub(crate) fn task_params_json(params: TaskParams) -> serde_json::Value {
    serde_json::to_value(params).expect("TaskParams serialises to JSON: it holds only numbers")
}

/// One collected episode, as the collector hands it over: flat row-major
/// arrays of `T` steps.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Episode {
    /// `[T, obs_dim]`: the observation each action was taken in.
    pub observations: Vec<f32>,
    /// `[T, act_dim]`
    pub actions: Vec<f32>,
    /// `[T]`
    pub rewards: Vec<f32>,
    /// The last step ended the episode (the ant fell over).
    pub terminated: bool,
    /// The last step hit the time limit.
    pub truncated: bool,
}

/// One episode of a [`Dataset`], borrowed: `len()` steps of flat row-major
/// observations `[T, obs_dim]`, actions `[T, act_dim]` and rewards `[T]`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Trajectory<'a> {
    observations: &'a [f32],
    actions: &'a [f32],
    rewards: &'a [f32],
    obs_dim: usize,
    act_dim: usize,
}

impl<'a> Trajectory<'a> {
    pub fn len(&self) -> usize {
        self.rewards.len()
    }

    pub fn is_empty(&self) -> bool {
        self.rewards.is_empty()
    }

    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    pub fn act_dim(&self) -> usize {
        self.act_dim
    }

    pub fn observations(&self) -> &'a [f32] {
        self.observations
    }

    pub fn actions(&self) -> &'a [f32] {
        self.actions
    }

    pub fn rewards(&self) -> &'a [f32] {
        self.rewards
    }

    /// The observation of step `t`; `None` past the end.
    pub fn observation(&self, t: usize) -> Option<&'a [f32]> {
        self.observations
            .get(t * self.obs_dim..(t + 1) * self.obs_dim)
    }

    /// The action of step `t`; `None` past the end.
    pub fn action(&self, t: usize) -> Option<&'a [f32]> {
        self.actions.get(t * self.act_dim..(t + 1) * self.act_dim)
    }

    /// The undiscounted return, summed in f64.
    pub fn episode_return(&self) -> f64 {
        self.rewards.iter().map(|&r| f64::from(r)).sum()
    }
}

/// The steps of every episode of one (suite, task, quality), flat as in the
/// file (N steps in all, E episodes), with the metadata.
#[derive(Debug, Clone, PartialEq)]
pub struct Dataset {
    pub(crate) metadata: DatasetMetadata,
    /// `[N, obs_dim]`
    pub(crate) observations: Vec<f32>,
    /// `[N, act_dim]`
    pub(crate) actions: Vec<f32>,
    /// `[N]`
    pub(crate) rewards: Vec<f32>,
    /// `[N]`, 1 on the last step of an episode that terminated, else 0.
    pub(crate) terminals: Vec<u8>,
    /// `[N]`, 1 on the last step of an episode that hit the time limit, else 0.
    pub(crate) timeouts: Vec<u8>,
    /// `[E]`, the exclusive end step of each episode: strictly increasing, the
    /// last one N.
    pub(crate) episode_ends: Vec<usize>,
}

impl Dataset {
    /// Checks the episodes against the suite and builds the dataset and its
    /// returns summary. Every episode must have 1 to `horizon` steps, rows of
    /// the suite's widths and finite values.
    pub fn from_episodes(
        key: DatasetKey,
        generator: Generator,
        seed: u64,
        episodes: &[Episode],
    ) -> Result<Dataset, DataError> {
        let info = key.suite.info();
        let task_params = task_params_json(key.suite.task(key.task)?);
        let invalid = |episode: usize, problem: EpisodeProblem| DataError::InvalidEpisode {
            key,
            episode,
            problem,
        };
        let steps: usize = episodes.iter().map(|e| e.rewards.len()).sum();
        let mut dataset = Dataset {
            metadata: DatasetMetadata {
                format_version: FORMAT_VERSION,
                suite: key.suite,
                task: key.task,
                task_params,
                quality: key.quality,
                generator,
                seed,
                episodes: episodes.len(),
                returns: ReturnsSummary {
                    mean: 0.0,
                    std: 0.0,
                    min: 0.0,
                    max: 0.0,
                    per_episode: Vec::new(),
                },
            },
            observations: Vec::with_capacity(steps * info.obs_dim),
            actions: Vec::with_capacity(steps * info.act_dim),
            rewards: Vec::with_capacity(steps),
            terminals: Vec::with_capacity(steps),
            timeouts: Vec::with_capacity(steps),
            episode_ends: Vec::with_capacity(episodes.len()),
        };
        for (index, episode) in episodes.iter().enumerate() {
            let len = episode.rewards.len();
            if len == 0 {
                return Err(invalid(index, EpisodeProblem::Empty));
            }
            if len > info.horizon {
                return Err(invalid(
                    index,
                    EpisodeProblem::LongerThanHorizon {
                        len,
                        horizon: info.horizon,
                    },
                ));
            }
            for (field, values, width) in [
                ("observations", &episode.observations, info.obs_dim),
                ("actions", &episode.actions, info.act_dim),
            ] {
                if values.len() != len * width {
                    return Err(invalid(
                        index,
                        EpisodeProblem::WrongSize {
                            field,
                            found: values.len(),
                            steps: len,
                            width,
                        },
                    ));
                }
            }
            for (field, values, width) in [
                ("observations", &episode.observations, info.obs_dim),
                ("actions", &episode.actions, info.act_dim),
                ("rewards", &episode.rewards, 1),
            ] {
                if let Some((at, value)) = first_non_finite(values) {
                    return Err(invalid(
                        index,
                        EpisodeProblem::NonFinite {
                            field,
                            step: at / width,
                            column: (width > 1).then_some(at % width),
                            value,
                        },
                    ));
                }
            }
            dataset
                .observations
                .extend_from_slice(&episode.observations);
            dataset.actions.extend_from_slice(&episode.actions);
            dataset.rewards.extend_from_slice(&episode.rewards);
            dataset.terminals.extend(std::iter::repeat_n(0, len - 1));
            dataset.terminals.push(u8::from(episode.terminated));
            dataset.timeouts.extend(std::iter::repeat_n(0, len - 1));
            dataset.timeouts.push(u8::from(episode.truncated));
            dataset.episode_ends.push(dataset.rewards.len());
        }
        dataset.metadata.returns = dataset
            .returns_from_rewards()
            .ok_or(DataError::NoEpisodes { key })?;
        Ok(dataset)
    }

    pub fn key(&self) -> DatasetKey {
        self.metadata.key()
    }

    pub fn suite(&self) -> Suite {
        self.metadata.suite
    }

    pub fn task(&self) -> usize {
        self.metadata.task
    }

    pub fn quality(&self) -> Quality {
        self.metadata.quality
    }

    pub fn metadata(&self) -> &DatasetMetadata {
        &self.metadata
    }

    pub fn obs_dim(&self) -> usize {
        self.suite().info().obs_dim
    }

    pub fn act_dim(&self) -> usize {
        self.suite().info().act_dim
    }

    /// N, the steps of all episodes together.
    pub fn num_steps(&self) -> usize {
        self.rewards.len()
    }

    /// E, the number of episodes.
    pub fn num_episodes(&self) -> usize {
        self.episode_ends.len()
    }

    /// `[N, obs_dim]`, row-major.
    pub fn observations(&self) -> &[f32] {
        &self.observations
    }

    /// `[N, act_dim]`, row-major.
    pub fn actions(&self) -> &[f32] {
        &self.actions
    }

    pub fn rewards(&self) -> &[f32] {
        &self.rewards
    }

    pub fn terminals(&self) -> &[u8] {
        &self.terminals
    }

    pub fn timeouts(&self) -> &[u8] {
        &self.timeouts
    }

    /// The exclusive end step of each episode.
    pub fn episode_ends(&self) -> &[usize] {
        &self.episode_ends
    }

    /// Episode `index`; `None` past the last.
    pub fn episode(&self, index: usize) -> Option<Trajectory<'_>> {
        let end = *self.episode_ends.get(index)?;
        let start = if index == 0 {
            0
        } else {
            self.episode_ends[index - 1]
        };
        let (obs_dim, act_dim) = (self.obs_dim(), self.act_dim());
        Some(Trajectory {
            observations: &self.observations[start * obs_dim..end * obs_dim],
            actions: &self.actions[start * act_dim..end * act_dim],
            rewards: &self.rewards[start..end],
            obs_dim,
            act_dim,
        })
    }

    /// Every episode in order.
    pub fn episodes(&self) -> impl ExactSizeIterator<Item = Trajectory<'_>> + '_ {
        (0..self.num_episodes()).map(|index| {
            self.episode(index)
                .expect("index is below the episode count")
        })
    }

    /// The same dataset cut to its first `n` episodes (fewer shots of
    /// few-shot data); all of them if it has no more than `n`.
    pub fn first_episodes(&self, n: usize) -> Result<Dataset, DataError> {
        let episodes: Vec<Episode> = self
            .episodes()
            .take(n)
            .zip(&self.episode_ends)
            .map(|(t, &end)| Episode {
                observations: t.observations().to_vec(),
                actions: t.actions().to_vec(),
                rewards: t.rewards().to_vec(),
                terminated: self.terminals[end - 1] != 0,
                truncated: self.timeouts[end - 1] != 0,
            })
            .collect();
        Dataset::from_episodes(
            self.key(),
            self.metadata.generator.clone(),
            self.metadata.seed,
            &episodes,
        )
    }

    /// The returns summary the rewards give; `None` without episodes.
    pub(crate) fn returns_from_rewards(&self) -> Option<ReturnsSummary> {
        ReturnsSummary::of(self.episodes().map(|e| e.episode_return()).collect())
    }
}

/// The flat index and value of the first NaN or infinity.
pub(crate) fn first_non_finite(values: &[f32]) -> Option<(usize, f32)> {
    values
        .iter()
        .copied()
        .enumerate()
        .find(|(_, v)| !v.is_finite())
}
