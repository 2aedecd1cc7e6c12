//! EnvBatch without transport: episodes, seeds, reruns and bad actions.

use pd_env::{EnvBatch, EnvConfig, EnvError, Pacing};
use pd_protocol::{Message, ObservationBatch};
use pd_sim::Suite;

fn config(tasks: Vec<usize>, episodes: u32) -> EnvConfig {
    EnvConfig { suite: Suite::CheetahVel, tasks, episodes, seed: 9, completed: Vec::new(), threads: 1 }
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
    assert_eq!((results[0].env, results[0].task, results[0].episode, results[0].length), (0, 2, 0, 200));
    assert_eq!((obs.episode(1), obs.episode_start(1), obs.done(1)), (Some(1), Some(true), Some(true)));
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
    let resumed = play(&mut EnvBatch::new(EnvConfig { completed: vec![1], ..config(vec![15], 2) }).unwrap());
    assert_eq!(resumed, reference[1..]);
}

#[test]
fn bad_input_is_a_typed_error() {
    let mut env = EnvBatch::new(config(vec![2, 7], 1)).unwrap();
    let mut results = Vec::new();
    assert!(matches!(env.step(&[0.0; 6], 6, &mut results), Err(EnvError::ActionShape { envs: 2, .. })));
    assert!(matches!(env.step(&[f32::NAN; 12], 6, &mut results), Err(EnvError::Sim(_))));
    assert!(matches!(EnvBatch::new(config(vec![], 1)), Err(EnvError::BatchSize { envs: 0 })));
    assert!(matches!(EnvBatch::new(config(vec![2], 0)), Err(EnvError::NoEpisodes)));
    assert!(matches!(EnvBatch::new(EnvConfig { completed: vec![0, 0], ..config(vec![2], 1) }), Err(EnvError::Completed { got: 2, envs: 1 })));
    assert_eq!("realtime:20".parse::<Pacing>().unwrap(), Pacing::Realtime { hz: 20.0 });
    assert!(matches!("realtime:-1".parse::<Pacing>(), Err(EnvError::Pacing { .. })));
    assert!(matches!("fast".parse::<Pacing>(), Err(EnvError::Pacing { .. })));
}
