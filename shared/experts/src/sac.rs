//! Soft Actor-Critic (Haarnoja et al. 2018, with the learned temperature of
//! "SAC: algorithms and applications"), goal-conditioned across every task of
//! a suite: the expert of the ant's and the cheetah's data. MPPI cannot walk
//! the ant within a data budget (issue 3), its cheetah gaits are not
//! imitable by a Prompt-DT, and the paper's data came from SAC replay
//! buffers too.
//!
//! One file, read top to bottom as CleanRL's `sac_continuous_action.py`: the
//! settings, the networks, the replay buffer, the loop. The goal reaches the
//! networks as features appended to the observation ([`goal_features`]), so
//! one network serves all tasks. Episodes that end by the time limit are not
//! terminal: their value is bootstrapped. Training stops and resumes at
//! checkpoints (networks, optimiser moments, replay buffer); a resumed run
//! starts fresh episodes and reseeds its noise from the step it resumes at.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use candle_core::{DType, Device, Tensor, Var};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use crate::ExpertError;
use crate::mlp::{Grad, Mlp};
use pd_numerics::atomic::write_atomically;
use pd_numerics::safetensors_file::{RawTensor, SafetensorsWriteError, write_safetensors};
use pd_sim::RobotModel;
use pd_sim::{Env, RewardTerms};
use pd_sim::{Robot, Suite, TaskParams};

/// The settings of a run; the defaults are CleanRL's for MuJoCo.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SacConfig {
    pub suite: Suite,
    /// Environment steps in all (one gradient step per environment step).
    pub total_steps: usize,
    /// Steps of uniform random actions before learning starts.
    pub learning_starts: usize,
    pub batch_size: usize,
    pub hidden: usize,
    pub gamma: f64,
    /// Polyak factor of the target critics.
    pub tau: f64,
    pub policy_lr: f64,
    pub q_lr: f64,
    /// The actor and temperature update this often, as many times, so they
    /// get as many steps as the critics.
    pub policy_frequency: usize,
    /// Environments stepped side by side, each on its own random task.
    pub envs: usize,
    pub buffer_size: usize,
    pub seed: u64,
    pub checkpoint_every: usize,
    /// The policy is kept this often in `DIR/snapshots/`: the learner's
    /// history, which the replay datasets roll out task by task.
    #[serde(default = "default_snapshot_every")]
    pub snapshot_every: usize,
    pub eval_every: usize,
    /// Weight w of the training-only penalty w·(1 − uprightness) per step
    /// (see [`Robot::uprightness`]): the cheetah otherwise may learn to run on its
    /// back, which meets the reward but makes odd prompts. The ant's episode
    /// ends when it falls, so its default is 0.
    #[serde(default)]
    pub upright_weight: f64,
}

impl SacConfig {
    pub fn new(suite: Suite) -> SacConfig {
        SacConfig {
            suite,
            total_steps: 600_000,
            learning_starts: 5_000,
            batch_size: 256,
            hidden: 256,
            gamma: 0.99,
            tau: 0.005,
            policy_lr: 3e-4,
            q_lr: 1e-3,
            policy_frequency: 2,
            envs: 4,
            buffer_size: 1_000_000,
            seed: 0,
            checkpoint_every: 25_000,
            snapshot_every: default_snapshot_every(),
            eval_every: 20_000,
            upright_weight: if suite.info().robot == Robot::Cheetah {
                1.0
            } else {
                0.0
            },
        }
    }
}

fn default_snapshot_every() -> usize {
    10_000
}

/// What the goal of a task looks like to the networks.
pub fn goal_features(params: &TaskParams) -> Vec<f64> {
    match *params {
        TaskParams::Angle { theta } => vec![theta.cos(), theta.sin()],
        TaskParams::Direction { dir } => vec![dir],
        TaskParams::Velocity { goal_vel } => vec![goal_vel],
        TaskParams::Goal { goal, .. } => goal.to_vec(),
    }
}

/// The name of the goal-conditioned expert that serves `suite`: suites on
/// one robot whose goals read alike share one (ant-dir and ant-dir-ood:
/// "ant"); the cheetah's direction and velocity goals do not.
pub fn expert_name(suite: Suite) -> &'static str {
    match suite {
        Suite::AntDir | Suite::AntDirOod => "ant",
        other => other.name(),
    }
}

fn input_dim(suite: Suite) -> Result<usize, ExpertError> {
    Ok(suite.info().obs_dim + goal_features(&suite.task(0)?).len())
}

/// The goals SAC trains on. Every goal of these suites reads only the
/// torso's planar velocity v, through [`goal_reward`], and the dynamics do
/// not depend on it: a transition is stored with the rest of its reward and
/// v, and each time it is sampled gets a fresh goal with that goal's reward,
/// so every step teaches the critic about every goal.
#[derive(Debug, Clone, Copy)]
enum GoalSpace {
    /// ant-dir: a heading θ, uniform on the circle.
    Angle,
    /// cheetah-dir: forward (+1) or backward (−1), equally often.
    Direction,
    /// cheetah-vel: a target velocity, uniform over the suite's range.
    Velocity { low: f64, high: f64 },
}

impl GoalSpace {
    fn of(suite: Suite) -> Result<GoalSpace, ExpertError> {
        let goals = (0..suite.info().num_tasks)
            .map(|i| suite.task(i))
            .collect::<Result<Vec<_>, _>>()?;
        match goals[0] {
            TaskParams::Angle { .. } => Ok(GoalSpace::Angle),
            TaskParams::Direction { .. } => Ok(GoalSpace::Direction),
            TaskParams::Velocity { .. } => {
                let velocities: Vec<f64> = goals
                    .iter()
                    .filter_map(|g| {
                        if let TaskParams::Velocity { goal_vel } = g {
                            Some(*goal_vel)
                        } else {
                            None
                        }
                    })
                    .collect();
                Ok(GoalSpace::Velocity {
                    low: velocities.iter().copied().fold(f64::INFINITY, f64::min),
                    high: velocities.iter().copied().fold(f64::NEG_INFINITY, f64::max),
                })
            }
            TaskParams::Goal { .. } => Err(ExpertError::InvalidSetting {
                what: "SAC suite",
                value: suite.name().into(),
                expected: "a suite whose goal is a direction or a velocity (ant-dir, ant-dir-ood, cheetah-dir, cheetah-vel); reach's expert is scripted",
            }),
        }
    }

