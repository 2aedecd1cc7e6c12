//! Guards the typed errors of bad input (docs/environments.md "Bad input"): the
//! variant, the numbers and names in its message, and that a rejected call
//! changes nothing.

mod common;

use pd_sim::{BatchEnv, Env, PhysicsState, ScriptedPolicy, SimError, Suite, run_episodes};

#[test]
fn action_of_the_wrong_length() {
    let mut env = Env::new(Suite::CheetahVel, 0).unwrap();
    let before = env.state();
    let err = env.step(&[0.0; 5]).unwrap_err();
    assert!(
        matches!(
            err,
            SimError::WrongLength {
                suite: "cheetah-vel",
                what: "action",
                expected: 6,
                got: 5
            }
        ),
        "{err:?}"
    );
    assert_eq!(
        err.to_string(),
        "cheetah-vel: action has length 5, expected 6"
    );
    assert_eq!(env.state(), before);
    assert_eq!(env.elapsed_steps(), 0);

    let mut ant = Env::new(Suite::AntDir, 0).unwrap();
    let err = ant.step(&[0.0; 9]).unwrap_err();
    assert!(
        matches!(
            err,
            SimError::WrongLength {
                what: "action",
                expected: 8,
                got: 9,
                ..
            }
        ),
        "{err:?}"
    );
    assert!(err.to_string().contains("length 9, expected 8"), "{err}");
}

#[test]
fn nan_and_infinite_actions_are_rejected_with_their_values() {
    let mut env = Env::new(Suite::CheetahDir, 1).unwrap();
    let before = env.state();
    let err = env.step(&[0.1, 0.2, f64::NAN, 0.0, 0.0, 0.5]).unwrap_err();
    match &err {
        SimError::NonFinite {
            suite,
            what,
            index,
            value,
            values,
        } => {
            assert_eq!((*suite, *what, *index), ("cheetah-dir", "action", 2));
            assert!(value.is_nan());
            assert_eq!(values.len(), 6);
            assert_eq!(values[5], 0.5);
        }
        other => panic!("expected NonFinite, got {other:?}"),
    }
    let text = err.to_string();
    assert!(
        text.contains("cheetah-dir")
            && text.contains("action[2] is NaN")
            && text.contains("[0.1, 0.2, NaN, 0.0, 0.0, 0.5]"),
        "{text}"
    );

    let mut reach = Env::new(Suite::Reach, 0).unwrap();
    let reach_before = reach.state();
    let err = reach.step(&[0.0, 0.0, 0.0, f64::INFINITY]).unwrap_err();
    assert!(
        matches!(err, SimError::NonFinite { what: "action", index: 3, value, .. } if value == f64::INFINITY),
        "{err:?}"
    );
    assert!(err.to_string().contains("action[3] is inf"), "{err}");
    let err = reach.step(&[f64::NEG_INFINITY, 0.0, 0.0, 0.0]).unwrap_err();
    assert!(err.to_string().contains("action[0] is -inf"), "{err}");

    // Nothing was applied.
    assert_eq!(env.state(), before);
    assert_eq!(reach.state(), reach_before);
    assert_eq!(env.elapsed_steps(), 0);
}

#[test]
fn unknown_suite_names_the_known_ones() {
    let err = "cheetah-run".parse::<Suite>().unwrap_err();
    assert!(
        matches!(&err, SimError::UnknownSuite { name, .. } if name == "cheetah-run"),
        "{err:?}"
    );
    let text = err.to_string();
    assert!(text.contains("'cheetah-run'"), "{text}");
    for suite in Suite::ALL {
        assert!(text.contains(suite.name()), "{text} does not list {suite}");
    }
}

