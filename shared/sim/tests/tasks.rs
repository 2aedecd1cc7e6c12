//! Guards the suite table of docs/environments.md: dimensions, horizons, task
//! parameters, the paper's train/test splits and the fixed reach goals.

mod common;

use common::assert_close;
use pd_sim::{Env, Suite, TaskParams};
use std::f64::consts::PI;

#[test]
fn suite_table_matches_the_design() {
    let expected = [
        (Suite::CheetahDir, "cheetah-dir", 20, 6, 200, 2),
        (Suite::CheetahVel, "cheetah-vel", 20, 6, 200, 40),
        (Suite::AntDir, "ant-dir", 27, 8, 200, 50),
        (Suite::AntDirOod, "ant-dir-ood", 27, 8, 200, 50),
        (Suite::Reach, "reach", 39, 4, 500, 50),
    ];
    assert_eq!(Suite::ALL.len(), expected.len());
    for (suite, name, obs, act, horizon, tasks) in expected {
        let info = suite.info();
        assert_eq!(
            (
                info.suite,
                info.name,
                info.obs_dim,
                info.act_dim,
                info.horizon,
                info.num_tasks
            ),
            (suite, name, obs, act, horizon, tasks)
        );
        assert_eq!(suite.to_string(), name);
        assert_eq!(name.parse::<Suite>().unwrap(), suite);
        assert_eq!(
            serde_json::to_value(suite).unwrap(),
            serde_json::json!(name)
        );
    }
}

#[test]
fn test_and_train_splits_are_the_papers() {
    let reach_train: Vec<usize> = [1..=5, 7..=8, 10..=14, 17..=19]
        .into_iter()
        .flatten()
        .collect();
    let cases: [(Suite, Vec<usize>, Option<Vec<usize>>); 5] = [
        (Suite::CheetahDir, vec![0, 1], Some(vec![0, 1])),
        (Suite::CheetahVel, vec![2, 7, 15, 23, 26], None),
        (Suite::AntDir, vec![6, 17, 23, 30, 41], None),
        (
            Suite::AntDirOod,
            vec![1, 4, 41],
            Some(vec![8, 13, 16, 20, 22, 26, 32, 37]),
        ),
        (Suite::Reach, vec![6, 9, 15, 16, 20], Some(reach_train)),
    ];
    for (suite, test, train) in cases {
        assert_eq!(suite.test_tasks(), test, "{suite} test split");
        // None: every other task trains.
        let train = train.unwrap_or_else(|| {
            (0..suite.info().num_tasks)
                .filter(|t| !test.contains(t))
                .collect()
        });
        assert_eq!(suite.train_tasks(), train, "{suite} train split");
        if suite != Suite::CheetahDir {
            assert!(
                train.iter().all(|t| !test.contains(t)),
                "{suite}: a task is in both splits"
            );
        }
    }
    assert_eq!(Suite::CheetahVel.train_tasks().len(), 35);
    assert_eq!(Suite::AntDir.train_tasks().len(), 45);
    assert_eq!(Suite::Reach.train_tasks().len(), 15);
}

#[test]
fn cheetah_and_ant_task_parameters() {
    assert_eq!(
        Suite::CheetahDir.task(0).unwrap(),
        TaskParams::Direction { dir: 1.0 }
    );
    assert_eq!(
        Suite::CheetahDir.task(1).unwrap(),
        TaskParams::Direction { dir: -1.0 }
    );
    for i in 0..40 {
        let TaskParams::Velocity { goal_vel } = Suite::CheetahVel.task(i).unwrap() else {
            panic!("cheetah-vel task {i}")
        };
        assert_close(
            &format!("goal_vel of task {i}"),
            goal_vel,
            0.075 * (i + 1) as f64,
            1e-12,
        );
    }
    let goal = |i| match Suite::CheetahVel.task(i).unwrap() {
        TaskParams::Velocity { goal_vel } => goal_vel,
        other => panic!("{other:?}"),
    };
    assert_close("first goal", goal(0), 0.075, 1e-15);
    assert_close("last goal", goal(39), 3.0, 1e-12);

    let mut last = -1.0;
    for suite in [Suite::AntDir, Suite::AntDirOod] {
        for i in 0..50 {
            let TaskParams::Angle { theta } = suite.task(i).unwrap() else {
                panic!("{suite} task {i}")
            };
            assert_close(
                &format!("{suite} theta of task {i}"),
                theta,
                2.0 * PI * i as f64 / 50.0,
                1e-12,
            );
            if suite == Suite::AntDir {
                assert!(theta > last, "the index grows with the angle");
                last = theta;
            }
        }
    }
    let theta = |i| match Suite::AntDir.task(i).unwrap() {
        TaskParams::Angle { theta } => theta,
        other => panic!("{other:?}"),
    };
    assert_eq!(theta(0), 0.0);
    assert_close("theta 25", theta(25), PI, 1e-15);
    assert_close("theta of task 12", theta(12), 0.48 * PI, 1e-15);
}