    fn draw(self, rng: &mut ChaCha8Rng) -> TaskParams {
        match self {
            GoalSpace::Angle => TaskParams::Angle {
                theta: rng.random_range(0.0..std::f64::consts::TAU),
            },
            GoalSpace::Direction => TaskParams::Direction {
                dir: if rng.random() { 1.0 } else { -1.0 },
            },
            GoalSpace::Velocity { low, high } => TaskParams::Velocity {
                goal_vel: rng.random_range(low..=high),
            },
        }
    }
}

/// The part of a step's reward its goal decides, from the torso's planar
/// velocity (the rest — control, contact and health terms — does not depend
/// on the goal).
fn goal_reward(params: &TaskParams, velocity: [f64; 2]) -> f64 {
    match *params {
        TaskParams::Angle { theta } => velocity[0] * theta.cos() + velocity[1] * theta.sin(),
        TaskParams::Direction { dir } => dir * velocity[0],
        TaskParams::Velocity { goal_vel } => -(velocity[0] - goal_vel).abs(),
        TaskParams::Goal { .. } => unreachable!("GoalSpace::of refuses goal-position suites"),
    }
}

const LOG_STD_MIN: f64 = -5.0;
const LOG_STD_MAX: f64 = 2.0;

/// The tanh-squashed Gaussian policy: the network outputs the mean and the
/// log standard deviation of each action dimension.
struct Actor {
    net: Mlp,
    act_dim: usize,
}

impl Actor {
    fn mean_and_log_std(&self, x: &Tensor, grad: Grad) -> candle_core::Result<(Tensor, Tensor)> {
        let out = self.net.forward(x, grad)?;
        let mean = out.narrow(1, 0, self.act_dim)?;
        let squashed = out.narrow(1, self.act_dim, self.act_dim)?.tanh()?;
        let log_std = squashed.affine(
            0.5 * (LOG_STD_MAX - LOG_STD_MIN),
            LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN),
        )?;
        Ok((mean, log_std))
    }

    /// Actions drawn with the standard normal `noise`, and their log-density
    /// (the Gaussian's, corrected for the tanh).
    fn sample(
        &self,
        x: &Tensor,
        noise: &Tensor,
        grad: Grad,
    ) -> candle_core::Result<(Tensor, Tensor)> {
        let (mean, log_std) = self.mean_and_log_std(x, grad)?;
        let action = (mean + (log_std.exp()? * noise)?)?.tanh()?;
        let gaussian = ((noise.sqr()? * -0.5)? - log_std)?
            .affine(1.0, -0.5 * (2.0 * std::f64::consts::PI).ln())?;
        let squash = (action.sqr()?.affine(-1.0, 1.0 + 1e-6))?.log()?;
        let log_prob = (gaussian - squash)?.sum_keepdim(1)?;
        Ok((action, log_prob))
    }
}

/// Adam with bias correction (Kingma and Ba 2015) as one loop over each
/// parameter's values: candle would spend ten allocating tensor operations
/// per parameter per step. Its moments are kept so a run can stop and resume.
struct Adam {
    lr: f64,
    step: i32,
    moments: Vec<(Vec<f32>, Vec<f32>)>,
}

const ADAM_BETAS: (f32, f32) = (0.9, 0.999);
const ADAM_EPS: f32 = 1e-8;

impl Adam {
    fn new(vars: &[&Var], lr: f64) -> Adam {
        Adam {
            lr,
            step: 0,
            moments: vars
                .iter()
                .map(|v| (vec![0.0; v.elem_count()], vec![0.0; v.elem_count()]))
                .collect(),
        }
    }

    fn update(
        &mut self,
        vars: &[&Var],
        grads: &candle_core::backprop::GradStore,
    ) -> candle_core::Result<()> {
        self.step += 1;
        let (b1, b2) = ADAM_BETAS;
        let step_size = (self.lr / (1.0 - (b1 as f64).powi(self.step))) as f32;
        let v_correction = 1.0 / (1.0 - (b2 as f64).powi(self.step)) as f32;
        for (var, (m, v)) in vars.iter().zip(self.moments.iter_mut()) {
            let Some(g) = grads.get(var) else { continue };
            let g = g.flatten_all()?.to_vec1::<f32>()?;
            let mut p = var.flatten_all()?.to_vec1::<f32>()?;
            for i in 0..p.len() {
                m[i] = b1 * m[i] + (1.0 - b1) * g[i];
                v[i] = b2 * v[i] + (1.0 - b2) * g[i] * g[i];
                p[i] -= step_size * m[i] / ((v[i] * v_correction).sqrt() + ADAM_EPS);
            }
            var.set(&Tensor::from_vec(p, var.dims(), &Device::Cpu)?)?;
        }
        Ok(())
    }
}

/// Transitions without their goal, oldest overwritten first once full; a
/// sampled transition gets a goal drawn from [`GoalSpace`] (any early
/// stumble in some direction already pays for that direction).
struct ReplayBuffer {
    capacity: usize,
    obs_dim: usize,
    act_dim: usize,
    goals: GoalSpace,
    goal_dim: usize,
    len: usize,
    next_slot: usize,
    observations: Vec<f32>,
    actions: Vec<f32>,
    base_rewards: Vec<f32>,
    velocities: Vec<f32>,
    next_observations: Vec<f32>,
    terminals: Vec<f32>,
}

/// One transition as the buffer keeps it.
struct Transition<'a> {
    obs: &'a [f32],
    action: &'a [f32],
    base_reward: f32,
    velocity: [f32; 2],
    next_obs: &'a [f32],
    terminal: bool,
}

struct Batch {
    inputs: Tensor,
    actions: Tensor,
    rewards: Tensor,
    next_inputs: Tensor,
    terminals: Tensor,
}

impl ReplayBuffer {
    fn new(capacity: usize, suite: Suite) -> Result<ReplayBuffer, ExpertError> {
        let info = suite.info();
        Ok(ReplayBuffer {
            capacity,
            obs_dim: info.obs_dim,
            act_dim: info.act_dim,
            goals: GoalSpace::of(suite)?,
            goal_dim: input_dim(suite)? - info.obs_dim,
            len: 0,
            next_slot: 0,
            observations: Vec::new(),
            actions: Vec::new(),
            base_rewards: Vec::new(),
            velocities: Vec::new(),
            next_observations: Vec::new(),
            terminals: Vec::new(),
        })
    }

