//! The environment service: a batch of B environments of one suite, stepped
//! in lockstep. [`EnvBatch`] is the whole of its logic and knows no
//! transport: the `pd-env` process wires it to iceoryx2, the launcher's
//! in-process runner calls it directly, and both give the same numbers.
//!
//! Each environment plays `episodes` episodes in a row. Episode `e` of env
//! `i` starts from [`pd_protocol::episode_seed`]`(seed, i, e)`, so an
//! episode interrupted by a policy restart is rerun from the same state
//! ([`EnvBatch::restart_episodes`]), and a restarted env process resumes
//! after the episodes the launcher already has ([`EnvConfig::completed`]).
//! An environment that has played all its episodes keeps stepping from a
//! fresh reset until the others are done (a batch steps as one), and its
//! results are not reported.

mod process;
mod service;

pub use process::{EnvArgs, run_process};
pub use service::{EnvChannels, EnvService, EnvSummary, ShmChannels};

use std::str::FromStr;
use std::time::Duration;

use pd_protocol::{
    EpisodeResult, MAX_ENVS, Message, ObservationBatch, ProtocolError, RolloutFrame,
};
use pd_sim::{BatchEnv, RewardTerms, SimError, Suite};

#[derive(Debug, thiserror::Error)]
pub enum EnvError {
    #[error(transparent)]
    Sim(#[from] SimError),
    #[error(transparent)]
    Protocol(#[from] ProtocolError),
    #[error("{envs} environments: a batch holds 1 to {MAX_ENVS} (pd_protocol::MAX_ENVS)")]
    BatchSize { envs: usize },
    #[error("episodes: must be at least 1")]
    NoEpisodes,
    #[error("completed: {got} counts for {envs} environments; give one count per environment")]
    Completed { got: usize, envs: usize },
    #[error(
        "action batch for step {step}: {got_envs} rows of {got_dim}, expected {envs} rows of {act_dim} ({suite})"
    )]
    ActionShape {
        step: u64,
        got_envs: usize,
        got_dim: usize,
        envs: usize,
        act_dim: usize,
        suite: &'static str,
    },
    #[error(
        "pacing {value:?}: expected lockstep or realtime:<steps per second> (e.g. realtime:20)"
    )]
    Pacing { value: String },
}

/// How the env process waits for actions.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Pacing {
    /// Every step waits for the policy's answer.
    Lockstep,
    /// Steps at a fixed rate; an answer that misses its deadline is replaced
    /// by the previous step's actions, and the miss is counted.
    Realtime { hz: f64 },
}

impl Pacing {
    /// The time between two realtime steps.
    pub fn period(&self) -> Option<Duration> {
        match self {
            Pacing::Lockstep => None,
            Pacing::Realtime { hz } => Some(Duration::from_secs_f64(1.0 / hz)),
        }
    }
}

impl FromStr for Pacing {
    type Err = EnvError;

    fn from_str(text: &str) -> Result<Self, EnvError> {
        let invalid = || EnvError::Pacing {
            value: text.to_string(),
        };
        if text == "lockstep" {
            return Ok(Pacing::Lockstep);
        }
        let hz: f64 = text
            .strip_prefix("realtime:")
            .ok_or_else(invalid)?
            .parse()
            .map_err(|_| invalid())?;
        if hz.is_finite() && hz > 0.0 {
            Ok(Pacing::Realtime { hz })
        } else {
            Err(invalid())
        }
    }
}

impl std::fmt::Display for Pacing {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Pacing::Lockstep => f.write_str("lockstep"),
            Pacing::Realtime { hz } => write!(f, "realtime:{hz}"),
        }
    }
}

/// What a batch runs.
#[derive(Debug, Clone, PartialEq)]
pub struct EnvConfig {
    pub suite: Suite,
    /// The task of each environment (B entries).
    pub tasks: Vec<usize>,
    /// Episodes per environment.
    pub episodes: u32,
    pub seed: u64,
    /// Per environment, the episodes already played (a restarted process
    /// resumes after them); empty for none.
    pub completed: Vec<u32>,
    /// Threads that step the batch (1: the caller's thread alone).
    pub threads: usize,
}

