//! The policy service: one batch of actions for one batch of observations.
//!
//! [`PolicyCore`] keeps each environment's context ([`EnvContext`]: its
//! task, episode, step, last observation and reward, the prompt of its
//! task), knows which prompts it still needs ([`PolicyCore::missing_prompts`],
//! asked once per task and cached), and hands the whole batch to a
//! [`PolicyBackend`] at once — the shape batched transformer inference
//! (Prompt-DT) needs. It knows no transport: the `pd-policy` process wires it
//! to iceoryx2, the launcher's in-process runner calls it directly.
//!
//! Backends: [`RandomBackend`] (uniform actions), [`ExpertBackend`] (the
//! data-collection expert of `pd-sim`) and [`PromptDtBackend`] (a
//! pre-trained Prompt-DT or MT-ORL checkpoint, one forward pass per batch).
//! The first two draw their randomness per episode from
//! [`pd_protocol::episode_seed`], so an episode rerun after a restart gets
//! the same actions; Prompt-DT is deterministic.

mod process;
mod service;

pub use process::{PolicyArgs, run_process};
pub use service::{
    ObservationSource, PolicyLinks, PolicyService, ShmLinks, ShmObservations, open_shm_channels,
};

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::str::FromStr;

use pd_experts::{BehaviourPolicy, CheetahExpert, ExpertError, Quality, mppi_config};
use pd_model::{DtPolicy, ModelError, Observed, PromptStep};
use pd_protocol::{GeneratorId, ObservationBatch, Prompt, PromptRequest, ProtocolError};
use pd_sim::{Env, PhysicsState, Robot, SimError, Suite};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    #[error(transparent)]
    Sim(#[from] SimError),
    #[error(transparent)]
    Expert(#[from] ExpertError),
    #[error(transparent)]
    Protocol(#[from] ProtocolError),
    #[error(transparent)]
    Model(#[from] ModelError),
    #[error("policy backend {value:?}: expected random, expert or prompt-dt")]
    UnknownBackend { value: String },
    #[error(
        "the prompt-dt backend needs a checkpoint (a folder from `pd train dt`): pass --checkpoint DIR, or set policy.checkpoint in the launch file"
    )]
    NoCheckpoint,
    #[error(
        "observation batch of step {step}: {got} environments of {got_dim} values, expected {envs} of {obs_dim} ({suite})"
    )]
    ObservationShape {
        step: u64,
        got: usize,
        got_dim: usize,
        envs: usize,
        obs_dim: usize,
        suite: &'static str,
    },
    #[error(
        "an environment of task {task} asks for an action before its episode started: the batch must begin with episode starts"
    )]
    NotStarted { task: usize },
    #[error(
        "environment {env} (task {task}) starts an episode but no prompt for task {task} has arrived"
    )]
    NoPrompt { env: usize, task: usize },
}

/// What the policy knows of one environment.
#[derive(Debug, Clone)]
pub struct EnvContext {
    pub task: usize,
    pub episode: u32,
    /// Steps taken in the current episode.
    pub timestep: u32,
    /// The latest observation.
    pub observation: Vec<f32>,
    /// The reward of the step that led to it.
    pub reward: f32,
    /// The sum of the episode's rewards so far.
    pub return_so_far: f32,
    /// The prompt of the task (cached per task).
    pub prompt: Prompt,
}

/// Computes the actions of a whole batch at once.
pub trait PolicyBackend: Send {
    fn name(&self) -> &'static str;
    /// Environment `env` begins episode `context.episode` (its context is already set).
    fn start_episode(&mut self, env: usize, context: &EnvContext) -> Result<(), PolicyError>;
    /// Writes `contexts.len()` rows of `act_dim` actions into `actions`.
    fn act(&mut self, contexts: &[EnvContext], actions: &mut [f32]) -> Result<(), PolicyError>;
    /// The return an episode is meant to reach, if the backend has one: prompt
    /// requests carry it (a zero-shot diffuser is conditioned on it alone).
    fn target_return(&self) -> Option<f64> {
        None
    }
    /// K*, the tokens of the prompts it reads: prompt requests ask for that
    /// many (the paper's 5 where the backend reads none).
    fn prompt_len(&self) -> usize {
        pd_data::PROMPT_LEN
    }
}

/// The backends there are.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BackendKind {
    Random,
    Expert,
    PromptDt,
}

impl BackendKind {
    pub fn name(self) -> &'static str {
        match self {
            BackendKind::Random => "random",
            BackendKind::Expert => "expert",
            BackendKind::PromptDt => "prompt-dt",
        }
    }
}

