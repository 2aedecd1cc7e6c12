//! Sawyer reach (Meta-World reach-v2 semantics on the v3 scene): the hand
//! follows a mocap target moved by the action; the reward is a long-tail
//! tolerance of the gripper's distance to the goal.

use crate::physics::{FRAME_SKIP, Physics};
use crate::reward::RewardTerms;
use crate::space::BoxBounds;

/// Hand xyz, gripper gap, object position and quaternion padded to 14.
pub const FRAME_LEN: usize = 18;
pub const HAND_INIT: [f64; 3] = [0.0, 0.6, 0.2];
/// Bounds of the mocap target (Meta-World's hand_low/hand_high for reach).
pub const HAND_LOW: [f64; 3] = [-0.5, 0.4, 0.05];
pub const HAND_HIGH: [f64; 3] = [0.5, 1.0, 0.5];
/// Bounds the observed hand position is clipped to (Meta-World's hand space).
const OBS_HAND_LOW: [f64; 3] = [-0.525, 0.348, -0.0525];
const OBS_HAND_HIGH: [f64; 3] = [0.525, 1.025, 0.7];
/// The observation's bounds: Meta-World's `sawyer_observation_space` with
/// the goal hidden. In each of the two frames the hand lies in the hand
/// space, the gripper in [−1, 1] and the object's 14 slots are unbounded;
/// the three goal slots are 0 (the task is read from the prompt).
pub(crate) const OBSERVATION_SPACE: BoxBounds = BoxBounds {
    low: &OBSERVATION_LOW,
    high: &OBSERVATION_HIGH,
};
const OBSERVATION_LOW: [f64; OBS_DIM] = observation_bounds(OBS_HAND_LOW, -1.0, f64::NEG_INFINITY);
const OBSERVATION_HIGH: [f64; OBS_DIM] = observation_bounds(OBS_HAND_HIGH, 1.0, f64::INFINITY);
/// Two frames and the goal's three slots.
const OBS_DIM: usize = 2 * FRAME_LEN + 3;

const fn observation_bounds(hand: [f64; 3], gripper: f64, object: f64) -> [f64; OBS_DIM] {
    let mut bounds = [0.0; OBS_DIM];
    let mut frame = 0;
    while frame < 2 {
        let start = frame * FRAME_LEN;
        let mut k = 0;
        while k < FRAME_LEN {
            bounds[start + k] = match k {
                0..3 => hand[k],
                3 => gripper,
                _ => object,
            };
            k += 1;
        }
        frame += 1;
    }
    bounds
}

/// Mocap target moves by action / ACTION_SCALE_INV per step.
const ACTION_SCALE_INV: f64 = 100.0;
/// Meta-World's fixed mocap orientation (normalised by MuJoCo).
const HAND_QUAT: [f64; 4] = [1.0, 0.0, 1.0, 0.0];
/// The episode is a success once the gripper is this close to the goal.
pub const TARGET_RADIUS: f64 = 0.05;
/// Steps Meta-World takes at reset to settle the hand at its start.
const RESET_HAND_STEPS: usize = 50;

/// The hand settles at HAND_INIT with the gripper open; the object is put
/// at the task's position.
pub(crate) fn reset(p: &mut Physics, object: [f64; 3]) {
    let ids = p.model.sawyer.expect("the Sawyer model has its ids");
    for _ in 0..RESET_HAND_STEPS {
        p.data.mocap_pos_mut()[ids.mocap] = HAND_INIT;
        p.data.mocap_quat_mut()[ids.mocap] = HAND_QUAT;
        p.data.ctrl_mut().copy_from_slice(&[-1.0, 1.0]);
        p.step_frames(FRAME_SKIP);
    }
    p.data.qpos_mut()[ids.object_qpos..ids.object_qpos + 3].copy_from_slice(&object);
    p.data.qvel_mut()[ids.object_qvel..ids.object_qvel + 6].fill(0.0);
    p.data.forward();
}

/// The current frame of the observation (before clipping).
pub(crate) fn frame(p: &Physics) -> [f64; FRAME_LEN] {
    let ids = p.model.sawyer.expect("the Sawyer model has its ids");
    let xpos = p.data.xpos();
    let hand = xpos[p.model.main_body];
    let gap = distance(xpos[ids.right_claw], xpos[ids.left_claw]);
    let object = xpos[ids.object];
    let [w, x, y, z] = p.data.xquat()[ids.object];
    let mut frame = [0.0; FRAME_LEN];
    frame[..3].copy_from_slice(&hand);
    frame[3] = (gap / 0.1).clamp(0.0, 1.0);
    frame[4..7].copy_from_slice(&object);
    // Meta-World reports the quaternion in scipy's (x, y, z, w) order.
    frame[7..11].copy_from_slice(&[x, y, z, w]);
    frame
}

/// [current frame, previous frame, goal slots (zero: the task is read from
/// the prompt)], each frame's hand clipped to the hand space.
pub(crate) fn observe(p: &Physics, previous: &[f64; FRAME_LEN], obs: &mut [f64]) {
    obs[..FRAME_LEN].copy_from_slice(&frame(p));
    obs[FRAME_LEN..2 * FRAME_LEN].copy_from_slice(previous);
    obs[2 * FRAME_LEN..].fill(0.0);
    for start in [0, FRAME_LEN] {
        for k in 0..3 {
            obs[start + k] = obs[start + k].clamp(OBS_HAND_LOW[k], OBS_HAND_HIGH[k]);
        }
        obs[start + 3] = obs[start + 3].clamp(-1.0, 1.0);
    }
}

pub(crate) fn step(p: &mut Physics, action: &[f64], goal: [f64; 3]) -> RewardTerms {
    let ids = p.model.sawyer.expect("the Sawyer model has its ids");
    let a: Vec<f64> = action.iter().map(|v| v.clamp(-1.0, 1.0)).collect();
    let target = &mut p.data.mocap_pos_mut()[ids.mocap];
    for k in 0..3 {
        target[k] = (target[k] + a[k] / ACTION_SCALE_INV).clamp(HAND_LOW[k], HAND_HIGH[k]);
    }
    p.data.mocap_quat_mut()[ids.mocap] = HAND_QUAT;
    p.data.ctrl_mut().copy_from_slice(&[a[3], -a[3]]);
    p.step_frames(FRAME_SKIP);
    p.data.forward();
    let d = distance(tcp_center(p), goal);
    let in_place = long_tail_tolerance(d, TARGET_RADIUS, distance(HAND_INIT, goal));
    RewardTerms::Reach {
        distance: d,
        in_place,
        success: d <= TARGET_RADIUS,
    }
}

/// The point between the two finger tips.
pub fn tcp_center_of(right: [f64; 3], left: [f64; 3]) -> [f64; 3] {
    std::array::from_fn(|k| 0.5 * (right[k] + left[k]))
}

fn tcp_center(p: &Physics) -> [f64; 3] {
    let ids = p.model.sawyer.expect("the Sawyer model has its ids");
    let sites = p.data.site_xpos();
    tcp_center_of(sites[ids.right_tip], sites[ids.left_tip])
}

/// 1 inside [0, bound]; outside, 1 / (1 + (3·(d − bound)/margin)²), the
/// long-tail sigmoid that is 0.1 at one margin past the bound.
pub fn long_tail_tolerance(d: f64, bound: f64, margin: f64) -> f64 {
    if d <= bound {
        1.0
    } else {
        let x = 3.0 * (d - bound) / margin;
        1.0 / (1.0 + x * x)
    }
}

pub(crate) fn distance(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}
