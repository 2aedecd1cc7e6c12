//! Guards that a `BatchEnv` is only a faster way to step the same
//! environments: observations, rewards, reward terms and flags bit-identical
//! to stepping each `Env` alone, whatever the chunking across threads.

mod common;

use common::Actions;
use pd_sim::{BatchEnv, Env, Suite};

/// Steps `tasks` of `suite` as one batch on `threads` threads and one by one,
/// from the same seeds with the same actions, for `steps` steps; resets an
/// environment (with its seed) wherever its episode ended. Returns how many
/// episodes terminated and how many were truncated.
fn assert_batch_matches_single(
    suite: Suite,
    tasks: &[usize],
    threads: usize,
    steps: usize,
    action_scale: f64,
) -> (usize, usize) {
    let info = suite.info();
    let (n, obs_dim, act_dim) = (tasks.len(), info.obs_dim, info.act_dim);
    let seeds: Vec<u64> = (0..n as u64).map(|i| 100 + 7 * i).collect();
    let mut batch = BatchEnv::with_threads(suite, tasks, threads).unwrap();
    assert_eq!(batch.threads(), threads.clamp(1, n));
    let mut singles: Vec<Env> = tasks.iter().map(|&t| Env::new(suite, t).unwrap()).collect();

    let mut batch_obs = vec![0.0; n * obs_dim];
    batch.reset(&seeds, &mut batch_obs).unwrap();
    for (i, env) in singles.iter_mut().enumerate() {
        assert_eq!(
            &batch_obs[i * obs_dim..(i + 1) * obs_dim],
            &env.reset(seeds[i])[..],
            "{suite}: env {i} after reset"
        );
        assert_eq!(
            batch.spec(i).task,
            tasks[i],
            "{suite}: env {i} is not task {}",
            tasks[i]
        );
    }

    let mut actions = Actions::new(suite as u64 + 1);
    let (mut terminated, mut truncated) = (0, 0);
    for step in 0..steps {
        let step_actions = actions.next(n * act_dim, action_scale);
        let outcomes = batch.step(&step_actions, &mut batch_obs).unwrap();
        assert_eq!(outcomes.len(), n);
        for (i, env) in singles.iter_mut().enumerate() {
            let single = env
                .step(&step_actions[i * act_dim..(i + 1) * act_dim])
                .unwrap();
            let what = format!("{suite} env {i} (task {}) step {step}", tasks[i]);
            assert_eq!(
                &batch_obs[i * obs_dim..(i + 1) * obs_dim],
                &single.obs[..],
                "{what}: observation"
            );
            assert_eq!(outcomes[i].reward, single.reward, "{what}: reward");
            assert_eq!(outcomes[i].terms, single.terms, "{what}: reward terms");
            assert_eq!(
                (outcomes[i].terminated, outcomes[i].truncated),
                (single.terminated, single.truncated),
                "{what}: flags"
            );
            if single.terminated || single.truncated {
                terminated += usize::from(single.terminated);
                truncated += usize::from(single.truncated);
                env.reset(seeds[i]);
                batch.with_env(i, |b| b.reset(seeds[i]));
            }
        }
    }
    for (i, env) in singles.iter().enumerate() {
        assert_eq!(
            batch.with_env(i, |b| b.state()),
            env.state(),
            "{suite} env {i}: final state"
        );
        assert_eq!(
            batch.with_env(i, |b| b.elapsed_steps()),
            env.elapsed_steps(),
            "{suite} env {i}"
        );
    }
    (terminated, truncated)
}

#[test]
fn cheetah_vel_batch_equals_single_stepping_through_truncation() {
    // 205 steps: every episode truncates at 200 and restarts.
    let ended = assert_batch_matches_single(Suite::CheetahVel, &[2, 7, 15, 23, 26], 2, 205, 1.0);
    assert_eq!(ended, (0, 5));
}

#[test]
fn ant_dir_batch_equals_single_stepping() {
    assert_batch_matches_single(Suite::AntDir, &[6, 17, 23, 30, 41], 2, 50, 1.0);
    // Uneven chunks (1, 2, 2) and a task repeated.
    assert_batch_matches_single(Suite::AntDirOod, &[1, 4, 41, 4, 8], 3, 30, 1.0);
}

#[test]
fn ant_terminations_inside_a_batch_match_single_stepping() {
    // Large random actions make ants flip; the loop resets them on both sides.
    let (terminated, truncated) =
        assert_batch_matches_single(Suite::AntDir, &[0, 12, 25], 2, 200, 1.0);
    assert!(
        terminated > 0,
        "no ant terminated, so termination inside a batch went unchecked ({truncated} truncated)"
    );
}

#[test]
fn reach_batch_equals_single_stepping() {
    assert_batch_matches_single(Suite::Reach, &[6, 9, 15], 2, 20, 1.0);
}

#[test]
fn one_thread_and_more_threads_than_tasks() {
    assert_batch_matches_single(Suite::CheetahDir, &[0, 1, 1], 1, 20, 1.0);
    assert_batch_matches_single(Suite::CheetahDir, &[1, 0], 8, 20, 1.0);
    assert_eq!(
        BatchEnv::with_threads(Suite::CheetahDir, &[0], 0)
            .unwrap()
            .threads(),
        1
    );
}

#[test]
fn with_env_reaches_each_environment_of_uneven_chunks() {
    // 7 tasks on 3 threads: chunks 0..2, 2..4, 4..7.
    let tasks = [39, 0, 21, 5, 17, 2, 30];
    let batch = BatchEnv::with_threads(Suite::CheetahVel, &tasks, 3).unwrap();
    assert_eq!(batch.len(), 7);
    assert!(!batch.is_empty());
    assert_eq!(batch.suite(), Suite::CheetahVel);
    for (i, &task) in tasks.iter().enumerate() {
        assert_eq!(batch.spec(i).task, task);
        assert_eq!(batch.with_env(i, |env| env.spec().task), task);
    }
}
