//! Throughput of the environments: one environment, a batch across the
//! cores, and the bare MuJoCo calls that the same work needs, measured in
//! one run so their ratios mean something on a shared, noisy machine.

use std::time::Instant;

use mujoco_rs::prelude::MjData;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::batch::BatchEnv;
use crate::env::{Env, FRAME_SKIP};
use crate::suite::{Robot, Suite};
use crate::SimError;

#[derive(Debug, Clone, Serialize)]
pub struct BenchConfig {
    /// Environment steps per timed repetition (per environment for the batch).
    pub steps: usize,
    /// Repetitions; the median is reported.
    pub repeats: usize,
    /// Environments in the batched measurement.
    pub batch: usize,
}

impl Default for BenchConfig {
    fn default() -> Self {
        BenchConfig { steps: 200, repeats: 5, batch: 8 }
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct SuiteBench {
    pub suite: Suite,
    /// What the bare loop calls per environment step.
    pub bare_calls: String,
    /// Median microseconds per environment step.
    pub bare_us: f64,
    pub single_us: f64,
    /// Median microseconds per environment step, batch throughput.
    pub batched_us: f64,
    pub batch: usize,
    pub threads: usize,
    /// single_us / bare_us: the cost of our step over the bare physics.
    pub overhead_ratio: f64,
    /// single_us / batched_us: how much faster the batch steps.
    pub batch_speedup: f64,
}

pub fn bench_suite(suite: Suite, config: &BenchConfig) -> Result<SuiteBench, SimError> {
    let info = suite.info();
    let actions = random_actions(config.steps, info.act_dim, 7);
    let task = suite.test_tasks()[0];

    let model = crate::RobotModel::load(info.robot)?;
    let mut env = Env::with_model(model.clone(), suite, task)?;
    let mut bare_times = Vec::new();
    let mut single_times = Vec::new();
    let mut obs = vec![0.0; info.obs_dim];
    for rep in 0..config.repeats {
        env.reset(rep as u64);
        let start_state = env.state();

        // The bare loop: the same start state and actions, straight MuJoCo.
        let mut data = MjData::new(model.mj.clone());
        data.qpos_mut().copy_from_slice(&start_state.qpos);
        data.qvel_mut().copy_from_slice(&start_state.qvel);
        data.mocap_pos_mut().copy_from_slice(&start_state.mocap_pos);
        data.forward();
        let t = Instant::now();
        for action in actions.chunks(info.act_dim) {
            match info.robot {
                Robot::Sawyer => data.ctrl_mut().copy_from_slice(&[action[3], -action[3]]),
                _ => data.ctrl_mut().copy_from_slice(action),
            }
            for _ in 0..FRAME_SKIP {
                data.step();
            }
            match info.robot {
                Robot::Sawyer => data.forward(),
                _ => data.rne_post_constraint(),
            }
        }
        bare_times.push(t.elapsed().as_secs_f64() / config.steps as f64);

        let t = Instant::now();
        for action in actions.chunks(info.act_dim) {
            if env.is_done() {
                env.reset(rep as u64);
            }
            env.step_into(action, &mut obs)?;
        }
        single_times.push(t.elapsed().as_secs_f64() / config.steps as f64);
    }

    let tasks: Vec<usize> = (0..config.batch).map(|i| suite.test_tasks()[i % info.test.len()]).collect();
    let mut batch = BatchEnv::new(suite, &tasks)?;
    let batch_actions: Vec<Vec<f64>> = (0..config.steps).map(|s| random_actions(config.batch, info.act_dim, 1000 + s as u64)).collect();
    let mut batch_obs = vec![0.0; config.batch * info.obs_dim];
    let seeds: Vec<u64> = (0..config.batch as u64).collect();
    let mut batched_times = Vec::new();
    for _ in 0..config.repeats {
        batch.reset(&seeds, &mut batch_obs)?;
        let t = Instant::now();
        for step_actions in &batch_actions {
            let outcomes = batch.step(step_actions, &mut batch_obs)?;
            if outcomes.iter().any(|o| o.terminated || o.truncated) {
                batch.reset(&seeds, &mut batch_obs)?;
            }
        }
        batched_times.push(t.elapsed().as_secs_f64() / (config.steps * config.batch) as f64);
    }

    let bare_us = median(bare_times) * 1e6;
    let single_us = median(single_times) * 1e6;
    let batched_us = median(batched_times) * 1e6;
    let bare_calls = match info.robot {
        Robot::Sawyer => format!("{FRAME_SKIP}× mj_step + mj_forward"),
        _ => format!("{FRAME_SKIP}× mj_step + mj_rnePostConstraint"),
    };
    Ok(SuiteBench {
        suite,
        bare_calls,
        bare_us,
        single_us,
        batched_us,
        batch: config.batch,
        threads: batch.threads(),
        overhead_ratio: single_us / bare_us,
        batch_speedup: single_us / batched_us,
    })
}

fn random_actions(count: usize, act_dim: usize, seed: u64) -> Vec<f64> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..count * act_dim).map(|_| rng.random_range(-1.0..1.0)).collect()
}

fn median(mut values: Vec<f64>) -> f64 {
    values.sort_by(f64::total_cmp);
    values[values.len() / 2]
}
