//! SAC's replay buffer, whose transitions get a fresh goal each time they
//! are sampled ([`GoalSpace`]).

use candle_core::{Device, Tensor};
use pd_sim::{Suite, TaskParams};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::ExpertError;

use super::networks::{goal_features, input_dim};

/// The goals SAC trains on. Every goal of these suites reads only the
/// torso's planar velocity v, through [`goal_reward`], and the dynamics do
/// not depend on it: a transition is stored with the rest of its reward and
/// v, and each time it is sampled gets a fresh goal with that goal's reward,
/// so every step teaches the critic about every goal.
#[derive(Debug, Clone, Copy)]
pub(super) enum GoalSpace {
    /// ant-dir: a heading θ, uniform on the circle.
    Angle,
    /// cheetah-dir: forward (+1) or backward (−1), equally often.
    Direction,
    /// cheetah-vel: a target velocity, uniform over the suite's range.
    Velocity { low: f64, high: f64 },
}

impl GoalSpace {
    pub(super) fn of(suite: Suite) -> Result<GoalSpace, ExpertError> {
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

    pub(super) fn draw(self, rng: &mut ChaCha8Rng) -> TaskParams {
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
pub(super) fn goal_reward(params: &TaskParams, velocity: [f64; 2]) -> f64 {
    match *params {
        TaskParams::Angle { theta } => velocity[0] * theta.cos() + velocity[1] * theta.sin(),
        TaskParams::Direction { dir } => dir * velocity[0],
        TaskParams::Velocity { goal_vel } => -(velocity[0] - goal_vel).abs(),
        TaskParams::Goal { .. } => unreachable!("GoalSpace::of refuses goal-position suites"),
    }
}

/// Transitions without their goal, oldest overwritten first once full; a
/// sampled transition gets a goal drawn from [`GoalSpace`] (any early
/// stumble in some direction already pays for that direction).
pub(super) struct ReplayBuffer {
    capacity: usize,
    pub(super) obs_dim: usize,
    pub(super) act_dim: usize,
    goals: GoalSpace,
    pub(super) goal_dim: usize,
    pub(super) len: usize,
    pub(super) next_slot: usize,
    pub(super) observations: Vec<f32>,
    pub(super) actions: Vec<f32>,
    pub(super) base_rewards: Vec<f32>,
    pub(super) velocities: Vec<f32>,
    pub(super) next_observations: Vec<f32>,
    pub(super) terminals: Vec<f32>,
}

/// One transition as the buffer keeps it.
pub(super) struct Transition<'a> {
    pub(super) obs: &'a [f32],
    pub(super) action: &'a [f32],
    pub(super) base_reward: f32,
    pub(super) velocity: [f32; 2],
    pub(super) next_obs: &'a [f32],
    pub(super) terminal: bool,
}

pub(super) struct Batch {
    pub(super) inputs: Tensor,
    pub(super) actions: Tensor,
    pub(super) rewards: Tensor,
    pub(super) next_inputs: Tensor,
    pub(super) terminals: Tensor,
}

impl ReplayBuffer {
    pub(super) fn new(capacity: usize, suite: Suite) -> Result<ReplayBuffer, ExpertError> {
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

    pub(super) fn push(&mut self, t: &Transition) {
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
    pub(super) fn sample(&self, n: usize, rng: &mut ChaCha8Rng) -> candle_core::Result<Batch> {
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
