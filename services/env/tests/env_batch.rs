//! EnvBatch without transport: episodes, seeds, reruns and bad actions.

use pd_env::{EnvBatch, EnvConfig, EnvError, Pacing};
use pd_protocol::{Message, ObservationBatch};
use pd_sim::Suite;

fn config(tasks: Vec<usize>, episodes: u32) -> EnvConfig {
    EnvConfig {
        suite: Suite::CheetahVel,
        tasks,
        episodes,
        seed: 9,
        completed: Vec::new(),
        threads: 1,
    }
}

/// Plays every episode with zero actions; the results in the order they ended.
fn play(env: &mut EnvBatch) -> Vec<pd_protocol::EpisodeResult> {
    let zeros = vec![0.0; env.len() * env.act_dim()];
    let mut results = Vec::new();
    while !env.is_finished() {
        env.step(&zeros, env.act_dim(), &mut results).unwrap();
    }
    results
}

#[test]
fn every_episode_ends_once_with_its_return_and_the_next_starts_flagged() {
    let mut env = EnvBatch::new(config(vec![2, 7], 2)).unwrap();
    let mut obs = Box::new(ObservationBatch::zeroed());
    env.write_observations(&mut obs).unwrap();
    assert_eq!((obs.num_envs(), obs.obs_dim(), obs.step()), (2, 20, 0));
    assert_eq!(obs.episode_start(0), Some(true));
    let zeros = vec![0.0; 12];
    let mut results = Vec::new();
    for _ in 0..200 {
        env.step(&zeros, 6, &mut results).unwrap();
    }
    env.write_observations(&mut obs).unwrap();
    assert_eq!(results.len(), 2, "both 200-step episodes ended");
    assert_eq!(
        (
            results[0].env,
            results[0].task,
            results[0].episode,
            results[0].length
        ),
        (0, 2, 0, 200)
    );
    assert_eq!(
        (obs.episode(1), obs.episode_start(1), obs.done(1)),
        (Some(1), Some(true), Some(true))
    );
    results.extend(play(&mut env));
    assert_eq!(results.len(), 4);
    assert_eq!(env.step_index(), 400);
}

#[test]
fn a_rerun_and_a_resumed_batch_replay_the_same_episodes() {
    let reference = play(&mut EnvBatch::new(config(vec![15], 2)).unwrap());
    let mut interrupted = EnvBatch::new(config(vec![15], 2)).unwrap();
    let mut results = Vec::new();
    for _ in 0..57 {
        interrupted.step(&[0.3; 6], 6, &mut results).unwrap();
    }
    assert_eq!(interrupted.restart_episodes(), vec![(0, 0)]);
    assert_eq!(play(&mut interrupted), reference);
    let resumed = play(
        &mut EnvBatch::new(EnvConfig {
            completed: vec![1],
            ..config(vec![15], 2)
        })
        .unwrap(),
    );
    assert_eq!(resumed, reference[1..]);
}

#[test]
fn bad_input_is_a_typed_error() {
    let mut env = EnvBatch::new(config(vec![2, 7], 1)).unwrap();
    let mut results = Vec::new();
    assert!(matches!(
        env.step(&[0.0; 6], 6, &mut results),
        Err(EnvError::ActionShape { envs: 2, .. })
    ));
    assert!(matches!(
        env.step(&[f32::NAN; 12], 6, &mut results),
        Err(EnvError::Sim(_))
    ));
    assert!(matches!(
        EnvBatch::new(config(vec![], 1)),
        Err(EnvError::BatchSize { envs: 0 })
    ));
    assert!(matches!(
        EnvBatch::new(config(vec![2], 0)),
        Err(EnvError::NoEpisodes)
    ));
    assert!(matches!(
        EnvBatch::new(EnvConfig {
            completed: vec![0, 0],
            ..config(vec![2], 1)
        }),
        Err(EnvError::Completed { got: 2, envs: 1 })
    ));
    assert_eq!(
        "realtime:20".parse::<Pacing>().unwrap(),
        Pacing::Realtime { hz: 20.0 }
    );
    assert!(matches!(
        "realtime:-1".parse::<Pacing>(),
        Err(EnvError::Pacing { .. })
    ));
    assert!(matches!(
        "fast".parse::<Pacing>(),
        Err(EnvError::Pacing { .. })
    ));
}

#[test]
fn rollout_frames_cover_every_step_of_every_counted_episode_the_last_one_included() {
    let mut env = EnvBatch::new(config(vec![2, 7], 2)).unwrap();
    assert!(
        env.rollout_frames().is_empty(),
        "no frames unless asked for"
    );
    env.record_rollout();
    let actions: Vec<f32> = (0..12).map(|j| 0.1 * j as f32 - 0.5).collect();
    let (mut results, mut frames) = (Vec::new(), Vec::new());
    while !env.is_finished() {
        env.step(&actions, 6, &mut results).unwrap();
        frames.extend(env.rollout_frames().iter().copied());
    }
    assert_eq!(
        frames.len(),
        2 * 2 * 200,
        "a frame per env, episode and step"
    );
    for result in &results {
        let mine: Vec<_> = frames
            .iter()
            .filter(|f| (f.env, f.episode) == (result.env, result.episode))
            .collect();
        assert_eq!(
            mine.iter().map(|f| f.step).collect::<Vec<_>>(),
            (1..=200).collect::<Vec<_>>(),
            "env {} episode {}",
            result.env,
            result.episode
        );
        let last = mine.last().unwrap();
        assert_eq!(
            last.return_so_far, result.episode_return,
            "the last frame carries the episode's return"
        );
        assert_eq!(
            last.action(),
            &actions[result.env as usize * 6..(result.env as usize + 1) * 6]
        );
        assert_eq!((last.task, last.num_bodies()), (result.task, 7));
    }
}

/// The wire ids are pd-protocol's, by name; they are still each suite's
/// position in `Suite::ALL`, so recordings made before the move read the same.
#[test]
fn every_suite_has_its_wire_id_and_results_carry_it() {
    for (position, suite) in Suite::ALL.iter().enumerate() {
        assert_eq!(
            pd_protocol::suite_wire_id(suite.name()),
            Ok(position as u32)
        );
    }
    let mut env = EnvBatch::new(EnvConfig {
        suite: Suite::AntDir,
        ..config(vec![0], 1)
    })
    .unwrap();
    let zeros = vec![0.0; env.act_dim()];
    let mut results = Vec::new();
    while results.is_empty() {
        env.step(&zeros, env.act_dim(), &mut results).unwrap();
    }
    assert_eq!(results[0].suite, 2);
}
