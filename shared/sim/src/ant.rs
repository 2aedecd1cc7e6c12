//! Ant (ant-dir, ant-dir-ood): observation, reward terms and termination.

use crate::physics::{FRAME_SKIP, Physics};
use crate::reward::RewardTerms;

pub const CTRL_COST_WEIGHT: f64 = 0.5;
pub const CONTACT_COST_WEIGHT: f64 = 0.5e-3;
pub const HEALTHY_REWARD: f64 = 1.0;
/// The episode ends when the torso height leaves this range.
pub const HEALTHY_Z: (f64, f64) = (0.2, 1.0);

/// qpos[2:] (13), qvel (14).
pub(crate) fn observe(p: &Physics, obs: &mut [f64]) {
    let qpos = &p.data.qpos()[2..];
    let (positions, velocities) = obs.split_at_mut(qpos.len());
    positions.copy_from_slice(qpos);
    velocities.copy_from_slice(p.data.qvel());
}

/// The state `observe` read `obs` from, the torso's x and y (which the
/// observation leaves out) at the origin.
pub(crate) fn set_from_observation(p: &mut Physics, obs: &[f64]) {
    let nq = p.data.qpos().len();
    let (positions, velocities) = obs.split_at(nq - 2);
    let qpos = p.data.qpos_mut();
    qpos[..2].fill(0.0);
    qpos[2..].copy_from_slice(positions);
    p.data.qvel_mut().copy_from_slice(velocities);
}

/// Steps with `action` towards heading `theta`; returns the reward terms and
/// whether the ant left the healthy states.
pub(crate) fn step(p: &mut Physics, action: &[f64], theta: f64) -> (RewardTerms, bool) {
    let torso = p.model.main_body;
    let before = p.data.xpos()[torso];
    p.data.ctrl_mut().copy_from_slice(action);
    p.step_frames(FRAME_SKIP);
    // cfrc_ext is only filled by mj_rnePostConstraint.
    p.data.rne_post_constraint();
    let after = p.data.xpos()[torso];
    let dt = p.model.mj.opt().timestep * FRAME_SKIP as f64;
    let velocity = [(after[0] - before[0]) / dt, (after[1] - before[1]) / dt];
    let contact: f64 = p
        .data
        .cfrc_ext()
        .iter()
        .flatten()
        .map(|f| f.clamp(-1.0, 1.0).powi(2))
        .sum();
    let healthy = is_healthy(p);
    let terms = RewardTerms::Ant {
        forward_reward: velocity[0] * theta.cos() + velocity[1] * theta.sin(),
        ctrl_cost: CTRL_COST_WEIGHT * action.iter().map(|a| a * a).sum::<f64>(),
        contact_cost: CONTACT_COST_WEIGHT * contact,
        // As in Gymnasium's Ant-v5, the terminal (unhealthy) step earns no survival bonus.
        healthy_reward: if healthy { HEALTHY_REWARD } else { 0.0 },
    };
    (terms, !healthy)
}

fn is_healthy(p: &Physics) -> bool {
    let qpos = p.data.qpos();
    let finite = qpos.iter().chain(p.data.qvel()).all(|v| v.is_finite());
    finite && (HEALTHY_Z.0..=HEALTHY_Z.1).contains(&qpos[2])
}
