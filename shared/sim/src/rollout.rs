//! Whole episodes on every test task of a suite, batched: what the demo runs
//! before the learned policies exist.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::SimError;
use crate::batch::BatchEnv;
use crate::expert::reach_expert_action;
use crate::suite::Suite;
use crate::task::TaskParams;

/// A policy that needs no training.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ScriptedPolicy {
    /// Uniform actions in [−1, 1], drawn from the given seed.
    Random { seed: u64 },
    /// The scripted reach expert (reach only).
    ReachExpert,
}

impl ScriptedPolicy {
    /// The reach expert for reach, uniform random actions elsewhere.
    pub fn default_for(suite: Suite, seed: u64) -> ScriptedPolicy {
        if suite == Suite::Reach {
            ScriptedPolicy::ReachExpert
        } else {
            ScriptedPolicy::Random { seed }
        }
    }

    pub fn name(&self) -> &'static str {
        match self {
            ScriptedPolicy::Random { .. } => "random",
            ScriptedPolicy::ReachExpert => "reach-expert",
        }
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct EpisodeResult {
    pub task: usize,
    pub episode_return: f64,
    pub steps: usize,
    /// Reach only: whether the gripper came within the target radius.
    pub success: Option<bool>,
    /// Reach only: the first step at which it did.
    pub first_success_step: Option<usize>,
}

/// One episode on each of `tasks`, all stepped as one batch from seed `seed`.
pub fn run_episodes(
    suite: Suite,
    tasks: &[usize],
    policy: ScriptedPolicy,
    seed: u64,
) -> Result<Vec<EpisodeResult>, SimError> {
    let info = suite.info();
    if policy == ScriptedPolicy::ReachExpert && suite != Suite::Reach {
        return Err(SimError::PolicyNotForSuite {
            policy: policy.name(),
            suite: suite.name(),
            runs_on: "reach",
        });
    }
    let mut batch = BatchEnv::new(suite, tasks)?;
    let params: Vec<TaskParams> = tasks
        .iter()
        .map(|&t| suite.task(t))
        .collect::<Result<_, _>>()?;
    let seeds: Vec<u64> = (0..tasks.len() as u64)
        .map(|i| seed.wrapping_mul(1_000_003).wrapping_add(i))
        .collect();
    let mut obs = vec![0.0; tasks.len() * info.obs_dim];
    batch.reset(&seeds, &mut obs)?;
    let mut rng = ChaCha8Rng::seed_from_u64(match policy {
        ScriptedPolicy::Random { seed } => seed,
        ScriptedPolicy::ReachExpert => 0,
    });
    let mut results: Vec<EpisodeResult> = tasks
        .iter()
        .map(|&task| EpisodeResult {
            task,
            episode_return: 0.0,
            steps: 0,
            success: None,
            first_success_step: None,
        })
        .collect();
    let mut active: Vec<bool> = vec![true; tasks.len()];
    let mut actions = vec![0.0; tasks.len() * info.act_dim];
    while active.iter().any(|&a| a) {
        for (i, action) in actions.chunks_mut(info.act_dim).enumerate() {
            match (policy, params[i]) {
                (ScriptedPolicy::ReachExpert, TaskParams::Goal { goal, .. }) => {
                    let hand = [
                        obs[i * info.obs_dim],
                        obs[i * info.obs_dim + 1],
                        obs[i * info.obs_dim + 2],
                    ];
                    action.copy_from_slice(&reach_expert_action(hand, goal));
                }
                _ => action
                    .iter_mut()
                    .for_each(|a| *a = rng.random_range(-1.0..1.0)),
            }
        }
        // Environments that finished early keep stepping from a fresh reset;
        // their results are already final.
        for i in (0..tasks.len()).filter(|&i| !active[i]) {
            batch.with_env(i, |env| {
                if env.is_done() {
                    env.reset(seeds[i]);
                }
            });
        }
        let outcomes = batch.step(&actions, &mut obs)?;
        for (i, outcome) in outcomes.iter().enumerate() {
            if !active[i] {
                continue;
            }
            let result = &mut results[i];
            result.episode_return += outcome.reward;
            result.steps += 1;
            if let crate::RewardTerms::Reach { success, .. } = outcome.terms {
                result.success = Some(result.success.unwrap_or(false) || success);
                if success && result.first_success_step.is_none() {
                    result.first_success_step = Some(result.steps);
                }
            }
            if outcome.terminated || outcome.truncated {
                active[i] = false;
            }
        }
    }
    Ok(results)
}
