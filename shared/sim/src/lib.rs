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
pub mod atomic;
mod assets;
mod batch;
mod bench;
mod cheetah;
mod env;
mod mlp;
mod mppi;
mod policy;
mod error;
mod expert;
pub mod heap;
pub mod kernels;
mod reach;
mod replay;
mod rollout;
mod sac;
mod suite;
pub mod threads;

pub use assets::{assets_dir, RobotModel};
pub use batch::BatchEnv;
pub use env::{reward, Env, EnvSpec, Outcome, PhysicsState, Pose, RewardTerms, Step, FRAME_SKIP};
pub use error::SimError;
pub use expert::reach_expert_action;
pub use reach::{long_tail_tolerance, tcp_center_of, HAND_INIT, TARGET_RADIUS};
pub use suite::{Robot, Suite, SuiteInfo, TaskParams};
pub use bench::{bench_suite, BenchConfig, SuiteBench};
pub use replay::{replay, ReplayStep};
pub use rollout::{run_episodes, EpisodeResult, ScriptedPolicy};
pub use mppi::{MppiConfig, MppiExpert};
pub use sac::{expert_name, goal_features, install_snapshots, snapshot_path, snapshots, EpisodeStats, Sac, SacConfig, SacEvent, SacPolicy};
pub use policy::{expert_history_path, expert_policy_path, medium_random_share, mppi_config, BehaviourPolicy, CheetahExpert, Quality, ReplayHistory, ReplayStage};