    fn push(&mut self, t: &Transition) {
        let terminal = if t.terminal { 1.0 } else { 0.0 };
        if self.len < self.capacity {
            self.observations.extend_from_slice(t.obs);
            self.actions.extend_from_slice(t.action);
            self.base_rewards.push(t.base_reward);
            self.velocities.extend_from_slice(&t.velocity);
            self.next_observations.extend_from_slice(t.next_obs);
            self.terminals.push(terminal);
            self.len += 1;
        } else {
            let (i, d, a) = (self.next_slot, self.obs_dim, self.act_dim);
            self.observations[i * d..(i + 1) * d].copy_from_slice(t.obs);
            self.actions[i * a..(i + 1) * a].copy_from_slice(t.action);
            self.base_rewards[i] = t.base_reward;
            self.velocities[2 * i..2 * i + 2].copy_from_slice(&t.velocity);
            self.next_observations[i * d..(i + 1) * d].copy_from_slice(t.next_obs);
            self.terminals[i] = terminal;
        }
        self.next_slot = (self.next_slot + 1) % self.capacity;
    }

    /// `n` transitions drawn uniformly, each with a goal drawn from the suite's.
    fn sample(&self, n: usize, rng: &mut ChaCha8Rng) -> candle_core::Result<Batch> {
        let (d, a, width) = (self.obs_dim, self.act_dim, self.obs_dim + self.goal_dim);
        let (mut inputs, mut next_inputs) =
            (Vec::with_capacity(n * width), Vec::with_capacity(n * width));
        let (mut actions, mut rewards, mut terminals) = (
            Vec::with_capacity(n * a),
            Vec::with_capacity(n),
            Vec::with_capacity(n),
        );
        for _ in 0..n {
            let i = rng.random_range(0..self.len);
            let goal = self.goals.draw(rng);
            let features = goal_features(&goal);
            inputs.extend_from_slice(&self.observations[i * d..(i + 1) * d]);
            inputs.extend(features.iter().map(|&x| x as f32));
            next_inputs.extend_from_slice(&self.next_observations[i * d..(i + 1) * d]);
            next_inputs.extend(features.iter().map(|&x| x as f32));
            actions.extend_from_slice(&self.actions[i * a..(i + 1) * a]);
            let velocity = [
                self.velocities[2 * i] as f64,
                self.velocities[2 * i + 1] as f64,
            ];
            rewards.push(self.base_rewards[i] + goal_reward(&goal, velocity) as f32);
            terminals.push(self.terminals[i]);
        }
        Ok(Batch {
            inputs: Tensor::from_vec(inputs, (n, width), &Device::Cpu)?,
            actions: Tensor::from_vec(actions, (n, a), &Device::Cpu)?,
            rewards: Tensor::from_vec(rewards, (n, 1), &Device::Cpu)?,
            next_inputs: Tensor::from_vec(next_inputs, (n, width), &Device::Cpu)?,
            terminals: Tensor::from_vec(terminals, (n, 1), &Device::Cpu)?,
        })
    }
}

fn normal(n: usize, rng: &mut ChaCha8Rng) -> Vec<f32> {
    (0..n)
        .map(|_| rng.sample::<f32, _>(StandardNormal))
        .collect()
}

/// What a running training reports.
#[derive(Debug, Clone)]
pub enum SacEvent {
    /// Every 1000 steps: the averages since the last report.
    Progress {
        step: usize,
        total_steps: usize,
        steps_per_s: f64,
        q_loss: f64,
        actor_loss: f64,
        alpha: f64,
        episode_return: Option<f64>,
    },
    /// The deterministic policy's return on each test task.
    Eval {
        step: usize,
        returns: Vec<(usize, f64)>,
    },
    Checkpoint {
        step: usize,
        path: PathBuf,
    },
    Resumed {
        step: usize,
    },
}

/// The learner: networks, optimisers and the replay buffer.
pub struct Sac {
    config: SacConfig,
    actor: Actor,
    q: [Mlp; 2],
    q_target: [Mlp; 2],
    log_alpha: Var,
    actor_opt: Adam,
    q_opt: Adam,
    alpha_opt: Adam,
    buffer: ReplayBuffer,
    step: usize,
}

const CHECKPOINT_FILE: &str = "checkpoint.safetensors";
const POLICY_FILE: &str = "policy.safetensors";
const SNAPSHOT_DIR: &str = "snapshots";

/// Where a run in `dir` keeps its policy as it was after `step` steps.
pub fn snapshot_path(dir: &Path, step: usize) -> PathBuf {
    dir.join(SNAPSHOT_DIR).join(snapshot_name(step))
}

fn snapshot_name(step: usize) -> String {
    format!("policy-{step:07}.safetensors")
}

/// The policy snapshots in `folder` (a run's `snapshots/` or an installed
/// history), by step; an error when there are none.
pub fn snapshots(folder: &Path) -> Result<Vec<(usize, PathBuf)>, ExpertError> {
    let missing = || ExpertError::MissingHistory {
        path: folder.to_path_buf(),
    };
    let entries = std::fs::read_dir(folder).map_err(|_| missing())?;
    let mut found = Vec::new();
    for entry in entries.flatten() {
        let path = entry.path();
        let step = path.file_name().and_then(|n| n.to_str()).and_then(|n| {
            n.strip_prefix("policy-")?
                .strip_suffix(".safetensors")?
                .parse()
                .ok()
        });
        if let Some(step) = step {
            found.push((step, path));
        }
    }
    if found.is_empty() {
        return Err(missing());
    }
    found.sort();
    Ok(found)
}

/// Copies a run's snapshots into `folder`, the history the replay datasets
/// are rolled out from; snapshots of an earlier run there are removed first,
/// so one history never mixes two runs.
pub fn install_snapshots(run_dir: &Path, folder: &Path) -> Result<usize, ExpertError> {
    let found = snapshots(&run_dir.join(SNAPSHOT_DIR))?;
    for (_, stale) in snapshots(folder).unwrap_or_default() {
        std::fs::remove_file(&stale).map_err(|source| ExpertError::Write {
            path: stale,
            source,
        })?;
    }
    for (step, path) in &found {
        let bytes = std::fs::read(path).map_err(|e| ExpertError::BadCheckpoint {
            path: path.clone(),
            reason: e.to_string(),
        })?;
        let target = folder.join(snapshot_name(*step));
        write_atomically(&target, &bytes).map_err(|source| ExpertError::Write {
            path: target,
            source,
        })?;
    }
    Ok(found.len())
}

impl Sac {
    pub fn new(config: SacConfig) -> Result<Sac, ExpertError> {
        let buffer = ReplayBuffer::new(config.buffer_size, config.suite)?;
        Sac::build(config, buffer).map_err(candle_error)
    }

