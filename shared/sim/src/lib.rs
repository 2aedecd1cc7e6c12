//! MuJoCo environments of the Prompt Diffuser benchmark suites.
//!
//! * [`Suite`] lists the suites (cheetah-dir, cheetah-vel, ant-dir,
//!   ant-dir-ood, reach) with their dimensions, tasks and train/test splits.
//! * [`Env`] is one environment with a Gymnasium-shaped API; [`BatchEnv`]
//!   steps many across the machine's cores.
//! * [`reach_expert_action`] is the scripted reach expert (Meta-World's).
//!
//! The learnt experts (SAC, MPPI) and the behaviour policies live in
//! pd-experts; this crate has no tensor library.
//!
//! The model files come from the pinned PyPI wheels via `scripts/setup.sh`.

mod ant;
mod assets;
mod batch;
mod bench;
mod cheetah;
mod env;
mod error;
mod expert;
mod physics;
mod reach;
mod replay;
mod reward;
mod robot;
mod rollout;
mod space;
mod suite;
mod task;

pub use assets::{RobotModel, assets_dir};
pub use batch::BatchEnv;
pub use bench::{BenchConfig, SuiteBench, bench_suite};
pub use cheetah::CTRL_COST_WEIGHT as CHEETAH_CTRL_COST_WEIGHT;
pub use env::{Env, EnvSpec, Outcome, PhysicsState, Pose, Step};
pub use error::SimError;
pub use expert::reach_expert_action;
pub use physics::FRAME_SKIP;
pub use reach::{HAND_INIT, TARGET_RADIUS, long_tail_tolerance, tcp_center_of};
pub use replay::{ReplayStep, replay};
pub use reward::{RewardTerms, reward};
pub use robot::Robot;
pub use rollout::{EpisodeResult, ScriptedPolicy, run_episodes};
pub use space::BoxBounds;
pub use suite::{Suite, SuiteInfo};
pub use task::TaskParams;
