//! Prompt-DT segments: the history the policy is trained on and the prompt
//! that tells it the task, in Prompt-DT's conventions (docs/design.md).
//!
//! * A **history** segment is `K = 20` steps from a start drawn uniformly in
//!   its episode: steps `[start, min(start + K, T))`.
//! * A **prompt** is `K* = 5` steps from a prompt episode's tail: start =
//!   max(0, T − K* − 1), steps `[start, min(start + K*, T))` — so a long
//!   episode's very last step is not part of it, as in Prompt-DT's code.
//! * Both are **left-padded** to their length: state 0 (after
//!   normalisation), action −10, reward 0, return-to-go 0, timestep 0, mask
//!   0; real steps have mask 1.
//! * States are normalised by the suite's [`StateStats`]; returns-to-go are
//!   undiscounted (the sum of the rewards from a step to the episode's end,
//!   not only to the window's end) divided by [`rtg_scale`]; timesteps are
//!   the step index within the episode.
//!
//! Arrays are flat and row-major, ready to become tensors.

use std::collections::BTreeMap;
use std::ops::Range;

use pd_sim::Suite;
use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::{DataError, Dataset, StateStats, Trajectory};

/// K, the history length.
pub const HISTORY_LEN: usize = 20;
/// K*, the prompt length.
pub const PROMPT_LEN: usize = 5;
/// The action of a padding step.
pub const PAD_ACTION: f32 = -10.0;

/// What returns-to-go are divided by, per suite (Prompt-DT's scales; reach
/// and the ant share cheetah-vel's).
pub fn rtg_scale(suite: Suite) -> f32 {
    match suite {
        Suite::CheetahDir => 1000.0,
        Suite::CheetahVel | Suite::AntDir | Suite::AntDirOod | Suite::Reach => 500.0,
    }
}

/// The segment lengths and the return-to-go scale.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SegmentConfig {
    /// K
    pub history_len: usize,
    /// K*
    pub prompt_len: usize,
    pub rtg_scale: f32,
}

impl SegmentConfig {
    /// K = 20, K* = 5 and the suite's [`rtg_scale`].
    pub fn for_suite(suite: Suite) -> SegmentConfig {
        SegmentConfig {
            history_len: HISTORY_LEN,
            prompt_len: PROMPT_LEN,
            rtg_scale: rtg_scale(suite),
        }
    }

    /// K and K* at least 1, the return-to-go scale finite and positive.
    pub fn check(&self) -> Result<(), DataError> {
        if self.history_len == 0 {
            return Err(DataError::ZeroLength {
                what: "history_len (K)",
            });
        }
        if self.prompt_len == 0 {
            return Err(DataError::ZeroLength {
                what: "prompt_len (K*)",
            });
        }
        if !(self.rtg_scale.is_finite() && self.rtg_scale > 0.0) {
            return Err(DataError::BadRtgScale {
                found: self.rtg_scale,
            });
        }
        Ok(())
    }
}

/// The steps of a history segment of at most `len` steps starting at `start`.
pub fn history_window(episode_len: usize, start: usize, len: usize) -> Range<usize> {
    start.min(episode_len)..start.saturating_add(len).min(episode_len)
}

/// The steps of a prompt of at most `len` steps from the tail of an episode.
pub fn prompt_window(episode_len: usize, len: usize) -> Range<usize> {
    let start = episode_len.saturating_sub(len.saturating_add(1));
    start..start.saturating_add(len).min(episode_len)
}

/// `count` segments of `len` steps each, left-padded, as flat row-major
/// arrays.
#[derive(Debug, Clone, PartialEq)]
pub struct Segments {
    pub count: usize,
    pub len: usize,
    pub obs_dim: usize,
    pub act_dim: usize,
    /// `[count, len, obs_dim]`, normalised.
    pub states: Vec<f32>,
    /// `[count, len, act_dim]`
    pub actions: Vec<f32>,
    /// `[count, len]`, as collected (not scaled).
    pub rewards: Vec<f32>,
    /// `[count, len]`, divided by the rtg scale.
    pub returns_to_go: Vec<f32>,
    /// `[count, len]`, the step index within the episode.
    pub timesteps: Vec<u32>,
    /// `[count, len]`, 1 for a real step, 0 for padding.
    pub mask: Vec<f32>,
}

