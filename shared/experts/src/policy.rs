//! The data-collection policies of the three dataset qualities: `expert`
//! (the trained SAC policy for the cheetah and the ant, or MPPI for the
//! cheetah on request; the scripted expert for reach), `medium` (at each
//! step, with a probability set per suite and adjusted per task by
//! collection, a uniform action instead of the expert's) and `random`
//! (uniform actions), plus `replay`, the pre-training data: a learner's
//! history from its first to its last policy (see [`ReplayHistory`]).
//! Gaussian noise on the expert's
//! actions was tried for medium and rejected: its effect depends on the task
//! (cheetah-vel kept 76 % of the way from random to expert at goal 0.225 but
//! 43 % at goal 2.025), while the mixture lands near the middle on most tasks.

use std::fmt;
use std::path::{Path, PathBuf};
use std::str::FromStr;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::ExpertError;
use crate::mppi::{MppiConfig, MppiExpert};
use crate::sac::{SacPolicy, expert_name};
use pd_sim::Env;
use pd_sim::reach_expert_action;
use pd_sim::{Suite, TaskParams};

/// Dataset quality, i.e. which behaviour policy made the data.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Quality {
    Expert,
    Medium,
    Random,
    Replay,
}

impl Quality {
    /// The three qualities of prompts and few-shot data (the paper's Table 2).
    pub const ALL: [Quality; 3] = [Quality::Expert, Quality::Medium, Quality::Random];

    pub fn name(self) -> &'static str {
        match self {
            Quality::Expert => "expert",
            Quality::Medium => "medium",
            Quality::Random => "random",
            Quality::Replay => "replay",
        }
    }
}

impl fmt::Display for Quality {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Quality {
    type Err = ExpertError;

    fn from_str(name: &str) -> Result<Self, ExpertError> {
        Quality::ALL
            .into_iter()
            .chain([Quality::Replay])
            .find(|q| q.name() == name)
            .ok_or_else(|| ExpertError::UnknownQuality {
                name: name.to_string(),
            })
    }
}

/// The share of steps on which the `medium` policy acts uniformly at random,
/// set per suite so that medium lands 30–70 % of the way from random to
/// expert on most tasks (collection bisects it for the others, see
/// `pd_data::collect`): a random step costs the running cheetah its
/// momentum, while the reach expert undoes one within a few steps.
pub fn medium_random_share(suite: Suite) -> f64 {
    match suite {
        Suite::CheetahDir => 0.3,
        Suite::CheetahVel => 0.5,
        // At 0.5 the ant's medium made only 23 % of the way from random to
        // expert; at 0.3, 40 % (docs/datasets.md, "Where they stand").
        Suite::AntDir | Suite::AntDirOod => 0.3,
        Suite::Reach => 0.9,
    }
}

/// The MPPI settings of the cheetah expert: direction tasks reward speed and
/// plan greedily with wide noise; velocity tasks track a target and do better
/// with gentler noise and softer weights.
pub fn mppi_config(suite: Suite) -> MppiConfig {
    match suite {
        Suite::CheetahDir => MppiConfig {
            noise_std: 0.8,
            temperature: 0.01,
            ..MppiConfig::default()
        },
        _ => MppiConfig {
            noise_std: 0.4,
            temperature: 0.05,
            ..MppiConfig::default()
        },
    }
}

/// The file of the trained expert of `suite`, if its expert is a learned
/// one: `data/experts/<expert>.safetensors` in the repository, or in the
/// folder `PD_EXPERTS_DIR` names, with `<expert>` from [`expert_name`].
pub fn expert_policy_path(suite: Suite) -> PathBuf {
    experts_dir().join(format!("{}.safetensors", expert_name(suite)))
}

/// The policy snapshots of the expert's training, which the `replay`
/// datasets roll out: `<expert>-history/` beside [`expert_policy_path`].
pub fn expert_history_path(suite: Suite) -> PathBuf {
    experts_dir().join(format!("{}-history", expert_name(suite)))
}

fn experts_dir() -> PathBuf {
    match std::env::var_os("PD_EXPERTS_DIR") {
        Some(dir) => PathBuf::from(dir),
        None => Path::new(env!("CARGO_MANIFEST_DIR")).join("../../data/experts"),
    }
}

/// The expert behind a cheetah suite's data: the suite's trained SAC policy
/// ([`expert_policy_path`]; the committed data's), or MPPI planning through
/// the true model.
#[derive(Debug, Clone, PartialEq)]
pub enum CheetahExpert {
    Mppi(MppiConfig),
    Sac,
}

enum Expert {
    Mppi(Box<MppiExpert>),
    Sac(Box<SacPolicy>),
    /// A snapshot of the SAC learner, acting as it explored: actions drawn
    /// from its Gaussian, not its mean.
    Snapshot(Box<SacPolicy>),
    Reach {
        goal: [f64; 3],
    },
}

/// A behaviour policy of one quality on one environment.
pub struct BehaviourPolicy {
    quality: Quality,
    random_share: f64,
    expert: Option<Expert>,
    act_dim: usize,
    rng: ChaCha8Rng,
}

impl BehaviourPolicy {
    /// The policy of `quality` for `env`, drawing its randomness from `seed`;
    /// the expert is the committed data's: SAC for the cheetah and the ant,
    /// scripted for reach.
    pub fn new(env: &Env, quality: Quality, seed: u64) -> Result<BehaviourPolicy, ExpertError> {
        BehaviourPolicy::with_cheetah_expert(env, quality, seed, &CheetahExpert::Sac)
    }

