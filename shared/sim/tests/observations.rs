//! Guards the observation layout of each robot on hand-made states: which
//! slice of qpos/qvel/body positions lands where, the reach frame stacking
//! and clipping, and the zeroed reach goal slots (docs/environments.md).

mod common;

use common::{body_position, distinct_state};
use pd_sim::{Env, PhysicsState, Suite, TaskParams};

#[test]
fn cheetah_observation_is_qpos_without_x_then_qvel_then_torso_position() {
    for (suite, task) in [(Suite::CheetahVel, 3), (Suite::CheetahDir, 1)] {
        let mut env = Env::new(suite, task).unwrap();
        let state = distinct_state(9, 9);
        env.set_state(&state).unwrap();
        let obs = env.observation();
        assert_eq!(obs.len(), 20, "{suite}");
        assert_eq!(
            &obs[..8],
            &state.qpos[1..],
            "{suite}: obs[0..8] = qpos[1..]"
        );
        assert_eq!(&obs[8..17], &state.qvel[..], "{suite}: obs[8..17] = qvel");
        let torso = body_position(&env, "torso");
        assert_eq!(
            &obs[17..20],
            &torso[..],
            "{suite}: obs[17..20] = xpos of the torso"
        );
        // The torso sits at (0, 0, 0.7) in the XML and carries the rootx and
        // rootz slides; the rooty hinge turns it about its own origin.
        common::assert_all_close(
            &format!("{suite} torso"),
            &torso,
            &[state.qpos[0], 0.0, 0.7 + state.qpos[1]],
            1e-12,
        );
    }
}

#[test]
fn ant_observation_is_qpos_without_xy_then_qvel() {
    let mut env = Env::new(Suite::AntDir, 4).unwrap();
    let state = distinct_state(15, 14);
    env.set_state(&state).unwrap();
    let obs = env.observation();
    assert_eq!(obs.len(), 27);
    assert_eq!(&obs[..13], &state.qpos[2..], "obs[0..13] = qpos[2..]");
    assert_eq!(&obs[13..], &state.qvel[..], "obs[13..27] = qvel");
    // The free joint places the torso at qpos[0..3].
    assert_eq!(
        body_position(&env, "torso"),
        [state.qpos[0], state.qpos[1], state.qpos[2]]
    );
}

#[test]
fn observation_after_a_step_matches_the_step_result() {
    for (suite, act_dim) in [
        (Suite::CheetahVel, 6),
        (Suite::AntDir, 8),
        (Suite::Reach, 4),
    ] {
        let mut env = Env::new(suite, 0).unwrap();
        let mut actions = common::Actions::new(5);
        let first = env.reset(9);
        assert_eq!(
            first,
            env.observation(),
            "{suite}: reset returns the current observation"
        );
        for _ in 0..5 {
            let step = env.step(&actions.next(act_dim, 0.5)).unwrap();
            assert_eq!(step.obs, env.observation(), "{suite}");
        }
    }
}

/// The Sawyer scene: 7 arm joints, 2 finger joints, then the object's free
/// joint (position at qpos[9..12], quaternion w,x,y,z at qpos[12..16]).
const REACH_NQ: usize = 16;
const REACH_NV: usize = 15;
const OBJECT_QPOS: usize = 9;

fn reach_state(arm: impl Fn(usize) -> f64, object: [f64; 3], quat: [f64; 4]) -> PhysicsState {
    let mut state = distinct_state(REACH_NQ, REACH_NV);
    for i in 0..OBJECT_QPOS {
        state.qpos[i] = arm(i);
    }
    state.qpos[OBJECT_QPOS..OBJECT_QPOS + 3].copy_from_slice(&object);
    state.qpos[OBJECT_QPOS + 3..].copy_from_slice(&quat);
    state
}

fn normalised(q: [f64; 4]) -> [f64; 4] {
    let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    q.map(|v| v / n)
}