impl Segments {
    /// The history segment of `traj` starting at step `start`.
    pub fn history(
        traj: &Trajectory<'_>,
        start: usize,
        stats: &StateStats,
        config: &SegmentConfig,
    ) -> Result<Segments, DataError> {
        check_inputs(traj, stats, config)?;
        if start >= traj.len() {
            return Err(DataError::StartPastEnd {
                start,
                len: traj.len(),
            });
        }
        let mut segments = Segments::padded(1, config.history_len, traj.obs_dim(), traj.act_dim());
        segments.fill(
            0,
            traj,
            history_window(traj.len(), start, config.history_len),
            stats,
            config.rtg_scale,
        );
        Ok(segments)
    }

    /// The prompt taken from the tail of `traj`.
    pub fn prompt(
        traj: &Trajectory<'_>,
        stats: &StateStats,
        config: &SegmentConfig,
    ) -> Result<Segments, DataError> {
        check_inputs(traj, stats, config)?;
        let mut segments = Segments::padded(1, config.prompt_len, traj.obs_dim(), traj.act_dim());
        segments.fill(
            0,
            traj,
            prompt_window(traj.len(), config.prompt_len),
            stats,
            config.rtg_scale,
        );
        Ok(segments)
    }

    /// `count` rows of `len` padding steps: state 0, action [`PAD_ACTION`],
    /// reward, return-to-go and timestep 0, mask 0.
    pub fn padded(count: usize, len: usize, obs_dim: usize, act_dim: usize) -> Segments {
        let steps = count * len;
        Segments {
            count,
            len,
            obs_dim,
            act_dim,
            states: vec![0.0; steps * obs_dim],
            actions: vec![PAD_ACTION; steps * act_dim],
            rewards: vec![0.0; steps],
            returns_to_go: vec![0.0; steps],
            timesteps: vec![0; steps],
            mask: vec![0.0; steps],
        }
    }

    /// The rows of `parts` in order, as one set; all share `len` and the widths.
    pub fn concat(parts: &[&Segments]) -> Segments {
        let mut out = Segments::padded(
            0,
            parts.first().map_or(0, |p| p.len),
            parts.first().map_or(0, |p| p.obs_dim),
            parts.first().map_or(0, |p| p.act_dim),
        );
        for part in parts {
            debug_assert_eq!(
                (part.len, part.obs_dim, part.act_dim),
                (out.len, out.obs_dim, out.act_dim)
            );
            out.count += part.count;
            out.states.extend_from_slice(&part.states);
            out.actions.extend_from_slice(&part.actions);
            out.rewards.extend_from_slice(&part.rewards);
            out.returns_to_go.extend_from_slice(&part.returns_to_go);
            out.timesteps.extend_from_slice(&part.timesteps);
            out.mask.extend_from_slice(&part.mask);
        }
        out
    }

    /// Writes the steps `window` of `traj` right-aligned into segment `row`,
    /// whose padding is already in place. The window lies inside the
    /// episode and holds at most `self.len` steps.
    fn fill(
        &mut self,
        row: usize,
        traj: &Trajectory<'_>,
        window: Range<usize>,
        stats: &StateStats,
        rtg_scale: f32,
    ) {
        let (obs_dim, act_dim) = (self.obs_dim, self.act_dim);
        let first = row * self.len + (self.len - window.len());
        let rewards = traj.rewards();
        // Summed in f64 from the episode's end backwards.
        let mut return_to_go: f64 = rewards[window.end..].iter().map(|&r| f64::from(r)).sum();
        for (offset, t) in window.clone().enumerate().rev() {
            return_to_go += f64::from(rewards[t]);
            let k = first + offset;
            stats.apply(
                &traj.observations()[t * obs_dim..(t + 1) * obs_dim],
                &mut self.states[k * obs_dim..(k + 1) * obs_dim],
            );
            self.actions[k * act_dim..(k + 1) * act_dim]
                .copy_from_slice(&traj.actions()[t * act_dim..(t + 1) * act_dim]);
            self.rewards[k] = rewards[t];
            self.returns_to_go[k] = (return_to_go / f64::from(rtg_scale)) as f32;
            // Episodes are at most the horizon (≤ 500) long: it fits.
            self.timesteps[k] = t as u32;
            self.mask[k] = 1.0;
        }
    }
}