#[test]
fn reach_goals_are_fixed_and_inside_the_goal_box() {
    const LOW: [f64; 3] = [-0.1, 0.8, 0.05];
    const HIGH: [f64; 3] = [0.1, 0.9, 0.3];
    let first: Vec<TaskParams> = (0..50).map(|i| Suite::Reach.task(i).unwrap()).collect();
    let second: Vec<TaskParams> = (0..50).map(|i| Suite::Reach.task(i).unwrap()).collect();
    assert_eq!(first, second, "reach tasks are drawn from a fixed seed");
    let mut goals = Vec::new();
    for (i, params) in first.iter().enumerate() {
        let TaskParams::Goal { goal, object } = *params else {
            panic!("reach task {i}: {params:?}")
        };
        for k in 0..3 {
            assert!(
                LOW[k] <= goal[k] && goal[k] <= HIGH[k],
                "task {i}: goal[{k}] = {} outside [{}, {}]",
                goal[k],
                LOW[k],
                HIGH[k]
            );
        }
        // The object box (−0.1, 0.6, 0.02)–(0.1, 0.7, 0.02), as in Meta-World.
        assert!(
            (-0.1..=0.1).contains(&object[0])
                && (0.6..=0.7).contains(&object[1])
                && object[2] == 0.02,
            "task {i}: object {object:?}"
        );
        goals.push(goal);
    }
    for i in 0..goals.len() {
        for j in 0..i {
            assert_ne!(goals[i], goals[j], "tasks {i} and {j} share a goal");
        }
    }
    // The draws fill the box rather than bunching in a corner.
    for k in 0..3 {
        let (lo, hi) = goals.iter().fold((f64::MAX, f64::MIN), |(lo, hi), g| {
            (lo.min(g[k]), hi.max(g[k]))
        });
        assert!(
            hi - lo > 0.5 * (HIGH[k] - LOW[k]),
            "goal[{k}] only spans [{lo}, {hi}]"
        );
    }
}

#[test]
fn env_spec_describes_the_task() {
    for suite in Suite::ALL {
        let info = suite.info();
        let task = suite.test_tasks()[0];
        let env = Env::new(suite, task).unwrap();
        let spec = env.spec();
        assert_eq!(
            (
                spec.suite,
                spec.task,
                spec.obs_dim,
                spec.act_dim,
                spec.horizon
            ),
            (suite, task, info.obs_dim, info.act_dim, info.horizon)
        );
        assert_eq!(spec.params, suite.task(task).unwrap());
        assert_eq!(env.observation().len(), info.obs_dim);
    }
}

/// The spaces `pd env list --json` and the Minari export give: one bound
/// per dimension; the cheetah's and the ant's actions within their
/// actuators' control range, which is [−1, 1]; reach's observations, over
/// scripted and random episodes, within Meta-World's bounds.
#[test]
fn observation_and_action_spaces_fit_the_environments() {
    for suite in Suite::ALL {
        let info = suite.info();
        for (what, space, dim) in [
            ("observation", info.observation_space, info.obs_dim),
            ("action", info.action_space, info.act_dim),
        ] {
            assert_eq!(
                (space.low.len(), space.high.len()),
                (dim, dim),
                "{suite} {what}"
            );
            assert!(
                space.low.iter().zip(space.high).all(|(l, h)| l <= h),
                "{suite} {what}"
            );
        }
        assert!(info.action_space.low.iter().all(|&l| l == -1.0), "{suite}");
        assert!(info.action_space.high.iter().all(|&h| h == 1.0), "{suite}");
        if suite != Suite::Reach {
            let model = pd_sim::RobotModel::load(info.robot).unwrap();
            let ranges = model.mj.actuator_ctrlrange();
            assert_eq!(ranges.len(), info.act_dim, "{suite}");
            assert!(
                ranges.iter().all(|&r| r == [-1.0, 1.0]),
                "{suite}: {ranges:?}"
            );
        }
    }
    let info = Suite::Reach.info();
    let mut actions = common::Actions::new(5);
    for task in [0, 6, 20] {
        let mut env = Env::new(Suite::Reach, task).unwrap();
        let TaskParams::Goal { goal, .. } = env.spec().params else {
            panic!("reach tasks have goals")
        };
        for scripted in [true, false] {
            env.reset(task as u64);
            for _ in 0..info.horizon {
                let obs = env.observation();
                for (k, &v) in obs.iter().enumerate() {
                    let (low, high) = (
                        info.observation_space.low[k],
                        info.observation_space.high[k],
                    );
                    assert!(
                        (low..=high).contains(&v),
                        "reach task {task} obs[{k}] = {v}, outside [{low}, {high}]"
                    );
                }
                let action = if scripted {
                    pd_sim::reach_expert_action([obs[0], obs[1], obs[2]], goal).to_vec()
                } else {
                    actions.next(info.act_dim, 1.0)
                };
                env.step(&action).unwrap();
            }
        }
    }
}