    /// As [`BehaviourPolicy::new`], a cheetah suite's expert being `cheetah`
    /// (the other robots' experts ignore it).
    pub fn with_cheetah_expert(
        env: &Env,
        quality: Quality,
        seed: u64,
        cheetah: &CheetahExpert,
    ) -> Result<BehaviourPolicy, ExpertError> {
        let spec = env.spec();
        let expert = match (quality, spec.params, cheetah) {
            (Quality::Replay, _, _) => {
                return Err(ExpertError::InvalidSetting {
                    what: "quality",
                    value: "replay".into(),
                    expected: "a stage of a ReplayHistory (ReplayHistory::policy)",
                });
            }
            (Quality::Random, _, _) => None,
            (_, TaskParams::Goal { goal, .. }, _) => Some(Expert::Reach { goal }),
            (
                _,
                TaskParams::Direction { .. } | TaskParams::Velocity { .. },
                CheetahExpert::Mppi(mppi),
            ) => Some(Expert::Mppi(Box::new(MppiExpert::new(
                env,
                mppi.clone(),
                seed ^ 0x6d70_7069,
            )?))),
            (_, TaskParams::Direction { .. } | TaskParams::Velocity { .. }, CheetahExpert::Sac)
            | (_, TaskParams::Angle { .. }, _) => Some(Expert::Sac(Box::new(SacPolicy::load(
                &expert_policy_path(spec.suite),
                spec.suite,
            )?))),
        };
        let random_share = match quality {
            Quality::Expert => 0.0,
            Quality::Medium => medium_random_share(spec.suite),
            Quality::Random | Quality::Replay => 1.0,
        };
        Ok(BehaviourPolicy {
            quality,
            random_share,
            expert,
            act_dim: spec.act_dim,
            rng: ChaCha8Rng::seed_from_u64(seed),
        })
    }

    pub fn quality(&self) -> Quality {
        self.quality
    }

    /// Sets the share of steps on which it acts uniformly at random instead
    /// of as the expert (what places a task's `medium` between random and
    /// expert; clamped to [0, 1]).
    pub fn set_random_share(&mut self, share: f64) {
        self.random_share = share.clamp(0.0, 1.0);
    }

    /// The expert behind the actions ("uniform-random" when there is none).
    pub fn name(&self) -> &'static str {
        match &self.expert {
            None => "uniform-random",
            Some(Expert::Mppi(_)) => "mppi",
            Some(Expert::Sac(_)) => "sac",
            Some(Expert::Snapshot(_)) => "sac-history",
            Some(Expert::Reach { .. }) => "reach-scripted",
        }
    }

    /// What made the actions, for the dataset's metadata.
    pub fn settings(&self) -> serde_json::Value {
        let expert = match &self.expert {
            None => serde_json::json!(null),
            Some(Expert::Mppi(mppi)) => serde_json::json!({ "mppi": mppi.config() }),
            Some(Expert::Sac(sac)) => {
                serde_json::json!({ "sac": { "training_steps": sac.steps(), "action": "the mean of the policy" } })
            }
            Some(Expert::Snapshot(sac)) => {
                serde_json::json!({ "sac": { "training_steps": sac.steps(), "action": "drawn from the policy" } })
            }
            Some(Expert::Reach { .. }) => {
                serde_json::json!("scripted reach expert: 5·(goal − hand), gripper 0")
            }
        };
        serde_json::json!({ "expert": expert, "random_action_share": self.random_share })
    }

    /// Starts an episode (the planner forgets its plan).
    pub fn reset(&mut self) {
        if let Some(Expert::Mppi(mppi)) = &mut self.expert {
            mppi.reset();
        }
    }

    /// The action for `env`'s current state; `obs` is its latest observation.
    pub fn act(&mut self, env: &Env, obs: &[f64]) -> Result<Vec<f64>, ExpertError> {
        // The planner runs on every step, so its plan stays warm through the
        // random steps of the medium policy.
        let expert = match &mut self.expert {
            None => None,
            Some(Expert::Mppi(mppi)) => Some(mppi.act(env)),
            Some(Expert::Sac(sac)) => Some(sac.act(obs, &env.spec().params)?),
            Some(Expert::Snapshot(sac)) => {
                Some(sac.sample(obs, &env.spec().params, &mut self.rng)?)
            }
            Some(Expert::Reach { goal }) => {
                Some(reach_expert_action([obs[0], obs[1], obs[2]], *goal).to_vec())
            }
        };
        let random_step = self.rng.random_bool(self.random_share);
        Ok(match expert {
            Some(action) if !random_step => action,
            _ => (0..self.act_dim)
                .map(|_| self.rng.random_range(-1.0..1.0))
                .collect(),
        })
    }
}