#[test]
fn unknown_task_index() {
    let err = Env::new(Suite::CheetahVel, 40).unwrap_err();
    assert!(
        matches!(
            err,
            SimError::UnknownTask {
                suite: "cheetah-vel",
                index: 40,
                count: 40
            }
        ),
        "{err:?}"
    );
    assert_eq!(
        err.to_string(),
        "suite cheetah-vel has no task 40: task indices run from 0 to 39"
    );
    let err = Suite::CheetahDir.task(2).unwrap_err();
    assert!(
        err.to_string().contains("no task 2") && err.to_string().contains("0 to 1"),
        "{err}"
    );
    assert!(matches!(
        Env::new(Suite::Reach, 50),
        Err(SimError::UnknownTask {
            index: 50,
            count: 50,
            ..
        })
    ));
}

#[test]
fn set_state_with_wrong_lengths_or_nan() {
    let mut env = Env::new(Suite::AntDir, 0).unwrap();
    let good = env.state();
    let mut short = good.clone();
    short.qpos.pop();
    let err = env.set_state(&short).unwrap_err();
    assert!(
        matches!(
            err,
            SimError::WrongLength {
                suite: "ant-dir",
                what: "qpos",
                expected: 15,
                got: 14
            }
        ),
        "{err:?}"
    );
    assert_eq!(err.to_string(), "ant-dir: qpos has length 14, expected 15");

    let mut long = good.clone();
    long.qvel.push(0.0);
    let err = env.set_state(&long).unwrap_err();
    assert!(
        matches!(
            err,
            SimError::WrongLength {
                what: "qvel",
                expected: 14,
                got: 15,
                ..
            }
        ),
        "{err:?}"
    );
    assert!(
        err.to_string().contains("qvel has length 15, expected 14"),
        "{err}"
    );

    let mut nan = good.clone();
    nan.qpos[4] = f64::NAN;
    let err = env.set_state(&nan).unwrap_err();
    assert!(
        matches!(
            err,
            SimError::NonFinite {
                what: "qpos",
                index: 4,
                ..
            }
        ),
        "{err:?}"
    );
    assert!(err.to_string().contains("qpos[4] is NaN"), "{err}");

    let mut cheetah = Env::new(Suite::CheetahVel, 0).unwrap();
    let err = cheetah
        .set_state(&PhysicsState {
            qpos: vec![0.0; 9],
            qvel: vec![0.0; 9],
            mocap_pos: vec![[0.0; 3]],
        })
        .unwrap_err();
    assert!(
        matches!(
            err,
            SimError::WrongLength {
                what: "mocap_pos",
                expected: 0,
                got: 3,
                ..
            }
        ),
        "{err:?}"
    );

    let mut reach = Env::new(Suite::Reach, 0).unwrap();
    let mut bad_mocap = reach.state();
    bad_mocap.mocap_pos[0][1] = f64::INFINITY;
    let err = reach.set_state(&bad_mocap).unwrap_err();
    assert!(
        matches!(
            err,
            SimError::NonFinite {
                what: "mocap_pos",
                index: 1,
                ..
            }
        ),
        "{err:?}"
    );

    // A rejected state leaves the old one.
    assert_eq!(env.state(), good);
}

#[test]
fn observation_buffer_of_the_wrong_length() {
    let mut env = Env::new(Suite::AntDir, 0).unwrap();
    let mut obs = vec![0.0; 26];
    let err = env.step_into(&[0.0; 8], &mut obs).unwrap_err();
    assert!(
        matches!(
            err,
            SimError::WrongLength {
                what: "observation buffer",
                expected: 27,
                got: 26,
                ..
            }
        ),
        "{err:?}"
    );
    assert_eq!(env.elapsed_steps(), 0);
}

