//! The experts that make the datasets, on top of pd-sim's environments.
//!
//! * [`Sac`] trains one goal-conditioned SAC policy for all tasks of a suite,
//!   keeping snapshots along the way; [`SacPolicy`] is the trained policy.
//! * [`MppiExpert`] plans with the simulator itself (a cheetah baseline).
//! * [`BehaviourPolicy`] is the policy behind each dataset [`Quality`]:
//!   expert, medium, random, or a [`ReplayHistory`] stage for replay data.

mod error;
mod mlp;
mod mppi;
mod policy;
mod sac;

pub use error::ExpertError;
pub use mppi::{MppiConfig, MppiExpert};
pub use policy::{
    BehaviourPolicy, CheetahExpert, Quality, ReplayHistory, ReplayStage, expert_history_path,
    expert_policy_path, medium_random_share, mppi_config,
};
pub use sac::{
    EpisodeStats, Sac, SacConfig, SacEvent, SacPolicy, expert_name, goal_features,
    install_snapshots, snapshot_path, snapshots,
};
