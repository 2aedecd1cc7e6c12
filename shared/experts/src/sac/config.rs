//! SAC's settings: the defaults are CleanRL's for MuJoCo.

use pd_sim::{Robot, Suite};
use serde::{Deserialize, Serialize};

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

/// The name of the goal-conditioned expert that serves `suite`: suites on
/// one robot whose goals read alike share one (ant-dir and ant-dir-ood:
/// "ant"); the cheetah's direction and velocity goals do not.
pub fn expert_name(suite: Suite) -> &'static str {
    match suite {
        Suite::AntDir | Suite::AntDirOod => "ant",
        other => other.name(),
    }
}
