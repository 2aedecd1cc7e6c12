//! Guards the reward formulas (docs/environments.md) against values computed here by
//! hand from the state before and after each step: cheetah forward velocity
//! and control cost, the ant's heading projection, healthy bonus and
//! termination, and the reach long-tail tolerance.

mod common;

use common::{Actions, assert_close, body_position, sum_of_squares};
use pd_sim::{Env, HAND_INIT, RewardTerms, Suite, TARGET_RADIUS, TaskParams, long_tail_tolerance};
use std::f64::consts::PI;

const DT: f64 = 0.05;

#[test]
fn cheetah_reward_terms_follow_the_formulas() {
    for (suite, task) in [
        (Suite::CheetahVel, 0),
        (Suite::CheetahVel, 13),
        (Suite::CheetahVel, 39),
        (Suite::CheetahDir, 0),
        (Suite::CheetahDir, 1),
    ] {
        let mut env = Env::new(suite, task).unwrap();
        env.reset(task as u64);
        let mut actions = Actions::new(100 + task as u64);
        let mut fastest = 0.0_f64;
        for step in 0..30 {
            let action = actions.next(6, 1.0);
            let x_before = env.state().qpos[0];
            let out = env.step(&action).unwrap();
            let x_after = env.state().qpos[0];
            let RewardTerms::Cheetah {
                forward_vel,
                ctrl_cost,
            } = out.terms
            else {
                panic!("{suite}: {:?}", out.terms)
            };
            let what = format!("{suite} task {task} step {step}");
            assert_close(
                &format!("{what} forward_vel"),
                forward_vel,
                (x_after - x_before) / DT,
                1e-12,
            );
            assert_close(
                &format!("{what} ctrl_cost"),
                ctrl_cost,
                0.05 * sum_of_squares(&action),
                1e-15,
            );
            let expected = match suite {
                Suite::CheetahVel => -(forward_vel - 0.075 * (task + 1) as f64).abs() - ctrl_cost,
                _ => (if task == 0 { 1.0 } else { -1.0 }) * forward_vel - ctrl_cost,
            };
            assert_close(&format!("{what} reward"), out.reward, expected, 1e-12);
            assert!(
                !out.terminated && !out.truncated,
                "{what}: the cheetah never terminates"
            );
            // The observed torso position is MuJoCo's xpos, which mj_step leaves
            // one substep behind qpos (as Gymnasium's get_body_com reads it).
            assert_eq!(
                &out.obs[17..20],
                &body_position(&env, "torso")[..],
                "{what}"
            );
            assert_eq!(&out.obs[..8], &env.state().qpos[1..], "{what}");
            fastest = fastest.max(forward_vel.abs());
        }
        assert!(
            fastest > 0.05,
            "{suite}: the cheetah never moved ({fastest}), the check above says nothing"
        );
    }
}

#[test]
fn cheetah_actions_outside_the_box_are_clamped_by_the_ctrlrange() {
    let mut a = Env::new(Suite::CheetahVel, 0).unwrap();
    let mut b = Env::new(Suite::CheetahVel, 0).unwrap();
    a.reset(1);
    b.reset(1);
    let big = [3.0, -2.0, 1.5, -7.0, 1.0, 0.2];
    let clamped = big.map(|v: f64| v.clamp(-1.0, 1.0));
    let out_big = a.step(&big).unwrap();
    let out_clamped = b.step(&clamped).unwrap();
    assert_eq!(a.state(), b.state(), "MuJoCo clamps ctrl to [-1, 1]");
    assert_eq!(out_big.obs, out_clamped.obs);
    // The control cost is that of the action as given (as in Gymnasium).
    let RewardTerms::Cheetah { ctrl_cost, .. } = out_big.terms else {
        panic!()
    };
    assert_close(
        "ctrl_cost of the unclamped action",
        ctrl_cost,
        0.05 * sum_of_squares(&big),
        1e-15,
    );
}

fn ant_terms(terms: RewardTerms) -> (f64, f64, f64, f64) {
    match terms {
        RewardTerms::Ant {
            forward_reward,
            ctrl_cost,
            contact_cost,
            healthy_reward,
        } => (forward_reward, ctrl_cost, contact_cost, healthy_reward),
        other => panic!("not ant terms: {other:?}"),
    }
}

