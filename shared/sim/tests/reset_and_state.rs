//! Guards reset (seeded, reproducible, qpos0 + U(−0.1, 0.1) for the cheetah
//! and the ant, the fixed Meta-World start for reach) and the
//! `set_state`/`state` round trip.

mod common;

use common::{Actions, distinct_state};
use pd_sim::{Env, HAND_INIT, PhysicsState, Suite, TaskParams};

/// The models' qpos0 (from the XMLs): the cheetah's joints all start at 0
/// (the torso's height 0.7 is its body position, not a joint value); the
/// ant's free joint starts at the torso's body position (0, 0, 0.75) with the
/// identity quaternion, its hinges at 0.
fn qpos0(suite: Suite) -> Vec<f64> {
    match suite {
        Suite::CheetahDir | Suite::CheetahVel => vec![0.0; 9],
        Suite::AntDir | Suite::AntDirOod => {
            let mut q = vec![0.0; 15];
            q[2] = 0.75;
            q[3] = 1.0;
            q
        }
        Suite::Reach => unreachable!("reach has no reset noise"),
    }
}

#[test]
fn same_seed_same_start_and_different_seeds_different_starts() {
    for suite in [
        Suite::CheetahVel,
        Suite::CheetahDir,
        Suite::AntDir,
        Suite::AntDirOod,
    ] {
        let act_dim = suite.info().act_dim;
        let mut env = Env::new(suite, 1).unwrap();
        let first = env.reset(42);
        let first_state = env.state();
        // Stepping in between must not leak into the next reset.
        let mut actions = Actions::new(1);
        for _ in 0..10 {
            env.step(&actions.next(act_dim, 1.0)).unwrap();
        }
        assert_eq!(
            env.reset(42),
            first,
            "{suite}: same seed, same first observation"
        );
        assert_eq!(env.state(), first_state, "{suite}: same seed, same state");
        assert_eq!(env.elapsed_steps(), 0);
        assert!(!env.is_done());

        let mut other = Env::new(suite, 1).unwrap();
        assert_eq!(
            other.reset(42),
            first,
            "{suite}: a fresh environment with the same seed starts identically"
        );
        let second = env.reset(43);
        assert_ne!(
            second, first,
            "{suite}: seeds 42 and 43 gave the same start"
        );
        // Every joint position and velocity is perturbed independently.
        let second_state = env.state();
        let pairs = first_state
            .qpos
            .iter()
            .zip(&second_state.qpos)
            .chain(first_state.qvel.iter().zip(&second_state.qvel));
        for (i, (a, b)) in pairs.enumerate() {
            assert_ne!(
                a, b,
                "{suite}: entry {i} of qpos ++ qvel is the same under two seeds"
            );
        }
    }
}

#[test]
fn cheetah_and_ant_reset_qpos_stays_within_a_tenth_of_qpos0() {
    for suite in [Suite::CheetahVel, Suite::AntDir] {
        let mut env = Env::new(suite, 0).unwrap();
        let q0 = qpos0(suite);
        let mut largest_noise = 0.0_f64;
        let mut largest_vel = 0.0_f64;
        for seed in 0..50 {
            env.reset(seed);
            let state = env.state();
            assert_eq!(state.qpos.len(), q0.len(), "{suite}");
            for (i, (q, q0)) in state.qpos.iter().zip(&q0).enumerate() {
                assert!(
                    (q - q0).abs() <= 0.1,
                    "{suite} seed {seed}: qpos[{i}] = {q}, qpos0 {q0}"
                );
                largest_noise = largest_noise.max((q - q0).abs());
            }
            largest_vel = state.qvel.iter().fold(largest_vel, |m, v| m.max(v.abs()));
        }
        // Over 50 resets the uniform noise gets close to its bound, and the
        // 0.1·N(0, 1) velocity noise beyond it.
        assert!(
            largest_noise > 0.09,
            "{suite}: qpos noise never exceeded {largest_noise}"
        );
        assert!(
            largest_vel > 0.1 && largest_vel < 0.6,
            "{suite}: largest |qvel| {largest_vel} does not look like 0.1·N(0, 1)"
        );
    }
}

#[test]
fn reach_reset_is_the_fixed_meta_world_start() {
    let mut env = Env::new(Suite::Reach, 12).unwrap();
    let TaskParams::Goal { object, .. } = env.spec().params else {
        panic!("reach has goal tasks")
    };
    let first = env.reset(0);
    // The task fixes the start: the seed does not change it.
    assert_eq!(env.reset(99), first);
    let state = env.state();
    assert_eq!(
        state.mocap_pos,
        vec![HAND_INIT],
        "mocap target at the hand start"
    );
    for k in 0..3 {
        common::assert_close(
            &format!("hand[{k}] after settling"),
            first[k],
            HAND_INIT[k],
            0.01,
        );
    }
    assert_eq!(&first[4..7], &object);
    assert_eq!(&state.qpos[9..12], &object);
    assert!(
        state.qvel[9..15].iter().all(|&v| v == 0.0),
        "object at rest: {:?}",
        &state.qvel[9..15]
    );
}

#[test]
fn state_returns_what_set_state_set() {
    for (suite, nq, nv) in [
        (Suite::CheetahDir, 9, 9),
        (Suite::AntDir, 15, 14),
        (Suite::Reach, 16, 15),
    ] {
        let mut env = Env::new(suite, 0).unwrap();
        let mut state = distinct_state(nq, nv);
        if suite == Suite::Reach {
            state.mocap_pos = vec![[0.05, 0.7, 0.25]];
        }
        env.set_state(&state).unwrap();
        assert_eq!(env.state(), state, "{suite}");
        assert_eq!(env.elapsed_steps(), 0);
    }
}

#[test]
fn set_state_without_mocap_keeps_the_mocap_target() {
    let mut env = Env::new(Suite::Reach, 0).unwrap();
    let mut state = env.state();
    state.mocap_pos.clear();
    state.qpos[0] += 0.01;
    env.set_state(&state).unwrap();
    let after = env.state();
    assert_eq!(after.qpos, state.qpos);
    assert_eq!(after.mocap_pos, vec![HAND_INIT]);
}

#[test]
fn set_state_starts_a_new_episode() {
    let mut env = Env::new(Suite::CheetahVel, 0).unwrap();
    let start = env.state();
    let mut actions = Actions::new(3);
    for _ in 0..200 {
        env.step(&actions.next(6, 1.0)).unwrap();
    }
    assert!(env.is_done());
    env.set_state(&start).unwrap();
    assert!(!env.is_done());
    assert_eq!(env.elapsed_steps(), 0);
    env.step(&actions.next(6, 1.0))
        .expect("stepping after set_state");
    assert_eq!(env.elapsed_steps(), 1);
}

#[test]
fn stepping_from_a_set_state_is_deterministic() {
    let mut a = Env::new(Suite::AntDir, 3).unwrap();
    let mut b = Env::new(Suite::AntDir, 3).unwrap();
    a.reset(5);
    let state: PhysicsState = a.state();
    b.reset(6);
    b.set_state(&state).unwrap();
    let mut actions = Actions::new(8);
    for _ in 0..20 {
        let action = actions.next(8, 0.5);
        assert_eq!(a.step(&action).unwrap(), b.step(&action).unwrap());
    }
    assert_eq!(a.state(), b.state());
}
