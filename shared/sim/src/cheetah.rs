//! HalfCheetah (cheetah-dir, cheetah-vel): observation and reward terms.

use crate::physics::{FRAME_SKIP, Physics};
use crate::reward::RewardTerms;

/// Weight of Σa² in the cheetah reward (Prompt-DT's cheetah tasks).
pub const CTRL_COST_WEIGHT: f64 = 0.05;

/// qpos[1:] (8), qvel (9), torso position (3: `xpos`, what gym's `get_body_com` reads).
pub(crate) fn observe(p: &Physics, obs: &mut [f64]) {
    let qpos = p.data.qpos();
    let qvel = p.data.qvel();
    let (positions, rest) = obs.split_at_mut(qpos.len() - 1);
    let (velocities, torso) = rest.split_at_mut(qvel.len());
    positions.copy_from_slice(&qpos[1..]);
    velocities.copy_from_slice(qvel);
    torso.copy_from_slice(&p.data.xpos()[p.model.main_body]);
}

/// The state `observe` read `obs` from: the joints and velocities, and the
/// root's x from the torso's world x (the slide joint moves the torso
/// alone). That x is MuJoCo's from before the step's last integration, so
/// the rebuilt root is off by the torso's motion in one substep.
pub(crate) fn set_from_observation(p: &mut Physics, obs: &[f64]) {
    let nq = p.data.qpos().len();
    let (positions, rest) = obs.split_at(nq - 1);
    let (velocities, torso) = rest.split_at(p.data.qvel().len());
    let root_x = torso[0] - p.model.mj.body_pos()[p.model.main_body][0];
    let qpos = p.data.qpos_mut();
    qpos[0] = root_x;
    qpos[1..].copy_from_slice(positions);
    p.data.qvel_mut().copy_from_slice(velocities);
}

pub(crate) fn step(p: &mut Physics, action: &[f64]) -> RewardTerms {
    let x_before = p.data.qpos()[0];
    p.data.ctrl_mut().copy_from_slice(action);
    p.step_frames(FRAME_SKIP);
    // Gymnasium's MujocoEnv runs this after every step; it changes no state
    // but fills cfrc_ext, and doing the same keeps the two in lockstep.
    p.data.rne_post_constraint();
    let dt = p.model.mj.opt().timestep * FRAME_SKIP as f64;
    RewardTerms::Cheetah {
        forward_vel: (p.data.qpos()[0] - x_before) / dt,
        ctrl_cost: CTRL_COST_WEIGHT * action.iter().map(|a| a * a).sum::<f64>(),
    }
}