    fn build(config: SacConfig, buffer: ReplayBuffer) -> candle_core::Result<Sac> {
        let info = config.suite.info();
        let input = info.obs_dim + buffer.goal_dim;
        let mut rng = ChaCha8Rng::seed_from_u64(config.seed);
        let actor = Actor {
            net: Mlp::new(input, config.hidden, 2 * info.act_dim, &mut rng)?,
            act_dim: info.act_dim,
        };
        let q = [
            Mlp::new(input + info.act_dim, config.hidden, 1, &mut rng)?,
            Mlp::new(input + info.act_dim, config.hidden, 1, &mut rng)?,
        ];
        let q_target = [q[0].copy()?, q[1].copy()?];
        let log_alpha = Var::zeros(1, DType::F32, &Device::Cpu)?;
        let actor_opt = Adam::new(&[&actor.net.theta], config.policy_lr);
        let q_opt = Adam::new(&q_vars(&q), config.q_lr);
        let alpha_opt = Adam::new(&[&log_alpha], config.q_lr);
        Ok(Sac {
            config,
            actor,
            q,
            q_target,
            log_alpha,
            actor_opt,
            q_opt,
            alpha_opt,
            buffer,
            step: 0,
        })
    }

    fn alpha(&self) -> candle_core::Result<f64> {
        Ok(self.log_alpha.as_tensor().exp()?.to_vec1::<f32>()?[0] as f64)
    }

    /// One gradient step of the critics and, on its turn, of the actor and
    /// the temperature. Returns (critic loss, actor loss if updated).
    fn update(&mut self, rng: &mut ChaCha8Rng) -> candle_core::Result<(f64, Option<f64>)> {
        let (n, a) = (self.config.batch_size, self.actor.act_dim);
        let batch = self.buffer.sample(n, rng)?;
        let alpha = self.alpha()?;
        let next_noise = Tensor::from_vec(normal(n * a, rng), (n, a), &Device::Cpu)?;
        let (next_action, next_log_prob) =
            self.actor
                .sample(&batch.next_inputs, &next_noise, Grad::Constant)?;
        let next_pair = Tensor::cat(&[&batch.next_inputs, &next_action], 1)?;
        let next_q = self.q_target[0]
            .forward(&next_pair, Grad::Constant)?
            .minimum(&self.q_target[1].forward(&next_pair, Grad::Constant)?)?;
        let soft_value = (next_q - (next_log_prob * alpha)?)?;
        let not_terminal = batch.terminals.affine(-1.0, 1.0)?;
        let target = (batch.rewards
            + (not_terminal * soft_value)?.affine(self.config.gamma, 0.0)?)?
        .detach();

        let pair = Tensor::cat(&[&batch.inputs, &batch.actions], 1)?;
        let q_loss = ((self.q[0].forward(&pair, Grad::Track)? - &target)?
            .sqr()?
            .mean_all()?
            + (self.q[1].forward(&pair, Grad::Track)? - &target)?
                .sqr()?
                .mean_all()?)?;
        let grads = q_loss.backward()?;
        self.q_opt.update(&q_vars(&self.q), &grads)?;
        let q_loss = q_loss.to_scalar::<f32>()? as f64;

        let mut actor_loss = None;
        if self.step.is_multiple_of(self.config.policy_frequency) {
            for _ in 0..self.config.policy_frequency {
                let noise = Tensor::from_vec(normal(n * a, rng), (n, a), &Device::Cpu)?;
                let (action, log_prob) = self.actor.sample(&batch.inputs, &noise, Grad::Track)?;
                let pair = Tensor::cat(&[&batch.inputs, &action], 1)?;
                let q = self.q[0]
                    .forward(&pair, Grad::Constant)?
                    .minimum(&self.q[1].forward(&pair, Grad::Constant)?)?;
                let loss = ((&log_prob * self.alpha()?)? - q)?.mean_all()?;
                let grads = loss.backward()?;
                self.actor_opt.update(&[&self.actor.net.theta], &grads)?;
                actor_loss = Some(loss.to_scalar::<f32>()? as f64);

                let target_entropy = -(a as f64);
                let entropy_gap = log_prob.detach().affine(1.0, target_entropy)?.mean_all()?;
                let alpha_loss =
                    (self.log_alpha.as_tensor().broadcast_mul(&entropy_gap)? * -1.0)?.sum_all()?;
                let grads = alpha_loss.backward()?;
                self.alpha_opt.update(&[&self.log_alpha], &grads)?;
            }
        }

        for (online, target) in self.q.iter().zip(self.q_target.iter()) {
            let (v, t) = (online.theta.as_tensor(), target.theta.as_tensor());
            target
                .theta
                .set(&((v * self.config.tau)? + (t * (1.0 - self.config.tau))?)?)?;
        }
        Ok((q_loss, actor_loss))
    }

    /// Trains until `total_steps`, checkpointing into `dir` (resuming from
    /// its checkpoint if there is one) and writing the policy to
    /// `dir/policy.safetensors` at every checkpoint.
    pub fn train(
        config: SacConfig,
        dir: &Path,
        on_event: &dyn Fn(SacEvent),
    ) -> Result<PathBuf, ExpertError> {
        pd_numerics::heap::keep_tensors_on_the_heap();
        let checkpoint = dir.join(CHECKPOINT_FILE);
        let mut sac = if checkpoint.exists() {
            let sac = Sac::load_checkpoint(&checkpoint, config)?;
            on_event(SacEvent::Resumed { step: sac.step });
            sac
        } else {
            Sac::new(config)?
        };
        sac.run(dir, on_event)?;
        Ok(dir.join(POLICY_FILE))
    }

    fn run(&mut self, dir: &Path, on_event: &dyn Fn(SacEvent)) -> Result<(), ExpertError> {
        let suite = self.config.suite;
        let info = suite.info();
        let model = RobotModel::load(info.robot)?;
        // Noise and tasks depend on where the run (re)starts, so a resumed
        // run is reproducible from its checkpoint.
        let mut rng = ChaCha8Rng::seed_from_u64(
            self.config.seed ^ (self.step as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15),
        );
        let mut envs: Vec<Worker> = (0..self.config.envs)
            .map(|_| Worker::start(&model, suite, &mut rng))
            .collect::<Result<_, _>>()?;
        let mut meter = Meter::new(self.step);
        while self.step < self.config.total_steps {
            for worker in &mut envs {
                let action = if self.step < self.config.learning_starts {
                    (0..info.act_dim)
                        .map(|_| rng.random_range(-1.0f32..1.0))
                        .collect()
                } else {
                    self.act(&worker.input(), Some(&mut rng))
                        .map_err(candle_error)?
                };
                if let Some(finished) =
                    worker.step(&action, &mut self.buffer, &model, &self.config, &mut rng)?
                {
                    meter.returns.push(finished);
                }
                self.step += 1;
                if self.step > self.config.learning_starts {
                    let (q_loss, actor_loss) = self.update(&mut rng).map_err(candle_error)?;
                    meter.add(q_loss, actor_loss);
                }
                if self.step.is_multiple_of(1000) {
                    on_event(meter.report(
                        self.step,
                        self.config.total_steps,
                        self.alpha().map_err(candle_error)?,
                    ));
                }
                if self.step.is_multiple_of(self.config.eval_every)
                    || self.step == self.config.total_steps
                {
                    let returns = self.evaluate(&model, &suite.test_tasks(), self.config.seed)?;
                    on_event(SacEvent::Eval {
                        step: self.step,
                        returns,
                    });
                }
                if self.step.is_multiple_of(self.config.snapshot_every)
                    || self.step == self.config.total_steps
                {
                    self.policy().save(&snapshot_path(dir, self.step))?;
                }
                if self.step.is_multiple_of(self.config.checkpoint_every)
                    || self.step == self.config.total_steps
                {
                    let path = dir.join(CHECKPOINT_FILE);
                    self.save_checkpoint(&path)?;
                    self.policy().save(&dir.join(POLICY_FILE))?;
                    on_event(SacEvent::Checkpoint {
                        step: self.step,
                        path,
                    });
                }
                if self.step >= self.config.total_steps {
                    break;
                }
            }
        }
        Ok(())
    }

