//! Replaying an action sequence from a given physics state: the form in
//! which the environments are compared against Gymnasium.

use serde::Serialize;

use crate::SimError;
use crate::env::{Env, PhysicsState};
use crate::reward::RewardTerms;
use crate::suite::Suite;

/// One replayed step: what `step` returned and the physics state after it.
#[derive(Debug, Clone, Serialize)]
pub struct ReplayStep {
    pub step: usize,
    pub obs: Vec<f64>,
    pub reward: f64,
    pub terminated: bool,
    pub truncated: bool,
    pub terms: RewardTerms,
    pub qpos: Vec<f64>,
    pub qvel: Vec<f64>,
}

/// Sets `state` on task `task` of `suite`, then applies `actions` in order
/// until they run out or the episode ends (the remaining ones are not applied).
pub fn replay(
    suite: Suite,
    task: usize,
    state: &PhysicsState,
    actions: &[Vec<f64>],
) -> Result<Vec<ReplayStep>, SimError> {
    let mut env = Env::new(suite, task)?;
    env.set_state(state)?;
    let mut steps = Vec::with_capacity(actions.len());
    for (i, action) in actions.iter().enumerate() {
        let out = env.step(action)?;
        let physics = env.state();
        steps.push(ReplayStep {
            step: i,
            obs: out.obs,
            reward: out.reward,
            terminated: out.terminated,
            truncated: out.truncated,
            terms: out.terms,
            qpos: physics.qpos,
            qvel: physics.qvel,
        });
        if env.is_done() {
            break;
        }
    }
    Ok(steps)
}
