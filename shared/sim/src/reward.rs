//! The reward of a step, kept as its terms so callers (and the conformance
//! tests against Gymnasium) can check each one.

use serde::Serialize;

use crate::task::TaskParams;

/// The parts the reward is made of, so callers (and the conformance tests)
/// can check each one.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum RewardTerms {
    Cheetah {
        forward_vel: f64,
        ctrl_cost: f64,
    },
    Ant {
        forward_reward: f64,
        ctrl_cost: f64,
        contact_cost: f64,
        healthy_reward: f64,
    },
    Reach {
        distance: f64,
        in_place: f64,
        success: bool,
    },
}

/// The reward of a step from its terms and the task.
pub fn reward(terms: &RewardTerms, params: &TaskParams) -> f64 {
    match (*terms, *params) {
        (
            RewardTerms::Cheetah {
                forward_vel,
                ctrl_cost,
            },
            TaskParams::Direction { dir },
        ) => dir * forward_vel - ctrl_cost,
        (
            RewardTerms::Cheetah {
                forward_vel,
                ctrl_cost,
            },
            TaskParams::Velocity { goal_vel },
        ) => -(forward_vel - goal_vel).abs() - ctrl_cost,
        (
            RewardTerms::Ant {
                forward_reward,
                ctrl_cost,
                contact_cost,
                healthy_reward,
            },
            _,
        ) => forward_reward - ctrl_cost - contact_cost + healthy_reward,
        (RewardTerms::Reach { in_place, .. }, _) => 10.0 * in_place,
        (terms, params) => unreachable!("reward terms {terms:?} do not belong to task {params:?}"),
    }
}