#[test]
fn stepping_after_the_episode_ended() {
    let mut cheetah = Env::new(Suite::CheetahVel, 5).unwrap();
    for step in 1..=200 {
        let out = cheetah.step(&[0.1; 6]).unwrap();
        assert_eq!(out.truncated, step == 200, "step {step}");
        assert!(!out.terminated);
    }
    assert!(cheetah.is_done());
    assert_eq!(cheetah.elapsed_steps(), 200);
    let err = cheetah.step(&[0.1; 6]).unwrap_err();
    assert!(
        matches!(
            err,
            SimError::EpisodeOver {
                suite: "cheetah-vel"
            }
        ),
        "{err:?}"
    );
    let text = err.to_string();
    assert!(
        text.contains("cheetah-vel") && text.contains("reset"),
        "{text}"
    );
    assert_eq!(cheetah.elapsed_steps(), 200);
    cheetah.reset(0);
    cheetah
        .step(&[0.1; 6])
        .expect("a reset starts a new episode");

    let mut reach = Env::new(Suite::Reach, 0).unwrap();
    for step in 1..=500 {
        let out = reach.step(&[0.0; 4]).unwrap();
        assert_eq!(out.truncated, step == 500, "step {step}");
    }
    assert!(matches!(
        reach.step(&[0.0; 4]),
        Err(SimError::EpisodeOver { suite: "reach" })
    ));

    // The ant ends by termination: put it above the healthy range.
    let mut ant = Env::new(Suite::AntDir, 0).unwrap();
    let mut state = ant.state();
    state.qpos[2] = 1.5;
    ant.set_state(&state).unwrap();
    assert!(ant.step(&[0.0; 8]).unwrap().terminated);
    assert!(matches!(
        ant.step(&[0.0; 8]),
        Err(SimError::EpisodeOver { suite: "ant-dir" })
    ));
}

#[test]
fn batch_with_no_tasks_or_an_unknown_task() {
    let err = BatchEnv::new(Suite::AntDir, &[]).unwrap_err();
    assert!(matches!(err, SimError::EmptyBatch), "{err:?}");
    assert!(err.to_string().contains("at least one task"), "{err}");
    let err = BatchEnv::with_threads(Suite::CheetahDir, &[0, 1, 2], 2).unwrap_err();
    assert!(
        matches!(
            err,
            SimError::UnknownTask {
                suite: "cheetah-dir",
                index: 2,
                count: 2
            }
        ),
        "{err:?}"
    );
}

#[test]
fn batch_inputs_of_the_wrong_size() {
    let mut batch = BatchEnv::with_threads(Suite::CheetahVel, &[0, 1, 2, 3, 4], 2).unwrap();
    let mut obs = vec![0.0; 5 * 20];
    let err = batch.step(&[0.0; 4 * 6], &mut obs).unwrap_err();
    assert!(
        matches!(
            err,
            SimError::BatchSize {
                what: "actions",
                envs: 5,
                per_env: 6,
                expected: 30,
                got: 24
            }
        ),
        "{err:?}"
    );
    assert_eq!(
        err.to_string(),
        "batch of 5 environments: actions has length 24, expected 30 (5 × 6)"
    );
    let err = batch.step(&[0.0; 27], &mut obs).unwrap_err();
    assert!(
        matches!(
            err,
            SimError::BatchSize {
                what: "actions",
                expected: 30,
                got: 27,
                ..
            }
        ),
        "{err:?}"
    );
    let err = batch.step(&[0.0; 5 * 6], &mut obs[..4 * 20]).unwrap_err();
    assert!(
        matches!(
            err,
            SimError::BatchSize {
                what: "observations",
                per_env: 20,
                expected: 100,
                got: 80,
                ..
            }
        ),
        "{err:?}"
    );
    let err = batch.reset(&[1, 2, 3], &mut obs).unwrap_err();
    assert!(
        matches!(
            err,
            SimError::BatchSize {
                what: "seeds",
                per_env: 1,
                expected: 5,
                got: 3,
                ..
            }
        ),
        "{err:?}"
    );
    for i in 0..5 {
        assert_eq!(
            batch.with_env(i, |env| env.elapsed_steps()),
            0,
            "env {i} stepped on bad input"
        );
    }
}