/// Checks one reach frame (18 entries) against the bodies of the current state.
#[track_caller]
fn check_reach_frame(env: &Env, frame: &[f64], quat: [f64; 4]) {
    const LOW: [f64; 3] = [-0.525, 0.348, -0.0525];
    const HIGH: [f64; 3] = [0.525, 1.025, 0.7];
    let hand = body_position(env, "hand");
    for k in 0..3 {
        assert_eq!(
            frame[k],
            hand[k].clamp(LOW[k], HIGH[k]),
            "hand[{k}] (raw {})",
            hand[k]
        );
    }
    let gap = common::norm3(
        body_position(env, "rightclaw"),
        body_position(env, "leftclaw"),
    );
    assert_eq!(frame[3], (gap / 0.1).clamp(0.0, 1.0), "gripper gap {gap}");
    assert_eq!(
        &frame[4..7],
        &body_position(env, "obj")[..],
        "object position"
    );
    let [w, x, y, z] = quat;
    common::assert_all_close(
        "object quaternion (x, y, z, w)",
        &frame[7..11],
        &[x, y, z, w],
        1e-12,
    );
    assert!(
        frame[11..18].iter().all(|&v| v == 0.0),
        "padding of the object slots: {:?}",
        &frame[11..18]
    );
}

#[test]
fn reach_observation_stacks_two_clipped_frames_and_zeroes_the_goal() {
    let mut env = Env::new(Suite::Reach, 7).unwrap();
    assert_eq!(env.state().qpos.len(), REACH_NQ);
    assert_eq!(env.state().qvel.len(), REACH_NV);
    let quat = normalised([0.9, 0.1, 0.2, 0.3]);
    let object = [0.05, 0.65, 0.02];

    // Arm joints near zero stretch the arm out of the observed hand space
    // (x > 0.525, y < 0.348): the hand slots are clipped.
    env.set_state(&reach_state(|i| 0.01 * (i + 1) as f64, object, quat))
        .unwrap();
    let hand = body_position(&env, "hand");
    assert!(
        hand[0] > 0.525 && hand[1] < 0.348,
        "this state should put the hand outside the observed space: {hand:?}"
    );
    let obs = env.observation();
    assert_eq!(obs.len(), 39);
    assert_eq!(&obs[..3], &[0.525, 0.348, hand[2]]);
    assert_eq!(
        &obs[4..7],
        &object,
        "the free joint puts the object at its qpos"
    );
    check_reach_frame(&env, &obs[..18], quat);
    assert_eq!(
        &obs[18..36],
        &obs[..18],
        "set_state starts an episode: the previous frame is the current one"
    );
    assert_eq!(&obs[36..], &[0.0; 3], "goal slots are zeroed");

    // From the reset state (hand inside the space, gripper open) every step
    // shifts the frames: the new previous frame is the last current one.
    let TaskParams::Goal { object, .. } = env.spec().params else {
        panic!("reach has goal tasks")
    };
    let mut obs = env.reset(0);
    let quat_now = |env: &Env| {
        // The object only drifts by settling; read its quaternion back from the state.
        let q = &env.state().qpos[OBJECT_QPOS + 3..];
        normalised([q[0], q[1], q[2], q[3]])
    };
    check_reach_frame(&env, &obs[..18], quat_now(&env));
    assert_eq!(
        &obs[4..7],
        &object,
        "reset puts the object at the task's position"
    );
    assert_eq!(&obs[18..36], &obs[..18]);
    let mut actions = common::Actions::new(11);
    for _ in 0..5 {
        let step = env.step(&actions.next(4, 1.0)).unwrap();
        check_reach_frame(&env, &step.obs[..18], quat_now(&env));
        assert_eq!(
            &step.obs[18..36],
            &obs[..18],
            "previous frame = last step's current frame"
        );
        assert_eq!(&step.obs[36..], &[0.0; 3]);
        obs = step.obs;
    }
}

#[test]
fn reach_gripper_gap_is_the_claw_distance_over_a_tenth() {
    let mut env = Env::new(Suite::Reach, 0).unwrap();
    let mut state = env.state();
    // Close the fingers part way so the gap is below 0.1 (unclipped).
    state.qpos[7] = 0.0;
    state.qpos[8] = 0.0;
    env.set_state(&state).unwrap();
    let gap = common::norm3(
        body_position(&env, "rightclaw"),
        body_position(&env, "leftclaw"),
    );
    assert!(
        gap < 0.1,
        "closed fingers should be less than 0.1 apart, got {gap}"
    );
    assert_eq!(env.observation()[3], gap / 0.1);
}