/// A batch of environments and the bookkeeping of their episodes.
pub struct EnvBatch {
    config: EnvConfig,
    batch: BatchEnv,
    obs_dim: usize,
    act_dim: usize,
    /// The step the current observations belong to; actions must answer it.
    step: u64,
    obs: Vec<f64>,
    obs32: Vec<f32>,
    actions: Vec<f64>,
    episode: Vec<u32>,
    returns: Vec<f64>,
    lengths: Vec<u32>,
    success: Vec<bool>,
    rewards: Vec<f32>,
    starts: Vec<bool>,
    dones: Vec<bool>,
    /// With [`EnvBatch::record_rollout`]: the last step's rollout frame of
    /// each environment that played a counted episode in it.
    frames: Option<Vec<RolloutFrame>>,
    /// The suite's id in every message sent.
    wire_suite: u32,
}

impl EnvBatch {
    /// Loads the environments and starts every one's first unplayed episode.
    pub fn new(config: EnvConfig) -> Result<EnvBatch, EnvError> {
        let envs = config.tasks.len();
        if envs == 0 || envs > MAX_ENVS {
            return Err(EnvError::BatchSize { envs });
        }
        if config.episodes == 0 {
            return Err(EnvError::NoEpisodes);
        }
        let episode = match config.completed.len() {
            0 => vec![0; envs],
            n if n == envs => config.completed.clone(),
            got => return Err(EnvError::Completed { got, envs }),
        };
        let batch = BatchEnv::with_threads(config.suite, &config.tasks, config.threads)?;
        let info = config.suite.info();
        let wire_suite = pd_protocol::suite_wire_id(config.suite.name())?;
        let mut env = EnvBatch {
            batch,
            obs_dim: info.obs_dim,
            act_dim: info.act_dim,
            step: 0,
            obs: vec![0.0; envs * info.obs_dim],
            obs32: vec![0.0; envs * info.obs_dim],
            actions: vec![0.0; envs * info.act_dim],
            episode,
            returns: vec![0.0; envs],
            lengths: vec![0; envs],
            success: vec![false; envs],
            rewards: vec![0.0; envs],
            starts: vec![true; envs],
            dones: vec![false; envs],
            frames: None,
            wire_suite,
            config,
        };
        env.restart_episodes();
        Ok(env)
    }

    pub fn len(&self) -> usize {
        self.config.tasks.len()
    }

    pub fn is_empty(&self) -> bool {
        self.config.tasks.is_empty()
    }

    pub fn act_dim(&self) -> usize {
        self.act_dim
    }

    /// The step the current observations belong to.
    pub fn step_index(&self) -> u64 {
        self.step
    }

    /// Whether every environment has played all its episodes.
    pub fn is_finished(&self) -> bool {
        self.episode.iter().all(|&e| e >= self.config.episodes)
    }

    /// Starts every environment's current episode again from its seed (after
    /// a policy restart: the policy's memory of the episode is gone). Returns
    /// the (env, episode) pairs that had begun and are now rerun.
    pub fn restart_episodes(&mut self) -> Vec<(usize, u32)> {
        let mut interrupted = Vec::new();
        for i in 0..self.len() {
            if self.lengths[i] > 0 && self.episode[i] < self.config.episodes {
                interrupted.push((i, self.episode[i]));
            }
            self.reset_env(i);
            self.dones[i] = false;
        }
        self.write_obs32();
        interrupted
    }

    fn reset_env(&mut self, i: usize) {
        let seed = pd_protocol::episode_seed(self.config.seed, i, self.episode[i]);
        let first = self.batch.with_env(i, |env| env.reset(seed));
        self.obs[i * self.obs_dim..(i + 1) * self.obs_dim].copy_from_slice(&first);
        self.returns[i] = 0.0;
        self.lengths[i] = 0;
        self.success[i] = false;
        self.rewards[i] = 0.0;
        self.starts[i] = true;
    }

    fn write_obs32(&mut self) {
        self.obs32
            .iter_mut()
            .zip(&self.obs)
            .for_each(|(o, &x)| *o = x as f32);
    }