/// One stage of a learner's history: how the `replay` data's episodes of
/// that stage act.
#[derive(Debug, Clone, PartialEq)]
pub enum ReplayStage {
    /// SAC's first steps: uniform random actions, before learning starts.
    Warmup,
    /// The SAC policy as it was after `step` steps, drawing its actions.
    Snapshot { step: usize, path: PathBuf },
    /// Reach's scripted expert with this share of uniform random steps
    /// (reach has no learner: the paper keeps Meta-World's scripted policy).
    Scripted { random_share: f64 },
}

/// The `replay` quality's behaviour: the closest affordable stand-in for
/// the paper's "full replay buffer" of each task. The goal-conditioned SAC
/// learns every task of a suite at once; its policy snapshots, from the
/// random warm-up to the last, each rolled out on each task with the
/// learner's own exploration, give every task data from near-random to
/// expert. Episode `e` of `E` rolls out stage round(e·(S−1)/(E−1)) of the
/// `S` stages, so the first and last stages are always in.
#[derive(Debug, Clone)]
pub struct ReplayHistory {
    pub suite: Suite,
    pub stages: Vec<ReplayStage>,
}

/// Stages of reach's scripted history: from all steps random to none.
const REACH_REPLAY_STAGES: usize = 11;

impl ReplayHistory {
    /// The history of `suite`'s expert: the installed snapshots
    /// ([`expert_history_path`]) after the warm-up, or reach's scripted
    /// stages.
    pub fn load(suite: Suite) -> Result<ReplayHistory, ExpertError> {
        ReplayHistory::from_folder(suite, &expert_history_path(suite))
    }

    /// As [`ReplayHistory::load`], the snapshots read from `folder`.
    pub fn from_folder(suite: Suite, folder: &Path) -> Result<ReplayHistory, ExpertError> {
        let stages = if suite == Suite::Reach {
            (0..REACH_REPLAY_STAGES)
                .map(|i| ReplayStage::Scripted {
                    random_share: 1.0 - i as f64 / (REACH_REPLAY_STAGES - 1) as f64,
                })
                .collect()
        } else {
            let found = crate::sac::snapshots(folder)?;
            for (_, path) in &found {
                SacPolicy::load(path, suite)?;
            }
            std::iter::once(ReplayStage::Warmup)
                .chain(
                    found
                        .into_iter()
                        .map(|(step, path)| ReplayStage::Snapshot { step, path }),
                )
                .collect()
        };
        Ok(ReplayHistory { suite, stages })
    }

    /// The stage episode `episode` of `episodes` rolls out.
    pub fn stage_of(&self, episode: usize, episodes: usize) -> usize {
        let last = self.stages.len() - 1;
        if episodes <= 1 {
            return last;
        }
        (episode * last * 2 + (episodes - 1)) / (2 * (episodes - 1))
    }

    /// The behaviour of `stage` on `env`, its randomness from `seed`.
    pub fn policy(
        &self,
        env: &Env,
        stage: usize,
        seed: u64,
    ) -> Result<BehaviourPolicy, ExpertError> {
        let spec = env.spec();
        let (expert, random_share) = match &self.stages[stage] {
            ReplayStage::Warmup => (None, 1.0),
            ReplayStage::Snapshot { path, .. } => (
                Some(Expert::Snapshot(Box::new(SacPolicy::load(
                    path, spec.suite,
                )?))),
                0.0,
            ),
            ReplayStage::Scripted { random_share } => match spec.params {
                TaskParams::Goal { goal, .. } => (Some(Expert::Reach { goal }), *random_share),
                _ => {
                    return Err(ExpertError::InvalidSetting {
                        what: "replay stage",
                        value: "scripted".into(),
                        expected: "a snapshot or the warm-up outside reach",
                    });
                }
            },
        };
        Ok(BehaviourPolicy {
            quality: Quality::Replay,
            random_share,
            expert,
            act_dim: spec.act_dim,
            rng: ChaCha8Rng::seed_from_u64(seed),
        })
    }

    /// The whole history, for a replay file's metadata: what each stage is
    /// and which episodes roll it out.
    pub fn settings(&self, episodes: usize) -> serde_json::Value {
        let stages: Vec<serde_json::Value> = self
            .stages
            .iter()
            .map(|stage| match stage {
                ReplayStage::Warmup => serde_json::json!({ "warmup": "uniform random actions, as SAC's first steps" }),
                ReplayStage::Snapshot { step, .. } => serde_json::json!({ "sac_snapshot": { "training_steps": step, "action": "drawn from the policy" } }),
                ReplayStage::Scripted { random_share } => serde_json::json!({ "scripted": { "random_action_share": random_share } }),
            })
            .collect();
        let schedule: Vec<usize> = (0..episodes).map(|e| self.stage_of(e, episodes)).collect();
        serde_json::json!({ "expert": { "history": stages }, "episode_stage": schedule })
    }
}