/// Which backend, and what it is built from.
#[derive(Debug, Clone, PartialEq)]
pub struct BackendSpec {
    pub kind: BackendKind,
    /// Seed of the random and expert backends' randomness.
    pub seed: u64,
    /// Threads the expert may plan on.
    pub threads: usize,
    /// The Prompt-DT checkpoint folder (prompt-dt only).
    pub checkpoint: Option<PathBuf>,
    /// The return-to-go Prompt-DT episodes start from, instead of the checkpoint's.
    pub target_return: Option<f64>,
}

impl BackendSpec {
    /// A backend without a checkpoint (random or expert).
    pub fn new(kind: BackendKind, seed: u64, threads: usize) -> BackendSpec {
        BackendSpec {
            kind,
            seed,
            threads,
            checkpoint: None,
            target_return: None,
        }
    }

    /// The backend for `suite`.
    pub fn build(&self, suite: Suite) -> Result<Box<dyn PolicyBackend>, PolicyError> {
        Ok(match self.kind {
            BackendKind::Random => Box::new(RandomBackend::new(suite, self.seed)),
            BackendKind::Expert => Box::new(ExpertBackend::new(suite, self.seed, self.threads)),
            BackendKind::PromptDt => {
                let mut backend = PromptDtBackend::load(
                    self.checkpoint
                        .as_deref()
                        .ok_or(PolicyError::NoCheckpoint)?,
                    suite,
                )?;
                if let Some(target) = self.target_return {
                    backend.policy.set_target_return(target);
                }
                Box::new(backend)
            }
        })
    }
}

impl FromStr for BackendKind {
    type Err = PolicyError;

    fn from_str(name: &str) -> Result<Self, PolicyError> {
        match name {
            "random" => Ok(BackendKind::Random),
            "expert" => Ok(BackendKind::Expert),
            "prompt-dt" => Ok(BackendKind::PromptDt),
            _ => Err(PolicyError::UnknownBackend {
                value: name.to_string(),
            }),
        }
    }
}

impl std::fmt::Display for BackendKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// The contexts of a batch, the prompt cache and the backend.
pub struct PolicyCore {
    suite: Suite,
    /// The suite's id in the prompt messages.
    wire_suite: u32,
    tasks: Vec<usize>,
    backend: Box<dyn PolicyBackend>,
    contexts: Vec<EnvContext>,
    prompts: BTreeMap<usize, Prompt>,
    actions: Vec<f32>,
}

impl PolicyCore {
    /// A policy for environments running `tasks` (one entry per environment) of `suite`.
    pub fn new(
        suite: Suite,
        tasks: Vec<usize>,
        backend: Box<dyn PolicyBackend>,
    ) -> Result<PolicyCore, PolicyError> {
        for &task in &tasks {
            suite.check_task(task)?;
        }
        let info = suite.info();
        let contexts = tasks
            .iter()
            .map(|&task| EnvContext {
                task,
                episode: 0,
                timestep: 0,
                observation: vec![0.0; info.obs_dim],
                reward: 0.0,
                return_so_far: 0.0,
                prompt: <Prompt as pd_protocol::Message>::zeroed(),
            })
            .collect();
        Ok(PolicyCore {
            wire_suite: pd_protocol::suite_wire_id(suite.name())?,
            suite,
            actions: vec![0.0; tasks.len() * info.act_dim],
            tasks,
            backend,
            contexts,
            prompts: BTreeMap::new(),
        })
    }

