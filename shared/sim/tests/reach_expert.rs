//! Guards the scripted reach expert: Meta-World's 5·(goal − hand) step, and
//! that it solves every one of the 50 reach tasks within 100 steps (the data
//! collection and the demo rely on it).

mod common;

use pd_sim::{
    Env, RewardTerms, Robot, RobotModel, ScriptedPolicy, Suite, TaskParams, reach_expert_action,
    run_episodes,
};

#[test]
fn expert_action_is_five_times_the_offset_clipped() {
    let a = reach_expert_action([0.0, 0.6, 0.2], [0.02, 0.9, 0.25]);
    common::assert_all_close("expert action", &a, &[0.1, 1.0, 0.25, 0.0], 1e-12);
    let a = reach_expert_action([0.1, 0.9, 0.3], [-0.1, 0.85, 0.05]);
    common::assert_all_close("expert action", &a, &[-1.0, -0.25, -1.0, 0.0], 1e-12);
}

#[test]
fn expert_succeeds_on_every_reach_task_within_100_steps() {
    let model = RobotModel::load(Robot::Sawyer).unwrap();
    let mut failures = Vec::new();
    for task in 0..Suite::Reach.info().num_tasks {
        let mut env = Env::with_model(model.clone(), Suite::Reach, task).unwrap();
        let TaskParams::Goal { goal, .. } = env.spec().params else {
            panic!("reach task {task}")
        };
        let mut obs = env.reset(0);
        let mut closest = f64::INFINITY;
        let first_success = (1..=100).find(|_| {
            let out = env
                .step(&reach_expert_action([obs[0], obs[1], obs[2]], goal))
                .unwrap();
            obs = out.obs;
            let RewardTerms::Reach {
                distance, success, ..
            } = out.terms
            else {
                panic!("{:?}", out.terms)
            };
            closest = closest.min(distance);
            success
        });
        if first_success.is_none() {
            failures.push(format!("task {task}: closest {closest:.4}"));
        }
    }
    assert!(
        failures.is_empty(),
        "the expert did not reach within 100 steps: {failures:?}"
    );
}

#[test]
fn run_episodes_reports_the_expert_successes() {
    let tasks = Suite::Reach.test_tasks();
    let results = run_episodes(Suite::Reach, &tasks, ScriptedPolicy::ReachExpert, 0).unwrap();
    assert_eq!(results.iter().map(|r| r.task).collect::<Vec<_>>(), tasks);
    for r in &results {
        assert_eq!(
            r.steps, 500,
            "task {}: a reach episode runs the whole horizon",
            r.task
        );
        assert_eq!(r.success, Some(true), "task {}", r.task);
        let first = r.first_success_step.unwrap();
        assert!(
            (1..=100).contains(&first),
            "task {}: first success at step {first}",
            r.task
        );
        // Inside the target radius the step earns 10; the return is at least
        // 10 for every step from the first success on, if the hand stays.
        assert!(
            r.episode_return > 10.0 * (500 - first) as f64 * 0.9,
            "task {}: return {}",
            r.task,
            r.episode_return
        );
        assert!(r.episode_return <= 5000.0);
    }
}

#[test]
fn run_episodes_with_random_actions_on_the_other_suites() {
    for suite in [Suite::CheetahVel, Suite::AntDir] {
        let tasks = suite.test_tasks();
        let a = run_episodes(suite, &tasks, ScriptedPolicy::Random { seed: 3 }, 1).unwrap();
        let b = run_episodes(suite, &tasks, ScriptedPolicy::Random { seed: 3 }, 1).unwrap();
        for (x, y) in a.iter().zip(&b) {
            assert_eq!(
                (x.task, x.steps, x.episode_return),
                (y.task, y.steps, y.episode_return),
                "{suite}: same seeds, same episodes"
            );
            assert!(x.steps >= 1 && x.steps <= 200);
            assert_eq!(x.success, None);
        }
        if suite == Suite::CheetahVel {
            assert!(
                a.iter().all(|r| r.steps == 200),
                "the cheetah never terminates"
            );
        }
    }
}
