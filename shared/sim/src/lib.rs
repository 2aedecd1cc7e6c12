//! MuJoCo environments of the Prompt Diffuser benchmark suites.
//!
//! * [`Suite`] lists the suites (cheetah-dir, cheetah-vel, ant-dir,
//!   ant-dir-ood, reach) with their dimensions, tasks and train/test splits.
//! * [`Env`] is one environment with a Gymnasium-shaped API; [`BatchEnv`]
//!   steps many across the machine's cores.
//! * [`reach_expert_action`] is the scripted reach expert.
//!
//! The model files come from the pinned PyPI wheels via `scripts/setup.sh`.

mod ant;
mod assets;
pub mod atomic;
mod batch;
mod bench;
mod cheetah;
mod env;
mod error;
mod expert;
pub mod heap;
pub mod kernels;
mod mlp;
mod mppi;
mod policy;
mod reach;
mod replay;
mod rollout;
mod sac;
mod suite;
pub mod threads;

pub use assets::{RobotModel, assets_dir};
pub use batch::BatchEnv;
pub use bench::{BenchConfig, SuiteBench, bench_suite};
pub use env::{Env, EnvSpec, FRAME_SKIP, Outcome, PhysicsState, Pose, RewardTerms, Step, reward};
pub use error::SimError;
pub use expert::reach_expert_action;
pub use mppi::{MppiConfig, MppiExpert};
pub use policy::{
    BehaviourPolicy, CheetahExpert, Quality, ReplayHistory, ReplayStage, expert_history_path,
    expert_policy_path, medium_random_share, mppi_config,
};
pub use reach::{HAND_INIT, TARGET_RADIUS, long_tail_tolerance, tcp_center_of};
pub use replay::{ReplayStep, replay};
pub use rollout::{EpisodeResult, ScriptedPolicy, run_episodes};
pub use sac::{
    EpisodeStats, Sac, SacConfig, SacEvent, SacPolicy, expert_name, goal_features,
    install_snapshots, snapshot_path, snapshots,
};
pub use suite::{Robot, Suite, SuiteInfo, TaskParams};