#[test]
fn batch_step_with_one_bad_action_changes_no_environment() {
    let tasks = [3, 8, 12, 20, 33];
    let mut batch = BatchEnv::with_threads(Suite::CheetahVel, &tasks, 2).unwrap();
    let mut obs = vec![0.0; 5 * 20];
    batch.reset(&[1, 2, 3, 4, 5], &mut obs).unwrap();
    let mut actions = common::Actions::new(4);
    batch.step(&actions.next(5 * 6, 1.0), &mut obs).unwrap();
    let states: Vec<PhysicsState> = (0..5)
        .map(|i| batch.with_env(i, |env| env.state()))
        .collect();
    let obs_before = obs.clone();

    // Env 4 (in the second chunk, after env 0..3 passed the check) gets a NaN.
    let mut bad = actions.next(5 * 6, 1.0);
    bad[4 * 6 + 1] = f64::NAN;
    let err = batch.step(&bad, &mut obs).unwrap_err();
    let SimError::InBatch { env: 4, source } = &err else {
        panic!("expected the error of environment 4, got {err:?}")
    };
    assert!(
        matches!(
            **source,
            SimError::NonFinite {
                what: "action",
                index: 1,
                ..
            }
        ),
        "{err:?}"
    );
    assert!(
        err.to_string()
            .starts_with("environment 4 of the batch: cheetah-vel: action[1] is NaN"),
        "{err}"
    );
    for (i, state) in states.iter().enumerate() {
        assert_eq!(
            &batch.with_env(i, |env| env.state()),
            state,
            "env {i} moved although the batch step failed"
        );
        assert_eq!(batch.with_env(i, |env| env.elapsed_steps()), 1, "env {i}");
    }
    assert_eq!(
        obs, obs_before,
        "the observations were overwritten by a failed step"
    );

    // An infinite action in the first environment: the same.
    bad[4 * 6 + 1] = 0.0;
    bad[0] = f64::INFINITY;
    let err = batch.step(&bad, &mut obs).unwrap_err();
    assert!(
        matches!(&err, SimError::InBatch { env: 0, source } if matches!(**source, SimError::NonFinite { index: 0, .. })),
        "{err:?}"
    );
    for (i, state) in states.iter().enumerate() {
        assert_eq!(&batch.with_env(i, |env| env.state()), state, "env {i}");
    }
}

#[test]
fn batch_step_after_one_environment_ended() {
    let mut batch = BatchEnv::with_threads(Suite::AntDir, &[0, 1, 2], 2).unwrap();
    let mut obs = vec![0.0; 3 * 27];
    batch.reset(&[0, 1, 2], &mut obs).unwrap();
    // Put env 2 above the healthy range so its next step terminates.
    batch.with_env(2, |env| {
        let mut state = env.state();
        state.qpos[2] = 1.5;
        env.set_state(&state).unwrap();
    });
    let outcomes = batch.step(&[0.0; 3 * 8], &mut obs).unwrap();
    assert_eq!(
        outcomes.iter().map(|o| o.terminated).collect::<Vec<_>>(),
        [false, false, true]
    );
    let states: Vec<PhysicsState> = (0..3)
        .map(|i| batch.with_env(i, |env| env.state()))
        .collect();
    let err = batch.step(&[0.0; 3 * 8], &mut obs).unwrap_err();
    assert!(
        matches!(&err, SimError::InBatch { env: 2, source } if matches!(**source, SimError::EpisodeOver { suite: "ant-dir" })),
        "{err:?}"
    );
    for (i, state) in states.iter().enumerate() {
        assert_eq!(&batch.with_env(i, |env| env.state()), state, "env {i}");
    }
    batch.with_env(2, |env| env.reset(7));
    batch
        .step(&[0.0; 3 * 8], &mut obs)
        .expect("after resetting the ended environment the batch steps again");
}

#[test]
fn reach_expert_only_runs_reach() {
    let err = run_episodes(Suite::CheetahVel, &[0], ScriptedPolicy::ReachExpert, 0).unwrap_err();
    assert!(
        matches!(
            err,
            SimError::PolicyNotForSuite {
                policy: "reach-expert",
                suite: "cheetah-vel",
                runs_on: "reach",
            }
        ),
        "{err:?}"
    );
    assert!(
        err.to_string().contains("runs only on reach") && err.to_string().contains("random policy"),
        "{err}"
    );
}