    /// The policy's action for one network input; with `rng` drawn from it,
    /// without, its mean.
    fn act(&self, input: &[f32], rng: Option<&mut ChaCha8Rng>) -> candle_core::Result<Vec<f32>> {
        let x = Tensor::from_slice(input, (1, input.len()), &Device::Cpu)?;
        let action = match rng {
            Some(rng) => {
                let noise = Tensor::from_vec(
                    normal(self.actor.act_dim, rng),
                    (1, self.actor.act_dim),
                    &Device::Cpu,
                )?;
                self.actor.sample(&x, &noise, Grad::Constant)?.0
            }
            None => self.actor.mean_and_log_std(&x, Grad::Constant)?.0.tanh()?,
        };
        action.flatten_all()?.to_vec1()
    }

    fn evaluate(
        &self,
        model: &Arc<RobotModel>,
        tasks: &[usize],
        seed: u64,
    ) -> Result<Vec<(usize, f64)>, ExpertError> {
        let policy = self.policy();
        tasks
            .iter()
            .map(|&task| {
                Ok((
                    task,
                    policy
                        .rollout(model, self.config.suite, task, seed)?
                        .episode_return,
                ))
            })
            .collect()
    }

    /// The current deterministic policy, detached from training.
    pub fn policy(&self) -> SacPolicy {
        let pieces = self
            .actor
            .net
            .pieces()
            .expect("slicing the parameters on the CPU cannot fail");
        let layers = pieces
            .chunks_exact(2)
            .map(|p| (p[0].clone(), p[1].clone()))
            .collect();
        SacPolicy {
            suite: self.config.suite,
            act_dim: self.actor.act_dim,
            layers,
            steps: self.step,
        }
    }