    pub fn backend_name(&self) -> &'static str {
        self.backend.name()
    }

    /// Environments in the batch.
    pub fn len(&self) -> usize {
        self.tasks.len()
    }

    pub fn is_empty(&self) -> bool {
        self.tasks.is_empty()
    }

    pub fn act_dim(&self) -> usize {
        self.suite.info().act_dim
    }

    /// The tasks of the environments that start an episode in `batch` and
    /// whose prompt is not cached yet, ascending, each once.
    pub fn missing_prompts(&self, batch: &ObservationBatch) -> Vec<usize> {
        let mut tasks: Vec<usize> = (0..batch.num_envs().min(self.tasks.len()))
            .filter(|&i| {
                batch.episode_start(i) == Some(true) && !self.prompts.contains_key(&self.tasks[i])
            })
            .map(|i| self.tasks[i])
            .collect();
        tasks.dedup();
        tasks.sort_unstable();
        tasks.dedup();
        tasks
    }

    /// The request for `task`'s prompt, with the backend's target return (0
    /// without one) and prompt length.
    pub fn prompt_request(
        &self,
        request_id: u64,
        task: usize,
    ) -> Result<PromptRequest, PolicyError> {
        let target = self.backend.target_return().unwrap_or(0.0) as f32;
        Ok(PromptRequest::new(
            request_id,
            self.wire_suite,
            task as u32,
            target,
            self.backend.prompt_len(),
            GeneratorId::Dataset,
        )?)
    }

    /// Caches a prompt; returns whether it was one this policy asked for (its suite).
    pub fn add_prompt(&mut self, prompt: &Prompt) -> bool {
        let ours = prompt.suite == self.wire_suite;
        if ours {
            self.prompts.insert(prompt.task as usize, *prompt);
        }
        ours
    }

    /// Updates the contexts from `batch`, starts the episodes that begin in
    /// it, and returns the actions of every environment (`act_dim` per env).
    pub fn act(&mut self, batch: &ObservationBatch) -> Result<&[f32], PolicyError> {
        let info = self.suite.info();
        if batch.num_envs() != self.tasks.len() || batch.obs_dim() != info.obs_dim {
            return Err(PolicyError::ObservationShape {
                step: batch.step(),
                got: batch.num_envs(),
                got_dim: batch.obs_dim(),
                envs: self.tasks.len(),
                obs_dim: info.obs_dim,
                suite: info.name,
            });
        }
        for i in 0..self.tasks.len() {
            let start = batch.episode_start(i) == Some(true);
            let context = &mut self.contexts[i];
            context
                .observation
                .copy_from_slice(batch.observation(i).unwrap_or_default());
            context.reward = batch.reward(i).unwrap_or_default();
            if start {
                let task = context.task;
                context.prompt = *self
                    .prompts
                    .get(&task)
                    .ok_or(PolicyError::NoPrompt { env: i, task })?;
                context.episode = batch.episode(i).unwrap_or_default();
                context.timestep = 0;
                context.return_so_far = 0.0;
                self.backend.start_episode(i, context)?;
            } else {
                context.timestep += 1;
                context.return_so_far += context.reward;
            }
        }
        self.backend.act(&self.contexts, &mut self.actions)?;
        Ok(&self.actions)
    }
}

/// Uniform actions in [−1, 1], from a generator seeded per episode.
pub struct RandomBackend {
    seed: u64,
    act_dim: usize,
    rngs: Vec<ChaCha8Rng>,
}

impl RandomBackend {
    pub fn new(suite: Suite, seed: u64) -> RandomBackend {
        RandomBackend {
            seed,
            act_dim: suite.info().act_dim,
            rngs: Vec::new(),
        }
    }
}

impl PolicyBackend for RandomBackend {
    fn name(&self) -> &'static str {
        "random"
    }

    fn start_episode(&mut self, env: usize, context: &EnvContext) -> Result<(), PolicyError> {
        if self.rngs.len() <= env {
            self.rngs
                .resize_with(env + 1, || ChaCha8Rng::seed_from_u64(0));
        }
        self.rngs[env] =
            ChaCha8Rng::seed_from_u64(pd_protocol::episode_seed(self.seed, env, context.episode));
        Ok(())
    }

    fn act(&mut self, contexts: &[EnvContext], actions: &mut [f32]) -> Result<(), PolicyError> {
        for (rng, row) in self
            .rngs
            .iter_mut()
            .zip(actions.chunks_mut(self.act_dim))
            .take(contexts.len())
        {
            row.iter_mut()
                .for_each(|a| *a = rng.random_range(-1.0..1.0));
        }
        Ok(())
    }
}

/// A `pd-sim` data-collection expert ([`BehaviourPolicy`] of quality
/// expert): for the cheetah MPPI through the true model (`pd collect
/// --expert mppi`'s planner, not the SAC policy of the committed data: its
/// ~10 ms of planning a step gives the fault tests episodes long enough to
/// kill a process in), SAC for the ant, the scripted expert for reach.
/// MPPI plans from the exact physics state, which the policy
/// process does not have; the cheetah's observation holds all of it
/// (qpos[1:], qvel, and the torso position, whose x is qpos[0]), so each
/// environment gets a mirror [`Env`] set to the observed state before it
/// plans. The environments are planned for on up to `threads` threads; the
/// result does not depend on how many.
pub struct ExpertBackend {
    suite: Suite,
    seed: u64,
    threads: usize,
    experts: Vec<Option<Expert>>,
}

struct Expert {
    mirror: Env,
    policy: BehaviourPolicy,
    obs: Vec<f64>,
}

impl ExpertBackend {
    pub fn new(suite: Suite, seed: u64, threads: usize) -> ExpertBackend {
        ExpertBackend {
            suite,
            seed,
            threads: threads.max(1),
            experts: Vec::new(),
        }
    }
}

/// The physics state an observation describes, where it describes all of it.
fn state_from_observation(suite: Suite, obs: &[f64]) -> Option<PhysicsState> {
    match suite.info().robot {
        Robot::Cheetah => {
            let (positions, rest) = obs.split_at(8);
            let (velocities, torso) = rest.split_at(9);
            Some(PhysicsState {
                qpos: [&[torso[0]], positions].concat(),
                qvel: velocities.to_vec(),
                mocap_pos: Vec::new(),
            })
        }
        Robot::Ant | Robot::Sawyer => None,
    }
}