fn check_inputs(
    traj: &Trajectory<'_>,
    stats: &StateStats,
    config: &SegmentConfig,
) -> Result<(), DataError> {
    config.check()?;
    stats.check_widths()?;
    stats.check_width("trajectory state", traj.obs_dim())
}

/// B (history segment, prompt) pairs, each pair from one task.
#[derive(Debug, Clone, PartialEq)]
pub struct SegmentBatch {
    /// `[B]`, the task of each pair.
    pub tasks: Vec<usize>,
    /// B segments of K steps: states `[B, K, obs_dim]`, actions `[B, K, act_dim]`,
    /// rewards, returns_to_go, timesteps and mask `[B, K]`.
    pub history: Segments,
    /// B prompts of K* steps: the same arrays with K* for K.
    pub prompt: Segments,
}

/// The episodes of one task.
#[derive(Debug)]
struct TaskEpisodes<'a> {
    task: usize,
    history: Vec<Trajectory<'a>>,
    /// The cumulative step counts of `history`: drawing a step uniformly and
    /// finding its episode gives Prompt-DT's choice of episode (with
    /// probability proportional to its length) and a uniform start in it.
    history_ends: Vec<usize>,
    prompts: Vec<Trajectory<'a>>,
}

/// Draws [`SegmentBatch`]es from the datasets of one suite: history segments
/// from the history datasets, prompts from the prompt datasets of the same
/// task (the two may be the same datasets, and a pair's prompt episode may be
/// its history episode). Given the same rng state, it draws the same batch.
#[derive(Debug)]
pub struct SegmentSampler<'a> {
    suite: Suite,
    config: SegmentConfig,
    stats: &'a StateStats,
    /// Sorted by task.
    tasks: Vec<TaskEpisodes<'a>>,
    /// The share of history segments that start at an episode's first step.
    episode_start_share: f64,
}

impl<'a> SegmentSampler<'a> {
    /// Every task with history data must have prompt episodes; prompt
    /// datasets of other tasks are not used.
    pub fn new(
        config: SegmentConfig,
        stats: &'a StateStats,
        history: &[&'a Dataset],
        prompts: &[&'a Dataset],
    ) -> Result<SegmentSampler<'a>, DataError> {
        config.check()?;
        let suite = history.first().ok_or(DataError::NoHistoryDatasets)?.suite();
        if let Some(other) = history.iter().chain(prompts).find(|d| d.suite() != suite) {
            return Err(DataError::MixedSuites {
                what: "segment sampler",
                expected: suite,
                found: other.suite(),
            });
        }
        if stats.suite != suite {
            return Err(DataError::MixedSuites {
                what: "segment sampler's state statistics",
                expected: suite,
                found: stats.suite,
            });
        }
        stats.check_widths()?;
        let mut by_task: BTreeMap<usize, TaskEpisodes<'a>> = BTreeMap::new();
        for dataset in history {
            let entry = by_task
                .entry(dataset.task())
                .or_insert_with(|| TaskEpisodes {
                    task: dataset.task(),
                    history: Vec::new(),
                    history_ends: Vec::new(),
                    prompts: Vec::new(),
                });
            for traj in dataset.episodes() {
                let end = entry.history_ends.last().copied().unwrap_or(0) + traj.len();
                entry.history.push(traj);
                entry.history_ends.push(end);
            }
        }
        for dataset in prompts {
            if let Some(entry) = by_task.get_mut(&dataset.task()) {
                entry.prompts.extend(dataset.episodes());
            }
        }
        if let Some(entry) = by_task.values().find(|e| e.prompts.is_empty()) {
            return Err(DataError::NoPromptEpisodes {
                suite,
                task: entry.task,
            });
        }
        Ok(SegmentSampler {
            suite,
            config,
            stats,
            tasks: by_task.into_values().collect(),
            episode_start_share: 0.0,
        })
    }

    /// Draws this share (0 to 1) of the history segments from the first K
    /// steps of an episode (the episode drawn as before), where only the
    /// prompt and the return-to-go say which task it is; the rest as
    /// Prompt-DT draws them. 0 is Prompt-DT's sampler.
    pub fn with_episode_starts(self, share: f64) -> Result<SegmentSampler<'a>, DataError> {
        if !(0.0..=1.0).contains(&share) {
            return Err(DataError::BadEpisodeStartShare { found: share });
        }
        Ok(SegmentSampler {
            episode_start_share: share,
            ..self
        })
    }