    /// The networks' parameters by checkpoint name: `<net>.<i>` for the
    /// pieces w0, b0, w1, b1, w2, b2 of each network.
    fn networks(&self) -> [(&'static str, &Mlp); 5] {
        [
            ("actor", &self.actor.net),
            ("q0", &self.q[0]),
            ("q1", &self.q[1]),
            ("q0_target", &self.q_target[0]),
            ("q1_target", &self.q_target[1]),
        ]
    }

    fn named_tensors(&self) -> candle_core::Result<Vec<(String, Tensor)>> {
        let mut named = Vec::new();
        for (prefix, net) in self.networks() {
            for (i, piece) in net.pieces()?.into_iter().enumerate() {
                named.push((format!("{prefix}.{i}"), piece));
            }
        }
        named.push((
            "log_alpha.0".to_string(),
            self.log_alpha.as_detached_tensor(),
        ));
        Ok(named)
    }

    fn save_checkpoint(&self, path: &Path) -> Result<(), ExpertError> {
        let b = &self.buffer;
        let (n, d, a) = (b.len, b.obs_dim, b.act_dim);
        let mut tensors: Vec<(String, Vec<usize>, Vec<f32>)> = self
            .named_tensors()
            .map_err(candle_error)?
            .into_iter()
            .map(|(name, t)| Ok((name, t.dims().to_vec(), t.flatten_all()?.to_vec1::<f32>()?)))
            .collect::<candle_core::Result<_>>()
            .map_err(candle_error)?;
        for (name, opt) in [
            ("actor_opt", &self.actor_opt),
            ("q_opt", &self.q_opt),
            ("alpha_opt", &self.alpha_opt),
        ] {
            for (i, (m, v)) in opt.moments.iter().enumerate() {
                tensors.push((format!("{name}.m.{i}"), vec![m.len()], m.clone()));
                tensors.push((format!("{name}.v.{i}"), vec![v.len()], v.clone()));
            }
        }
        for (name, shape, data) in [
            ("buffer.observations", vec![n, d], &b.observations),
            ("buffer.actions", vec![n, a], &b.actions),
            ("buffer.base_rewards", vec![n], &b.base_rewards),
            ("buffer.velocities", vec![n, 2], &b.velocities),
            ("buffer.next_observations", vec![n, d], &b.next_observations),
            ("buffer.terminals", vec![n], &b.terminals),
        ] {
            tensors.push((name.to_string(), shape, data.clone()));
        }
        let state = CheckpointState {
            config: self.config.clone(),
            step: self.step,
            next_slot: b.next_slot,
            optimiser_steps: [self.actor_opt.step, self.q_opt.step, self.alpha_opt.step],
        };
        let metadata = HashMap::from([(
            "sac".to_string(),
            serde_json::to_string(&state).expect("plain data serialises"),
        )]);
        write_f32_tensors(path, &tensors, metadata)
    }

    fn load_checkpoint(path: &Path, config: SacConfig) -> Result<Sac, ExpertError> {
        let bad = |reason: String| ExpertError::BadCheckpoint {
            path: path.to_path_buf(),
            reason,
        };
        let bytes = std::fs::read(path).map_err(|e| bad(e.to_string()))?;
        let (_, header) =
            safetensors::SafeTensors::read_metadata(&bytes).map_err(|e| bad(e.to_string()))?;
        let state: CheckpointState = header
            .metadata()
            .as_ref()
            .and_then(|m| m.get("sac"))
            .ok_or_else(|| bad("no 'sac' metadata".into()))
            .and_then(|json| serde_json::from_str(json).map_err(|e| bad(e.to_string())))?;
        let saved = CheckpointState {
            config: SacConfig {
                total_steps: config.total_steps,
                ..state.config.clone()
            },
            ..state
        };
        if saved.config != config {
            return Err(bad(format!(
                "it was made with other settings ({:?}); delete its folder to start afresh, or rerun with those settings",
                state.config
            )));
        }
        let file = safetensors::SafeTensors::deserialize(&bytes).map_err(|e| bad(e.to_string()))?;
        let mut sac = Sac::new(config)?;
        let get = |name: &str| -> Result<Vec<f32>, ExpertError> {
            let view = file.tensor(name).map_err(|e| bad(format!("{name}: {e}")))?;
            Ok(view
                .data()
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect())
        };
        let restore = |shape: &[usize], name: &str| -> Result<Vec<f32>, ExpertError> {
            let data = get(name)?;
            let expected: usize = shape.iter().product();
            if data.len() != expected {
                return Err(bad(format!(
                    "{name} has {} values, expected {expected} ({shape:?})",
                    data.len()
                )));
            }
            Ok(data)
        };
        for (prefix, net) in sac.networks() {
            let pieces = net
                .dims
                .piece_shapes()
                .iter()
                .enumerate()
                .map(|(i, shape)| restore(shape, &format!("{prefix}.{i}")))
                .collect::<Result<Vec<_>, _>>()?;
            net.set_pieces(&pieces).map_err(candle_error)?;
        }
        let log_alpha = restore(&[1], "log_alpha.0")?;
        sac.log_alpha
            .set(&Tensor::from_vec(log_alpha, 1, &Device::Cpu).map_err(candle_error)?)
            .map_err(candle_error)?;
        for (name, opt, step) in [
            ("actor_opt", &mut sac.actor_opt, state.optimiser_steps[0]),
            ("q_opt", &mut sac.q_opt, state.optimiser_steps[1]),
            ("alpha_opt", &mut sac.alpha_opt, state.optimiser_steps[2]),
        ] {
            opt.step = step;
            for (i, (m, v)) in opt.moments.iter_mut().enumerate() {
                for (kind, moment) in [("m", m), ("v", v)] {
                    let name = format!("{name}.{kind}.{i}");
                    let data = get(&name)?;
                    if data.len() != moment.len() {
                        return Err(bad(format!(
                            "{name} has {} values, expected {}",
                            data.len(),
                            moment.len()
                        )));
                    }
                    *moment = data;
                }
            }
        }
        let b = &mut sac.buffer;
        b.observations = get("buffer.observations")?;
        b.actions = get("buffer.actions")?;
        b.base_rewards = get("buffer.base_rewards")?;
        b.velocities = get("buffer.velocities")?;
        b.next_observations = get("buffer.next_observations")?;
        b.terminals = get("buffer.terminals")?;
        b.len = b.base_rewards.len();
        b.next_slot = state.next_slot;
        let widths = [
            (&b.observations, b.obs_dim),
            (&b.next_observations, b.obs_dim),
            (&b.actions, b.act_dim),
            (&b.velocities, 2),
            (&b.terminals, 1),
        ];
        if widths
            .iter()
            .any(|(data, width)| data.len() != b.len * width)
        {
            return Err(bad("the replay buffer's arrays disagree in length".into()));
        }
        sac.step = state.step;
        Ok(sac)
    }
}

#[derive(Serialize, Deserialize)]
struct CheckpointState {
    config: SacConfig,
    step: usize,
    next_slot: usize,
    optimiser_steps: [i32; 3],
}

fn q_vars(q: &[Mlp; 2]) -> Vec<&Var> {
    q.iter().map(|net| &net.theta).collect()
}

fn candle_error(e: candle_core::Error) -> ExpertError {
    ExpertError::Candle {
        reason: e.to_string(),
    }
}

fn write_f32_tensors(
    path: &Path,
    tensors: &[(String, Vec<usize>, Vec<f32>)],
    metadata: HashMap<String, String>,
) -> Result<(), ExpertError> {
    let raw: Vec<(&str, RawTensor)> = tensors
        .iter()
        .map(|(name, shape, data)| (name.as_str(), RawTensor::f32(shape.clone(), data)))
        .collect();
    write_safetensors(path, raw.iter().map(|(name, t)| (*name, t)), Some(metadata)).map_err(|e| {
        match e {
            SafetensorsWriteError::Io(source) => ExpertError::Write {
                path: path.to_path_buf(),
                source,
            },
            SafetensorsWriteError::Encode(reason) => ExpertError::BadCheckpoint {
                path: path.to_path_buf(),
                reason,
            },
        }
    })
}

/// One training environment: its task (redrawn every episode), its current
/// observation and the return so far.
struct Worker {
    env: Env,
    obs: Vec<f64>,
    torso: usize,
    episode_return: f64,
}

impl Worker {
    fn start(
        model: &Arc<RobotModel>,
        suite: Suite,
        rng: &mut ChaCha8Rng,
    ) -> Result<Worker, ExpertError> {
        let mut env = Env::with_model(
            model.clone(),
            suite,
            rng.random_range(0..suite.info().num_tasks),
        )?;
        let obs = env.reset(rng.random());
        let torso = env.body_names().iter().position(|name| name == "torso").ok_or_else(|| ExpertError::InvalidSetting { what: "SAC suite", value: suite.name().into(), expected: "a suite whose robot has a torso body (ant-dir, ant-dir-ood, cheetah-dir, cheetah-vel)" })?;
        Ok(Worker {
            env,
            obs,
            torso,
            episode_return: 0.0,
        })
    }

    fn input(&self) -> Vec<f32> {
        network_input(&self.obs, &goal_features(&self.env.spec().params))
    }