#[test]
fn ant_reward_terms_follow_the_formulas() {
    for task in [0, 10, 37] {
        let theta = 2.0 * PI * task as f64 / 50.0;
        let mut env = Env::new(Suite::AntDir, task).unwrap();
        env.reset(task as u64 + 1);
        let mut actions = Actions::new(7 + task as u64);
        let mut contact_seen = false;
        for step in 0..30 {
            let action = actions.next(8, 0.4);
            let before = body_position(&env, "torso");
            let out = env.step(&action).unwrap();
            let after = body_position(&env, "torso");
            let (forward, ctrl, contact, healthy) = ant_terms(out.terms);
            let what = format!("ant-dir task {task} step {step}");
            let (vx, vy) = ((after[0] - before[0]) / DT, (after[1] - before[1]) / DT);
            assert_close(
                &format!("{what} forward_reward"),
                forward,
                vx * theta.cos() + vy * theta.sin(),
                1e-9,
            );
            assert_close(
                &format!("{what} ctrl_cost"),
                ctrl,
                0.5 * sum_of_squares(&action),
                1e-15,
            );
            // 0.5e-3 · Σ clip(cfrc_ext, −1, 1)² over 14 bodies × 6 entries.
            assert!(
                (0.0..=0.5e-3 * 14.0 * 6.0).contains(&contact),
                "{what}: contact_cost {contact}"
            );
            contact_seen |= contact > 0.0;
            let z = env.state().qpos[2];
            let is_healthy = (0.2..=1.0).contains(&z);
            assert_eq!(
                healthy,
                if is_healthy { 1.0 } else { 0.0 },
                "{what}: torso z {z}"
            );
            assert_eq!(out.terminated, !is_healthy, "{what}: torso z {z}");
            assert_close(
                &format!("{what} reward"),
                out.reward,
                forward - ctrl - contact + healthy,
                1e-12,
            );
        }
        assert!(
            contact_seen,
            "task {task}: the ant never touched the floor in 30 steps, so the contact cost went unchecked"
        );
    }
}

#[test]
fn ant_too_high_terminates_without_the_healthy_bonus() {
    let mut env = Env::new(Suite::AntDir, 0).unwrap();
    let mut state = env.state();
    state.qpos[2] = 1.5;
    state.qvel.iter_mut().for_each(|v| *v = 0.0);
    env.set_state(&state).unwrap();
    let out = env.step(&[0.0; 8]).unwrap();
    let z = env.state().qpos[2];
    assert!(
        z > 1.0,
        "one step of free fall from 1.5 leaves the ant at {z}"
    );
    assert!(
        out.terminated,
        "torso z {z} is above the healthy range [0.2, 1.0]"
    );
    assert!(!out.truncated);
    let (forward, ctrl, contact, healthy) = ant_terms(out.terms);
    assert_eq!(healthy, 0.0);
    assert_eq!(ctrl, 0.0);
    assert_close(
        "reward of the terminal step",
        out.reward,
        forward - contact,
        1e-12,
    );
    assert!(env.is_done());
}

#[test]
fn ant_just_inside_the_healthy_range_does_not_terminate() {
    let mut env = Env::new(Suite::AntDir, 0).unwrap();
    let mut state = env.state();
    state.qpos[2] = 0.95;
    state.qvel.iter_mut().for_each(|v| *v = 0.0);
    env.set_state(&state).unwrap();
    let out = env.step(&[0.0; 8]).unwrap();
    assert!(
        !out.terminated,
        "torso z {} is healthy",
        env.state().qpos[2]
    );
    assert_eq!(ant_terms(out.terms).3, 1.0);
}

#[test]
fn ant_heading_pi_flips_the_forward_reward() {
    let mut source = Env::new(Suite::AntDir, 0).unwrap();
    source.reset(3);
    let start = source.state();
    let mut actions = Actions::new(21);
    let action_seq: Vec<Vec<f64>> = (0..5).map(|_| actions.next(8, 0.5)).collect();
    let run = |suite: Suite, task: usize| {
        let mut env = Env::new(suite, task).unwrap();
        env.set_state(&start).unwrap();
        let terms: Vec<_> = action_seq
            .iter()
            .map(|a| ant_terms(env.step(a).unwrap().terms))
            .collect();
        (terms, env.state())
    };
    let (t0, s0) = run(Suite::AntDir, 0);
    let (t25, s25) = run(Suite::AntDir, 25);
    let (t_ood, _) = run(Suite::AntDirOod, 25);
    assert_eq!(s0, s25, "the task does not change the physics");
    let mut largest = 0.0_f64;
    for (step, ((a, b), c)) in t0.iter().zip(&t25).zip(&t_ood).enumerate() {
        assert_close(&format!("step {step}: f25 = -f0"), b.0, -a.0, 1e-12);
        assert_eq!(
            (a.1, a.2, a.3),
            (b.1, b.2, b.3),
            "step {step}: only the forward reward depends on the heading"
        );
        assert_eq!(b, c, "step {step}: ant-dir-ood task 25 is ant-dir task 25");
        largest = largest.max(a.0.abs());
    }
    assert!(
        largest > 0.01,
        "the ant barely moved ({largest}): the sign check says nothing"
    );
}

