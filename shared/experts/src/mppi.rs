//! Model-predictive path integral control (MPPI) through the true MuJoCo
//! model: the cheetah's expert. Each step samples noisy action sequences
//! around the current plan, rolls each out from the environment's exact
//! state on a scratch copy of the physics, and moves the plan towards the
//! sequences with the highest return (exponential weights).

use mujoco_rs::prelude::{MjData, MjModel};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use serde::Serialize;
use std::sync::Arc;

use crate::ExpertError;
use pd_sim::CHEETAH_CTRL_COST_WEIGHT as CTRL_COST_WEIGHT;
use pd_sim::SimError;
use pd_sim::{Env, FRAME_SKIP};
use pd_sim::{Robot, TaskParams};

#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct MppiConfig {
    /// Sampled action sequences per step.
    pub samples: usize,
    /// Planning horizon, environment steps.
    pub horizon: usize,
    /// Standard deviation of the action noise.
    pub noise_std: f64,
    /// ρ, the noise's correlation from one planned step to the next (AR(1):
    /// e_t = ρ·e_(t−1) + √(1 − ρ²)·n_t, so every step keeps `noise_std`).
    /// 0 draws white noise, whose best sample makes near-white actions from
    /// step to step; towards 1 the candidates are smooth action sequences.
    pub noise_correlation: f64,
    /// Temperature of the exponential weights, on returns normalised to [0, 1].
    pub temperature: f64,
    /// Weight of the planning-only penalty w·(1 − cos rooty): without it the
    /// cheetah flips onto its back, which meets the reward but makes odd prompts.
    pub upright_weight: f64,
}

impl MppiConfig {
    /// Checks every setting, naming the first one out of range.
    pub fn validate(&self) -> Result<(), ExpertError> {
        let checks = [
            (
                "MPPI samples",
                self.samples >= 1,
                self.samples.to_string(),
                "at least 1",
            ),
            (
                "MPPI horizon",
                self.horizon >= 2,
                self.horizon.to_string(),
                "at least 2",
            ),
            (
                "MPPI noise_std",
                self.noise_std.is_finite() && self.noise_std >= 0.0,
                self.noise_std.to_string(),
                "a finite value ≥ 0",
            ),
            (
                "MPPI noise_correlation",
                (0.0..1.0).contains(&self.noise_correlation),
                self.noise_correlation.to_string(),
                "a correlation in [0, 1)",
            ),
            (
                "MPPI temperature",
                self.temperature.is_finite() && self.temperature > 0.0,
                self.temperature.to_string(),
                "a finite value > 0",
            ),
        ];
        match checks.into_iter().find(|(_, ok, _, _)| !ok) {
            Some((what, _, value, expected)) => Err(ExpertError::InvalidSetting {
                what,
                value,
                expected,
            }),
            None => Ok(()),
        }
    }
}

impl Default for MppiConfig {
    fn default() -> Self {
        MppiConfig {
            samples: 32,
            horizon: 12,
            noise_std: 0.6,
            noise_correlation: 0.0,
            temperature: 0.1,
            upright_weight: 5.0,
        }
    }
}

#[derive(Debug)]
pub struct MppiExpert {
    config: MppiConfig,
    scratch: MjData<Arc<MjModel>>,
    dt: f64,
    act_dim: usize,
    /// The current plan, horizon × act_dim.
    plan: Vec<f64>,
    candidates: Vec<f64>,
    returns: Vec<f64>,
    rng: ChaCha8Rng,
}

impl MppiExpert {
    /// A planner for the cheetah environment `env`, seeded by `seed`.
    pub fn new(env: &Env, config: MppiConfig, seed: u64) -> Result<MppiExpert, ExpertError> {
        if !matches!(
            env.spec().params,
            TaskParams::Direction { .. } | TaskParams::Velocity { .. }
        ) {
            return Err(ExpertError::Sim(SimError::PolicyNotForSuite {
                policy: "mppi",
                suite: env.spec().suite.name(),
                runs_on: "the cheetah suites (cheetah-dir, cheetah-vel)",
            }));
        }
        config.validate()?;
        let act_dim = env.spec().act_dim;
        Ok(MppiExpert {
            scratch: MjData::new(env.mj_model().clone()),
            dt: env.mj_model().opt().timestep * FRAME_SKIP as f64,
            act_dim,
            plan: vec![0.0; config.horizon * act_dim],
            candidates: vec![0.0; config.samples * config.horizon * act_dim],
            returns: vec![0.0; config.samples],
            rng: ChaCha8Rng::seed_from_u64(seed),
            config,
        })
    }