    /// Steps with `action`, stores the transition (its reward less the goal's
    /// part, less the upright penalty); at the episode's end starts the next
    /// one and returns the finished return.
    fn step(
        &mut self,
        action: &[f32],
        buffer: &mut ReplayBuffer,
        model: &Arc<RobotModel>,
        config: &SacConfig,
        rng: &mut ChaCha8Rng,
    ) -> Result<Option<f64>, ExpertError> {
        let before = self.env.body_positions()[self.torso];
        let action64: Vec<f64> = action.iter().map(|&a| a as f64).collect();
        let step = self.env.step(&action64)?;
        // The velocity the environment's reward read: the cheetah's from its
        // root joint, the ant's from its torso's position (as Gymnasium's).
        let velocity = match step.terms {
            RewardTerms::Cheetah { forward_vel, .. } => [forward_vel, 0.0],
            _ => {
                let (after, dt) = (self.env.body_positions()[self.torso], self.env.dt());
                [(after[0] - before[0]) / dt, (after[1] - before[1]) / dt]
            }
        };
        let tilt = 1.0
            - config
                .suite
                .info()
                .robot
                .uprightness(&self.env.state().qpos);
        let base_reward = step.reward
            - goal_reward(&self.env.spec().params, velocity)
            - config.upright_weight * tilt;
        let obs: Vec<f32> = self.obs.iter().map(|&x| x as f32).collect();
        let next_obs: Vec<f32> = step.obs.iter().map(|&x| x as f32).collect();
        buffer.push(&Transition {
            obs: &obs,
            action,
            base_reward: base_reward as f32,
            velocity: [velocity[0] as f32, velocity[1] as f32],
            next_obs: &next_obs,
            terminal: step.terminated,
        });
        self.episode_return += step.reward;
        if !(step.terminated || step.truncated) {
            self.obs = step.obs;
            return Ok(None);
        }
        let finished = self.episode_return;
        *self = Worker::start(model, config.suite, rng)?;
        Ok(Some(finished))
    }
}

fn network_input(obs: &[f64], goal: &[f64]) -> Vec<f32> {
    obs.iter().chain(goal).map(|&x| x as f32).collect()
}

/// Averages between two progress reports.
struct Meter {
    since: Instant,
    since_step: usize,
    q_losses: Vec<f64>,
    actor_losses: Vec<f64>,
    returns: Vec<f64>,
}

impl Meter {
    fn new(step: usize) -> Meter {
        Meter {
            since: Instant::now(),
            since_step: step,
            q_losses: Vec::new(),
            actor_losses: Vec::new(),
            returns: Vec::new(),
        }
    }

    fn add(&mut self, q_loss: f64, actor_loss: Option<f64>) {
        self.q_losses.push(q_loss);
        self.actor_losses.extend(actor_loss);
    }

    fn report(&mut self, step: usize, total_steps: usize, alpha: f64) -> SacEvent {
        let mean = |v: &[f64]| {
            if v.is_empty() {
                f64::NAN
            } else {
                v.iter().sum::<f64>() / v.len() as f64
            }
        };
        let event = SacEvent::Progress {
            step,
            total_steps,
            steps_per_s: (step - self.since_step) as f64 / self.since.elapsed().as_secs_f64(),
            q_loss: mean(&self.q_losses),
            actor_loss: mean(&self.actor_losses),
            alpha,
            episode_return: (!self.returns.is_empty()).then(|| mean(&self.returns)),
        };
        *self = Meter::new(step);
        event
    }
}

/// What one episode of a policy gave.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EpisodeStats {
    pub episode_return: f64,
    pub steps: usize,
    /// The share of steps with the torso's top facing up (not on its back).
    pub upright_share: f64,
    pub terminated: bool,
}

/// A trained SAC policy acting deterministically (the mean action): the
/// expert of data collection. Holds only the actor.
#[derive(Debug, Clone)]
pub struct SacPolicy {
    suite: Suite,
    act_dim: usize,
    layers: Vec<(Tensor, Tensor)>,
    steps: usize,
}

#[derive(Serialize, Deserialize)]
struct PolicyMetadata {
    suite: Suite,
    act_dim: usize,
    steps: usize,
}

impl SacPolicy {
    /// The environment steps its training took.
    pub fn steps(&self) -> usize {
        self.steps
    }

    pub fn suite(&self) -> Suite {
        self.suite
    }

    /// The action for observation `obs` in the task of `params`: the
    /// policy's mean.
    pub fn act(&self, obs: &[f64], params: &TaskParams) -> Result<Vec<f64>, ExpertError> {
        let mean = || {
            self.forward(obs, params)?
                .narrow(1, 0, self.act_dim)?
                .tanh()?
                .flatten_all()?
                .to_vec1::<f32>()
        };
        Ok(mean()
            .map_err(candle_error)?
            .into_iter()
            .map(f64::from)
            .collect())
    }

    /// An action drawn from the policy as the learner explored with it:
    /// tanh of the Gaussian with the network's mean and standard deviation.
    pub fn sample(
        &self,
        obs: &[f64],
        params: &TaskParams,
        rng: &mut ChaCha8Rng,
    ) -> Result<Vec<f64>, ExpertError> {
        let out = self
            .forward(obs, params)
            .and_then(|h| h.flatten_all()?.to_vec1::<f32>())
            .map_err(candle_error)?;
        let (mean, raw) = out.split_at(self.act_dim);
        let half_range = 0.5 * (LOG_STD_MAX - LOG_STD_MIN);
        Ok(mean
            .iter()
            .zip(raw)
            .map(|(&m, &r)| {
                let log_std = LOG_STD_MIN + half_range * (f64::from(r).tanh() + 1.0);
                (f64::from(m) + log_std.exp() * rng.sample::<f64, _>(StandardNormal)).tanh()
            })
            .collect())
    }

    /// The network's raw outputs, [1, 2·act_dim]: the means, then the
    /// unsquashed log standard deviations.
    fn forward(&self, obs: &[f64], params: &TaskParams) -> candle_core::Result<Tensor> {
        let input = network_input(obs, &goal_features(params));
        let mut h = Tensor::from_slice(&input, (1, input.len()), &Device::Cpu)?;
        for (i, (w, b)) in self.layers.iter().enumerate() {
            h = h.matmul(w)?.broadcast_add(b)?;
            if i + 1 < self.layers.len() {
                h = h.relu()?;
            }
        }
        Ok(h)
    }

    /// One episode of `task` from reset seed `seed`.
    pub fn rollout(
        &self,
        model: &Arc<RobotModel>,
        suite: Suite,
        task: usize,
        seed: u64,
    ) -> Result<EpisodeStats, ExpertError> {
        let mut env = Env::with_model(model.clone(), suite, task)?;
        let mut obs = env.reset(seed);
        let (mut total, mut steps, mut upright) = (0.0, 0, 0);
        loop {
            let step = env.step(&self.act(&obs, &env.spec().params)?)?;
            total += step.reward;
            steps += 1;
            if suite.info().robot.uprightness(&env.state().qpos) > 0.0 {
                upright += 1;
            }
            if step.terminated || step.truncated {
                return Ok(EpisodeStats {
                    episode_return: total,
                    steps,
                    upright_share: upright as f64 / steps as f64,
                    terminated: step.terminated,
                });
            }
            obs = step.obs;
        }
    }