    pub fn suite(&self) -> Suite {
        self.suite
    }

    pub fn config(&self) -> &SegmentConfig {
        &self.config
    }

    /// The tasks it samples, ascending.
    pub fn tasks(&self) -> Vec<usize> {
        self.tasks.iter().map(|t| t.task).collect()
    }

    /// `batch_size` pairs, each from a task drawn uniformly.
    pub fn sample<R: Rng + ?Sized>(&self, batch_size: usize, rng: &mut R) -> SegmentBatch {
        self.sample_rows(batch_size, rng, |rng| {
            &self.tasks[rng.random_range(0..self.tasks.len())]
        })
    }

    /// `per_task` pairs from every task, in task order: Prompt-DT's batch,
    /// which draws from each training task at every step.
    pub fn sample_per_task<R: Rng + ?Sized>(&self, per_task: usize, rng: &mut R) -> SegmentBatch {
        let mut row = 0;
        self.sample_rows(per_task * self.tasks.len(), rng, |_| {
            row += 1;
            &self.tasks[(row - 1) / per_task]
        })
    }

    /// `batch_size` pairs, all from `task` (fine-tuning on one task).
    pub fn sample_task<R: Rng + ?Sized>(
        &self,
        task: usize,
        batch_size: usize,
        rng: &mut R,
    ) -> Result<SegmentBatch, DataError> {
        let episodes = self.tasks.iter().find(|t| t.task == task).ok_or_else(|| {
            DataError::UnknownSamplerTask {
                suite: self.suite,
                task,
                known: self.tasks(),
            }
        })?;
        Ok(self.sample_rows(batch_size, rng, |_| episodes))
    }

    fn sample_rows<'s, R: Rng + ?Sized>(
        &'s self,
        batch_size: usize,
        rng: &mut R,
        mut choose_task: impl FnMut(&mut R) -> &'s TaskEpisodes<'a>,
    ) -> SegmentBatch {
        let info = self.suite.info();
        let mut batch = SegmentBatch {
            tasks: Vec::with_capacity(batch_size),
            history: Segments::padded(
                batch_size,
                self.config.history_len,
                info.obs_dim,
                info.act_dim,
            ),
            prompt: Segments::padded(
                batch_size,
                self.config.prompt_len,
                info.obs_dim,
                info.act_dim,
            ),
        };
        for row in 0..batch_size {
            let task = choose_task(rng);
            let step = rng.random_range(
                0..*task
                    .history_ends
                    .last()
                    .expect("a task has at least one episode"),
            );
            let episode = task.history_ends.partition_point(|&end| end <= step);
            let traj = &task.history[episode];
            // The step's offset in its episode, which starts at end − len.
            let start =
                if self.episode_start_share > 0.0 && rng.random_bool(self.episode_start_share) {
                    0
                } else {
                    step + traj.len() - task.history_ends[episode]
                };
            batch.history.fill(
                row,
                traj,
                history_window(traj.len(), start, self.config.history_len),
                self.stats,
                self.config.rtg_scale,
            );
            let prompt = &task.prompts[rng.random_range(0..task.prompts.len())];
            batch.prompt.fill(
                row,
                prompt,
                prompt_window(prompt.len(), self.config.prompt_len),
                self.stats,
                self.config.rtg_scale,
            );
            batch.tasks.push(task.task);
        }
        batch
    }
}
