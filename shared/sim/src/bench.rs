//! Throughput of the environments: one environment beside the bare MuJoCo
//! calls that the same work needs, and a batch across the cores beside the
//! same batch on one thread. The machine is shared and noisy in bursts, so
//! each pair is measured back to back on the same start state and actions,
//! many times, and the medians of the per-pair ratios are reported.

use std::time::Instant;

use mujoco_rs::prelude::MjData;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::SimError;
use crate::assets::RobotModel;
use crate::batch::BatchEnv;
use crate::env::Env;
use crate::physics::FRAME_SKIP;
use crate::robot::Robot;
use crate::suite::Suite;

#[derive(Debug, Clone, Serialize)]
pub struct BenchConfig {
    /// Environment steps per timed run (fewer if an episode ends first).
    pub steps: usize,
    /// Pairs of runs; medians are reported.
    pub repeats: usize,
    /// Environments in the batched measurement.
    pub batch: usize,
}

impl Default for BenchConfig {
    fn default() -> Self {
        BenchConfig {
            steps: 50,
            repeats: 21,
            batch: 8,
        }
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct SuiteBench {
    pub suite: Suite,
    /// What the bare loop calls per environment step.
    pub bare_calls: String,
    /// Median µs per environment step.
    pub bare_us: f64,
    pub single_us: f64,
    /// Median µs per environment step of the batch on one thread and on all.
    pub batch_one_thread_us: f64,
    pub batched_us: f64,
    pub batch: usize,
    pub threads: usize,
    /// Median over pairs of single / bare: the cost of our step over the bare physics.
    pub overhead_ratio: f64,
    /// Median over pairs of one-thread / all-threads time: the batch's speed-up.
    pub batch_speedup: f64,
}

pub fn bench_suite(suite: Suite, config: &BenchConfig) -> Result<SuiteBench, SimError> {
    let info = suite.info();
    let test = suite.test_tasks();
    let model = RobotModel::load(info.robot)?;
    let mut env = Env::with_model(model.clone(), suite, test[0])?;
    let mut data = MjData::new(model.mj.clone());
    let mut obs = vec![0.0; info.obs_dim];

    let tasks: Vec<usize> = (0..config.batch).map(|i| test[i % test.len()]).collect();
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    let mut batched = BatchEnv::with_threads(suite, &tasks, threads)?;
    let mut one_thread = BatchEnv::with_threads(suite, &tasks, 1)?;
    let mut batch_obs = vec![0.0; config.batch * info.obs_dim];

    let (mut bare, mut single, mut overhead) = (Vec::new(), Vec::new(), Vec::new());
    let (mut on_one, mut on_all, mut speedup) = (Vec::new(), Vec::new(), Vec::new());
    // The first pair warms caches and the allocator and is not counted.
    for rep in 0..=config.repeats {
        let actions = random_actions(config.steps, info.act_dim, rep as u64);
        env.reset(rep as u64);
        let start = env.state();
        let t = Instant::now();
        let mut taken = 0;
        for action in actions.chunks(info.act_dim) {
            taken += 1;
            let outcome = env.step_into(action, &mut obs)?;
            if outcome.terminated || outcome.truncated {
                break;
            }
        }
        let single_s = t.elapsed().as_secs_f64() / taken as f64;

        // The bare loop: the same start state and actions, straight MuJoCo.
        data.reset();
        data.qpos_mut().copy_from_slice(&start.qpos);
        data.qvel_mut().copy_from_slice(&start.qvel);
        data.mocap_pos_mut().copy_from_slice(&start.mocap_pos);
        data.forward();
        let t = Instant::now();
        for action in actions.chunks(info.act_dim).take(taken) {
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
        let bare_s = t.elapsed().as_secs_f64() / taken as f64;

        let seeds: Vec<u64> = (0..config.batch as u64)
            .map(|i| rep as u64 * 1000 + i)
            .collect();
        let batch_actions =
            random_actions(config.steps * config.batch, info.act_dim, 1000 + rep as u64);
        let mut time_batch = |batch: &mut BatchEnv| -> Result<f64, SimError> {
            batch.reset(&seeds, &mut batch_obs)?;
            let t = Instant::now();
            let mut taken = 0;
            for step_actions in batch_actions.chunks(config.batch * info.act_dim) {
                taken += 1;
                let outcomes = batch.step(step_actions, &mut batch_obs)?;
                if outcomes.iter().any(|o| o.terminated || o.truncated) {
                    break;
                }
            }
            Ok(t.elapsed().as_secs_f64() / (taken * config.batch) as f64)
        };
        let all_s = time_batch(&mut batched)?;
        let one_s = time_batch(&mut one_thread)?;

        if rep > 0 {
            bare.push(bare_s);
            single.push(single_s);
            overhead.push(single_s / bare_s);
            on_one.push(one_s);
            on_all.push(all_s);
            speedup.push(one_s / all_s);
        }
    }

    let bare_calls = match info.robot {
        Robot::Sawyer => format!("{FRAME_SKIP}× mj_step + mj_forward"),
        _ => format!("{FRAME_SKIP}× mj_step + mj_rnePostConstraint"),
    };
    Ok(SuiteBench {
        suite,
        bare_calls,
        bare_us: median(bare) * 1e6,
        single_us: median(single) * 1e6,
        batch_one_thread_us: median(on_one) * 1e6,
        batched_us: median(on_all) * 1e6,
        batch: config.batch,
        threads: batched.threads(),
        overhead_ratio: median(overhead),
        batch_speedup: median(speedup),
    })
}

fn random_actions(count: usize, act_dim: usize, seed: u64) -> Vec<f64> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..count * act_dim)
        .map(|_| rng.random_range(-1.0..1.0))
        .collect()
}

fn median(mut values: Vec<f64>) -> f64 {
    values.sort_by(f64::total_cmp);
    values[values.len() / 2]
}
