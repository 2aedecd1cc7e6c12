//! Guards `Env::observed_pose` and `Env::limbs`, which the viewer draws
//! prompt states and rollouts with: a state rebuilt from its observation
//! puts every body where the environment that observed it had it.

mod common;

use common::{Actions, assert_all_close};
use pd_sim::{Env, SimError, Suite};

/// An environment up to 30 random steps into an episode.
fn stepped(suite: Suite) -> Env {
    let mut env = Env::new(suite, 1).unwrap();
    env.reset(7);
    let mut actions = Actions::new(11);
    for _ in 0..30 {
        if env.is_done() {
            break;
        }
        env.step(&actions.next(suite.info().act_dim, 0.5)).unwrap();
    }
    env
}

/// The body positions of `env`'s state by forward kinematics. (After a
/// step MuJoCo's `xpos` is still that of the state before the last
/// integration, so `env.body_positions()` lags its own qpos by one substep.)
fn kinematic_positions(env: &Env) -> Vec<[f64; 3]> {
    let mut reference = Env::new(env.spec().suite, env.spec().task).unwrap();
    reference.set_state(&env.state()).unwrap();
    reference.body_positions().to_vec()
}

fn names(env: &Env) -> Vec<(String, String)> {
    env.limbs()
        .iter()
        .map(|&[a, b]| (env.body_names()[a].clone(), env.body_names()[b].clone()))
        .collect()
}

#[test]
fn the_cheetahs_pose_is_every_body_where_the_observed_state_has_it() {
    let source = stepped(Suite::CheetahVel);
    let obs = source.observation();
    let mut drawer = Env::new(Suite::CheetahVel, 0).unwrap();
    let pose = drawer.observed_pose(&obs).unwrap();
    // The root's x comes from the observed torso x, which lags by one
    // substep like every xpos: the whole robot is shifted along x by the
    // torso's motion in that substep, and is otherwise exact.
    let expected = kinematic_positions(&source);
    let shift = pose.points[0][0] - expected[0][0];
    assert!(shift.abs() < 0.01, "x shift {shift}");
    for (got, want) in pose.points.iter().zip(&expected) {
        assert_all_close(
            "cheetah body position",
            got,
            &[want[0] + shift, want[1], want[2]],
            1e-9,
        );
    }
    assert_all_close(
        "the joint state of the rebuilt observation",
        &drawer.observation()[..17],
        &obs[..17],
        1e-12,
    );
    // half_cheetah.xml: the torso carries both legs, thigh → shin → foot.
    let limbs = [
        ("torso", "bthigh"),
        ("bthigh", "bshin"),
        ("bshin", "bfoot"),
        ("torso", "fthigh"),
        ("fthigh", "fshin"),
        ("fshin", "ffoot"),
    ];
    assert_eq!(
        names(&drawer),
        limbs.map(|(a, b)| (a.to_string(), b.to_string()))
    );
    assert_eq!(pose.limbs, drawer.limbs());
}

#[test]
fn the_ants_pose_is_the_observing_environments_moved_to_the_origin() {
    let source = stepped(Suite::AntDir);
    let obs = source.observation();
    let [x, y] = [source.state().qpos[0], source.state().qpos[1]];
    let mut drawer = Env::new(Suite::AntDir, 0).unwrap();
    let pose = drawer.observed_pose(&obs).unwrap();
    let expected: Vec<f64> = kinematic_positions(&source)
        .iter()
        .flat_map(|p| [p[0] - x, p[1] - y, p[2]])
        .collect();
    let got: Vec<f64> = pose.points.iter().flatten().copied().collect();
    assert_all_close("ant body positions", &got, &expected, 1e-9);
    assert_all_close(
        "the observation of the rebuilt state",
        &drawer.observation(),
        &obs,
        1e-12,
    );
    // Four legs on the torso, each hip → thigh → ankle part.
    assert_eq!(pose.limbs.len(), source.body_names().len() - 1);
    assert!(pose.limbs.iter().all(|&[parent, child]| parent < child));
}

#[test]
fn the_sawyers_pose_is_its_hand_and_the_object() {
    let source = stepped(Suite::Reach);
    let obs = source.observation();
    let pose = Env::new(Suite::Reach, 0)
        .unwrap()
        .observed_pose(&obs)
        .unwrap();
    assert_eq!(
        pose.points,
        vec![[obs[0], obs[1], obs[2]], [obs[4], obs[5], obs[6]]]
    );
    assert!(pose.limbs.is_empty());
}

#[test]
fn a_drawn_pose_ends_the_episode_and_a_short_observation_is_refused() {
    let mut env = stepped(Suite::CheetahDir);
    let obs = env.observation();
    env.observed_pose(&obs).unwrap();
    assert!(
        env.step(&[0.0; 6]).is_err(),
        "stepping after a drawn pose must ask for a reset"
    );
    match env.observed_pose(&obs[..5]) {
        Err(SimError::WrongLength {
            what: "observation",
            expected: 20,
            got: 5,
            ..
        }) => {}
        other => panic!("expected a WrongLength error for a 5-value observation, got {other:?}"),
    }
}