#[test]
fn long_tail_tolerance_at_hand_computed_points() {
    let m = 0.3;
    assert_eq!(long_tail_tolerance(0.0, 0.05, m), 1.0);
    assert_eq!(long_tail_tolerance(0.03, 0.05, m), 1.0);
    assert_eq!(long_tail_tolerance(0.05, 0.05, m), 1.0);
    // x = 3·(d − 0.05)/m: 1 → 1/2, 3 → 1/10, 1.5 → 1/3.25.
    assert_close(
        "d = 0.15, m = 0.3",
        long_tail_tolerance(0.15, 0.05, m),
        0.5,
        1e-15,
    );
    assert_close(
        "d = 0.35, m = 0.3",
        long_tail_tolerance(0.35, 0.05, m),
        0.1,
        1e-15,
    );
    assert_close(
        "d = 0.15, m = 0.2",
        long_tail_tolerance(0.15, 0.05, 0.2),
        1.0 / 3.25,
        1e-15,
    );
    assert_close(
        "d = 1.05, m = 0.5",
        long_tail_tolerance(1.05, 0.05, 0.5),
        1.0 / 37.0,
        1e-15,
    );
    let just_outside = long_tail_tolerance(0.0501, 0.05, m);
    assert!(just_outside < 1.0 && just_outside > 0.999, "{just_outside}");
    let mut last = 1.0;
    for k in 1..100 {
        let v = long_tail_tolerance(0.05 + 0.01 * k as f64, 0.05, m);
        assert!(
            v < last && v > 0.0,
            "not strictly decreasing at d = {}",
            0.05 + 0.01 * k as f64
        );
        last = v;
    }
}

#[test]
fn reach_reward_is_ten_times_the_tolerance_of_the_tcp_distance() {
    for task in [0, 16, 49] {
        let mut env = Env::new(Suite::Reach, task).unwrap();
        let TaskParams::Goal { goal, .. } = env.spec().params else {
            panic!()
        };
        let margin = common::norm3(HAND_INIT, goal);
        let mut obs = env.reset(0);
        let mut actions = Actions::new(task as u64);
        for step in 0..30 {
            // Half expert, half noise: the distance changes both ways.
            let mut action = pd_sim::reach_expert_action([obs[0], obs[1], obs[2]], goal);
            for (a, n) in action.iter_mut().zip(actions.next(4, 0.5)) {
                *a += n;
            }
            let out = env.step(&action).unwrap();
            let RewardTerms::Reach {
                distance,
                in_place,
                success,
            } = out.terms
            else {
                panic!("{:?}", out.terms)
            };
            let what = format!("reach task {task} step {step}");
            assert_eq!(
                in_place,
                long_tail_tolerance(distance, TARGET_RADIUS, margin),
                "{what}"
            );
            assert_close(
                &format!("{what} reward"),
                out.reward,
                10.0 * in_place,
                1e-12,
            );
            assert_eq!(success, distance <= 0.05, "{what}: distance {distance}");
            // The tool centre point hangs a few centimetres off the hand body.
            let hand_distance = common::norm3([out.obs[0], out.obs[1], out.obs[2]], goal);
            assert!(
                (distance - hand_distance).abs() < 0.06,
                "{what}: tcp distance {distance}, hand distance {hand_distance}"
            );
            assert!(!out.terminated && !out.truncated, "{what}");
            obs = out.obs;
        }
    }
}

#[test]
fn reach_action_moves_the_mocap_target_by_a_hundredth_clipped_to_the_hand_box() {
    let mut env = Env::new(Suite::Reach, 0).unwrap();
    env.reset(0);
    let a = [0.5, -0.3, 0.2, 0.7];
    env.step(&a).unwrap();
    let target = env.state().mocap_pos[0];
    for k in 0..3 {
        assert_close(
            &format!("mocap[{k}]"),
            target[k],
            HAND_INIT[k] + a[k] / 100.0,
            1e-15,
        );
    }
    // Beyond ±1 the action is clamped first: 5 moves like 1.
    env.step(&[5.0, 0.0, -9.0, 0.0]).unwrap();
    let moved = env.state().mocap_pos[0];
    assert_close("mocap x after a = 5", moved[0], target[0] + 0.01, 1e-15);
    assert_close("mocap z after a = -9", moved[2], target[2] - 0.01, 1e-15);

    // At the corner of the hand box (-0.5, 0.4, 0.05)–(0.5, 1, 0.5) the target stops.
    let mut state = env.state();
    state.mocap_pos = vec![[0.499, 0.4005, 0.0505]];
    env.set_state(&state).unwrap();
    env.step(&[1.0, -1.0, -1.0, 0.0]).unwrap();
    assert_eq!(env.state().mocap_pos[0], [0.5, 0.4, 0.05]);
}