    pub fn config(&self) -> &MppiConfig {
        &self.config
    }

    /// Forgets the plan (at the start of an episode).
    pub fn reset(&mut self) {
        self.plan.fill(0.0);
    }

    /// Plans from `env`'s current state and returns the action to take.
    pub fn act(&mut self, env: &Env) -> Vec<f64> {
        let params = env.spec().params;
        let data = env.mj_data();
        let (h, a) = (self.config.horizon, self.act_dim);
        let noise =
            Normal::new(0.0, self.config.noise_std).expect("noise_std is finite and non-negative");
        let rho = self.config.noise_correlation;
        let fresh = (1.0 - rho * rho).sqrt();
        let mut eps = vec![0.0; a];
        for k in 0..self.config.samples {
            let candidate = &mut self.candidates[k * h * a..(k + 1) * h * a];
            for (t, (c, p)) in candidate.chunks_mut(a).zip(self.plan.chunks(a)).enumerate() {
                for ((c, p), e) in c.iter_mut().zip(p).zip(eps.iter_mut()) {
                    // The first candidate is the plan itself, so a good plan is never lost.
                    *e = match (k, t) {
                        (0, _) => 0.0,
                        (_, 0) => noise.sample(&mut self.rng),
                        _ => rho * *e + fresh * noise.sample(&mut self.rng),
                    };
                    *c = (p + *e).clamp(-1.0, 1.0);
                }
            }
            self.scratch.qpos_mut().copy_from_slice(data.qpos());
            self.scratch.qvel_mut().copy_from_slice(data.qvel());
            self.scratch
                .qacc_warmstart_mut()
                .copy_from_slice(data.qacc_warmstart());
            let mut total = 0.0;
            for action in candidate.chunks(a) {
                let x_before = self.scratch.qpos()[0];
                self.scratch.ctrl_mut().copy_from_slice(action);
                for _ in 0..FRAME_SKIP {
                    self.scratch.step();
                }
                let forward_vel = (self.scratch.qpos()[0] - x_before) / self.dt;
                let ctrl_cost = CTRL_COST_WEIGHT * action.iter().map(|u| u * u).sum::<f64>();
                let task_reward = match params {
                    TaskParams::Direction { dir } => dir * forward_vel - ctrl_cost,
                    TaskParams::Velocity { goal_vel } => {
                        -(forward_vel - goal_vel).abs() - ctrl_cost
                    }
                    _ => unreachable!("MppiExpert::new accepts cheetah tasks only"),
                };
                total += task_reward
                    - self.config.upright_weight
                        * (1.0 - Robot::Cheetah.uprightness(self.scratch.qpos()));
            }
            self.returns[k] = total;
        }
        let best = self
            .returns
            .iter()
            .copied()
            .fold(f64::NEG_INFINITY, f64::max);
        let worst = self.returns.iter().copied().fold(f64::INFINITY, f64::min);
        let span = (best - worst).max(1e-9);
        let weights: Vec<f64> = self
            .returns
            .iter()
            .map(|r| ((r - best) / span / self.config.temperature).exp())
            .collect();
        let total_weight: f64 = weights.iter().sum();
        self.plan.fill(0.0);
        for (k, w) in weights.iter().enumerate() {
            for (p, c) in self
                .plan
                .iter_mut()
                .zip(&self.candidates[k * h * a..(k + 1) * h * a])
            {
                *p += w / total_weight * c;
            }
        }
        let action = self.plan[..a].to_vec();
        // Shift the plan one step for the next call; repeat its last action.
        self.plan.copy_within(a.., 0);
        let last = self.plan[(h - 2) * a..(h - 1) * a].to_vec();
        self.plan[(h - 1) * a..].copy_from_slice(&last);
        action
    }
}