    pub fn save(&self, path: &Path) -> Result<(), ExpertError> {
        let mut tensors = Vec::new();
        for (i, (w, b)) in self.layers.iter().enumerate() {
            for (kind, t) in [("w", w), ("b", b)] {
                let data = t
                    .flatten_all()
                    .and_then(|t| t.to_vec1::<f32>())
                    .map_err(candle_error)?;
                tensors.push((format!("actor.{i}.{kind}"), t.dims().to_vec(), data));
            }
        }
        let metadata = PolicyMetadata {
            suite: self.suite,
            act_dim: self.act_dim,
            steps: self.steps,
        };
        write_f32_tensors(
            path,
            &tensors,
            HashMap::from([(
                "sac_policy".to_string(),
                serde_json::to_string(&metadata).expect("plain data serialises"),
            )]),
        )
    }

    /// Loads a policy saved by [`SacPolicy::save`] and checks it fits `suite`.
    pub fn load(path: &Path, suite: Suite) -> Result<SacPolicy, ExpertError> {
        let bad = |reason: String| ExpertError::BadCheckpoint {
            path: path.to_path_buf(),
            reason,
        };
        let bytes = std::fs::read(path).map_err(|e| match e.kind() {
            std::io::ErrorKind::NotFound => ExpertError::MissingExpert {
                path: path.to_path_buf(),
                suite: suite.name(),
            },
            _ => bad(e.to_string()),
        })?;
        let (_, header) =
            safetensors::SafeTensors::read_metadata(&bytes).map_err(|e| bad(e.to_string()))?;
        let metadata: PolicyMetadata = header
            .metadata()
            .as_ref()
            .and_then(|m| m.get("sac_policy"))
            .ok_or_else(|| bad("no 'sac_policy' metadata: not a policy file".into()))
            .and_then(|json| {
                serde_json::from_str(json).map_err(|e| bad(format!("metadata: {e}")))
            })?;
        if expert_name(metadata.suite) != expert_name(suite)
            || metadata.act_dim != suite.info().act_dim
        {
            return Err(bad(format!(
                "it is a {} policy, not one for {}",
                metadata.suite, suite
            )));
        }
        let file = safetensors::SafeTensors::deserialize(&bytes).map_err(|e| bad(e.to_string()))?;
        let mut layers = Vec::new();
        let mut expected_inputs = input_dim(suite)?;
        for i in 0..3 {
            let mut pair = Vec::new();
            for kind in ["w", "b"] {
                let name = format!("actor.{i}.{kind}");
                let view = file
                    .tensor(&name)
                    .map_err(|e| bad(format!("{name}: {e}")))?;
                if view.dtype() != safetensors::Dtype::F32 {
                    return Err(bad(format!("{name} is {:?}, expected F32", view.dtype())));
                }
                let data: Vec<f32> = view
                    .data()
                    .chunks_exact(4)
                    .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                    .collect();
                if data.iter().any(|x| !x.is_finite()) {
                    return Err(bad(format!("{name} holds a non-finite value")));
                }
                pair.push(
                    Tensor::from_vec(data, view.shape(), &Device::Cpu).map_err(candle_error)?,
                );
            }
            let (w, b) = (pair.remove(0), pair.remove(0));
            let dims = w.dims().to_vec();
            if dims.len() != 2 || dims[0] != expected_inputs || b.dims() != [dims[1]] {
                return Err(bad(format!(
                    "layer {i} has weights {:?} and bias {:?}, expected [{expected_inputs}, _] and [_]",
                    dims,
                    b.dims()
                )));
            }
            expected_inputs = dims[1];
            layers.push((w, b));
        }
        if expected_inputs != 2 * metadata.act_dim {
            return Err(bad(format!(
                "the last layer has {expected_inputs} outputs, expected {}",
                2 * metadata.act_dim
            )));
        }
        Ok(SacPolicy {
            suite,
            act_dim: metadata.act_dim,
            layers,
            steps: metadata.steps,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// For each suite SAC trains on: a transition stored from one task,
    /// relabelled with another task's goal, earns what the environment pays
    /// in that task, once the upright penalty is added back.
    #[test]
    fn a_relabelled_transition_earns_what_the_environment_pays_for_that_goal() {
        for (suite, other) in [
            (Suite::AntDir, 13),
            (Suite::CheetahDir, 1),
            (Suite::CheetahVel, 17),
        ] {
            let robot = suite.info().robot;
            let model = RobotModel::load(robot).unwrap();
            let config = SacConfig {
                upright_weight: 0.5,
                ..SacConfig::new(suite)
            };
            let mut rng = ChaCha8Rng::seed_from_u64(5);
            let mut buffer = ReplayBuffer::new(10, suite).unwrap();
            let mut worker = Worker::start(&model, suite, &mut rng).unwrap();
            let action: Vec<f32> = (0..suite.info().act_dim)
                .map(|i| (0.37 * i as f32).sin())
                .collect();
            let num_tasks = suite.info().num_tasks;
            let mut twin = Env::with_model(
                model.clone(),
                suite,
                (worker.env.spec().task + other) % num_tasks,
            )
            .unwrap();
            twin.set_state(&worker.env.state()).unwrap();
            worker
                .step(&action, &mut buffer, &model, &config, &mut rng)
                .unwrap();
            let action64: Vec<f64> = action.iter().map(|&a| f64::from(a)).collect();
            let paid = twin.step(&action64).unwrap().reward;
            let velocity = [buffer.velocities[0] as f64, buffer.velocities[1] as f64];
            let penalty = 0.5 * (1.0 - robot.uprightness(&twin.state().qpos));
            let relabelled = buffer.base_rewards[0] as f64
                + goal_reward(&twin.spec().params, velocity)
                + penalty;
            assert!(
                (relabelled - paid).abs() < 1e-4,
                "{suite}: relabelled {relabelled}, paid {paid}"
            );
        }
    }

    #[test]
    fn relabelled_goals_cover_the_suite_and_reach_is_refused() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let GoalSpace::Velocity { low, high } = GoalSpace::of(Suite::CheetahVel).unwrap() else {
            panic!("cheetah-vel's goal is a velocity")
        };
        assert_eq!((low, high), (0.075, 3.0));
        let directions: Vec<f64> = (0..64)
            .map(
                |_| match GoalSpace::of(Suite::CheetahDir).unwrap().draw(&mut rng) {
                    TaskParams::Direction { dir } => dir,
                    other => panic!("{other:?}"),
                },
            )
            .collect();
        assert!(
            directions.iter().all(|d| d.abs() == 1.0)
                && directions.contains(&1.0)
                && directions.contains(&-1.0),
            "{directions:?}"
        );
        let Err(err) = Sac::new(SacConfig::new(Suite::Reach)) else {
            panic!("reach has no SAC expert")
        };
        assert!(
            matches!(err, ExpertError::InvalidSetting { .. })
                && err.to_string().contains("reach's expert is scripted"),
            "{err}"
        );
    }
}