    /// Writes the current observations, with each env's episode, flags and last reward.
    pub fn write_observations(&self, out: &mut ObservationBatch) -> Result<(), ProtocolError> {
        out.write(self.step, self.obs_dim, &self.obs32)?;
        for i in 0..self.len() {
            out.set_episode(i, self.episode[i], self.starts[i], self.dones[i])?;
            out.set_reward(i, self.rewards[i])?;
        }
        Ok(())
    }

    /// Steps every environment with its row of `actions` (`act_dim` values
    /// each, answering [`EnvBatch::step_index`]) and appends the episodes
    /// that ended to `finished`.
    pub fn step(
        &mut self,
        actions: &[f32],
        act_dim: usize,
        finished: &mut Vec<EpisodeResult>,
    ) -> Result<(), EnvError> {
        if act_dim != self.act_dim || actions.len() != self.len() * self.act_dim {
            return Err(EnvError::ActionShape {
                step: self.step,
                got_envs: actions.len().checked_div(act_dim).unwrap_or(0),
                got_dim: act_dim,
                envs: self.len(),
                act_dim: self.act_dim,
                suite: self.config.suite.name(),
            });
        }
        self.actions
            .iter_mut()
            .zip(actions)
            .for_each(|(a, &x)| *a = f64::from(x));
        let outcomes = self.batch.step(&self.actions, &mut self.obs)?;
        self.step += 1;
        if let Some(frames) = &mut self.frames {
            frames.clear();
        }
        for (i, outcome) in outcomes.iter().enumerate() {
            self.returns[i] += outcome.reward;
            self.lengths[i] += 1;
            self.rewards[i] = outcome.reward as f32;
            self.starts[i] = false;
            if let RewardTerms::Reach { success: true, .. } = outcome.terms {
                self.success[i] = true;
            }
            self.dones[i] = outcome.terminated || outcome.truncated;
            // Before a reset moves the environment into its next episode.
            if self.frames.is_some() && self.episode[i] < self.config.episodes {
                let frame = self.rollout_frame(i, &actions[i * act_dim..(i + 1) * act_dim])?;
                self.frames.get_or_insert_default().push(frame);
            }
            if !self.dones[i] {
                continue;
            }
            if self.episode[i] < self.config.episodes {
                finished.push(self.result(i));
            }
            self.episode[i] += 1;
            let reward = self.rewards[i];
            self.reset_env(i);
            // The observation is the next episode's first; the reward is the last step's.
            self.rewards[i] = reward;
        }
        self.write_obs32();
        Ok(())
    }

    fn result(&self, i: usize) -> EpisodeResult {
        let mut result = EpisodeResult::zeroed();
        result.env = i as u32;
        result.suite = self.wire_suite;
        result.task = self.config.tasks[i] as u32;
        result.episode = self.episode[i];
        result.episode_return = self.returns[i] as f32;
        result.length = self.lengths[i];
        result.set_success(self.success[i]);
        result
    }

    /// From now on, each step keeps a rollout frame per environment (see [`EnvBatch::rollout_frames`]).
    pub fn record_rollout(&mut self) {
        self.frames = Some(Vec::with_capacity(self.len()));
    }

    /// The last step's rollout frames, one per environment that played a
    /// counted episode in it (none without [`EnvBatch::record_rollout`]).
    pub fn rollout_frames(&self) -> &[RolloutFrame] {
        self.frames.as_deref().unwrap_or_default()
    }

    /// The rollout frame of env `i` right after its step with `action`.
    fn rollout_frame(&self, i: usize, action: &[f32]) -> Result<RolloutFrame, ProtocolError> {
        let mut frame = RolloutFrame::zeroed();
        frame.env = i as u32;
        frame.suite = self.wire_suite;
        frame.task = self.config.tasks[i] as u32;
        frame.episode = self.episode[i];
        frame.step = self.lengths[i];
        frame.reward = self.rewards[i];
        frame.return_so_far = self.returns[i] as f32;
        frame.set_action(action)?;
        let positions: Vec<f32> = self.batch.with_env(i, |env| {
            env.body_positions()
                .iter()
                .flatten()
                .map(|&x| x as f32)
                .collect()
        });
        frame.set_body_positions(&positions)?;
        Ok(frame)
    }
}