impl Expert {
    fn act(
        &mut self,
        suite: Suite,
        context: &EnvContext,
        out: &mut [f32],
    ) -> Result<(), PolicyError> {
        self.obs
            .iter_mut()
            .zip(&context.observation)
            .for_each(|(o, &x)| *o = f64::from(x));
        if let Some(state) = state_from_observation(suite, &self.obs) {
            self.mirror.set_state(&state)?;
        }
        let action = self.policy.act(&self.mirror, &self.obs)?;
        out.iter_mut().zip(action).for_each(|(o, a)| *o = a as f32);
        Ok(())
    }
}

impl PolicyBackend for ExpertBackend {
    fn name(&self) -> &'static str {
        "expert"
    }

    fn start_episode(&mut self, env: usize, context: &EnvContext) -> Result<(), PolicyError> {
        if self.experts.len() <= env {
            self.experts.resize_with(env + 1, || None);
        }
        let mirror = match self.experts[env].take() {
            Some(expert) if expert.mirror.spec().task == context.task => expert.mirror,
            _ => Env::new(self.suite, context.task)?,
        };
        let planner = CheetahExpert::Mppi(mppi_config(self.suite));
        let policy = BehaviourPolicy::with_cheetah_expert(
            &mirror,
            Quality::Expert,
            pd_protocol::episode_seed(self.seed, env, context.episode),
            &planner,
        )?;
        self.experts[env] = Some(Expert {
            obs: vec![0.0; mirror.spec().obs_dim],
            mirror,
            policy,
        });
        Ok(())
    }

    fn act(&mut self, contexts: &[EnvContext], actions: &mut [f32]) -> Result<(), PolicyError> {
        let act_dim = self.suite.info().act_dim;
        let suite = self.suite;
        let per_thread = contexts.len().div_ceil(self.threads).max(1);
        let experts = &mut self.experts[..contexts.len()];
        std::thread::scope(|scope| {
            let jobs: Vec<_> = experts
                .chunks_mut(per_thread)
                .zip(contexts.chunks(per_thread))
                .zip(actions.chunks_mut(per_thread * act_dim))
                .map(|((experts, contexts), actions)| {
                    scope.spawn(move || {
                        for ((expert, context), out) in experts
                            .iter_mut()
                            .zip(contexts)
                            .zip(actions.chunks_mut(act_dim))
                        {
                            let expert = expert
                                .as_mut()
                                .ok_or(PolicyError::NotStarted { task: context.task })?;
                            expert.act(suite, context, out)?;
                        }
                        Ok::<(), PolicyError>(())
                    })
                })
                .collect();
            jobs.into_iter().try_for_each(|job| {
                job.join()
                    .unwrap_or_else(|panic| std::panic::resume_unwind(panic))
            })
        })
    }
}

/// A pre-trained Prompt-DT (or MT-ORL) checkpoint: every environment's
/// context in one batch, one forward pass per step ([`DtPolicy`], which
/// `pd eval` uses too).
pub struct PromptDtBackend {
    policy: DtPolicy,
}

impl PromptDtBackend {
    /// The checkpoint in `dir`, which must be one for `suite`.
    pub fn load(dir: &Path, suite: Suite) -> Result<PromptDtBackend, PolicyError> {
        Ok(PromptDtBackend {
            policy: DtPolicy::load(dir, suite)?,
        })
    }
}

impl PolicyBackend for PromptDtBackend {
    fn name(&self) -> &'static str {
        if self.policy.prompted() {
            "prompt-dt"
        } else {
            "prompt-dt (mt-orl checkpoint, no prompts)"
        }
    }

    fn start_episode(&mut self, env: usize, context: &EnvContext) -> Result<(), PolicyError> {
        let prompt = if self.policy.prompted() {
            let steps: Vec<PromptStep> = context
                .prompt
                .tokens()
                .map(|t| PromptStep {
                    return_to_go: t.rtg,
                    timestep: t.timestep,
                    state: t.state,
                    action: t.action,
                })
                .collect();
            Some(self.policy.prompt_segments(&steps)?)
        } else {
            None
        };
        Ok(self.policy.start_episode(env, prompt)?)
    }

    fn act(&mut self, contexts: &[EnvContext], actions: &mut [f32]) -> Result<(), PolicyError> {
        let observed: Vec<Observed> = contexts
            .iter()
            .map(|c| Observed {
                observation: &c.observation,
                reward: c.reward,
                episode_start: c.timestep == 0,
            })
            .collect();
        Ok(self.policy.act(&observed, actions)?)
    }

    fn target_return(&self) -> Option<f64> {
        Some(self.policy.checkpoint().target_return)
    }

    fn prompt_len(&self) -> usize {
        self.policy.checkpoint().segments.prompt_len
    }
}
