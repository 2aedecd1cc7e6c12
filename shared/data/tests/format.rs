//! Building a dataset from episodes, and the write → load round trip.

mod common;

use common::{episode, generator, sample_dataset, sample_key, scratch_dir};
use pd_data::{
    DataError, Dataset, DatasetKey, EpisodeProblem, FORMAT_VERSION, Quality, dataset_path,
};
use pd_sim::Suite;

#[test]
fn builder_lays_out_episodes_and_summarises_returns() {
    let dataset = sample_dataset();
    assert_eq!(dataset.num_steps(), 258);
    assert_eq!(dataset.num_episodes(), 3);
    assert_eq!(dataset.episode_ends(), &[200, 257, 258]);
    assert_eq!(dataset.observations().len(), 258 * 20);
    assert_eq!(dataset.actions().len(), 258 * 6);

    // Flags only on the last step of each episode, as the episode ended.
    let ones = |flags: &[u8]| {
        flags
            .iter()
            .enumerate()
            .filter(|(_, f)| **f == 1)
            .map(|(i, _)| i)
            .collect::<Vec<_>>()
    };
    assert_eq!(ones(dataset.terminals()), vec![256]);
    assert_eq!(ones(dataset.timeouts()), vec![199]);

    // Returns by hand: Σ (base + t) = T·base + T(T−1)/2.
    let expected = [200.0 * 0.5 + 199.0 * 100.0, 57.0 * -2.0 + 57.0 * 28.0, 3.0];
    let returns = &dataset.metadata().returns;
    assert_eq!(returns.per_episode, expected);
    let mean = expected.iter().sum::<f64>() / 3.0;
    let std = (expected.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / 3.0).sqrt();
    assert!((returns.mean - mean).abs() < 1e-9 && (returns.std - std).abs() < 1e-9);
    assert_eq!((returns.min, returns.max), (3.0, 20000.0));

    let metadata = dataset.metadata();
    assert_eq!(metadata.format_version, FORMAT_VERSION);
    assert_eq!(
        metadata.task_params,
        serde_json::json!({ "kind": "velocity", "goal_vel": 0.075 * 4.0 })
    );
    assert_eq!((metadata.seed, metadata.episodes), (17, 3));

    let second = dataset.episode(1).unwrap();
    assert_eq!(second.len(), 57);
    assert_eq!(second.observation(0).unwrap()[1], 0.01);
    assert_eq!(second.rewards()[56], -2.0 + 56.0);
    assert!(dataset.episode(3).is_none());
    assert_eq!(
        dataset.episodes().map(|e| e.len()).collect::<Vec<_>>(),
        vec![200, 57, 1]
    );
}

#[test]
fn round_trip_gives_identical_arrays_and_metadata() {
    let dir = scratch_dir("round-trip");
    let dataset = sample_dataset();
    let path = dataset_path(&dir, sample_key());
    assert!(
        path.ends_with("cheetah-vel/task003-expert.safetensors"),
        "{}",
        path.display()
    );
    dataset.write(&path).unwrap();

    let loaded = Dataset::load(&path, Some(sample_key())).unwrap();
    assert_eq!(loaded, dataset);
    assert_eq!(loaded.observations(), dataset.observations());
    assert_eq!(loaded.metadata(), dataset.metadata());
    // Without an expectation it loads the same.
    assert_eq!(Dataset::load(&path, None).unwrap(), dataset);

    // Overwriting replaces it whole.
    let suite = Suite::CheetahVel;
    let other = Dataset::from_episodes(
        sample_key(),
        generator(),
        18,
        &[episode(suite, 5, 1.0, false, false)],
    )
    .unwrap();
    other.write(&path).unwrap();
    assert_eq!(Dataset::load(&path, Some(sample_key())).unwrap(), other);
}

#[test]
fn round_trip_on_every_suite() {
    let dir = scratch_dir("every-suite");
    for suite in Suite::ALL {
        let key = DatasetKey::new(suite, 1, Quality::Random);
        let horizon = suite.info().horizon;
        let episodes = [
            episode(suite, horizon, 0.0, false, true),
            episode(suite, 10, 1.0, true, false),
        ];
        let dataset = Dataset::from_episodes(key, generator(), 1, &episodes).unwrap();
        let path = dataset_path(&dir, key);
        dataset.write(&path).unwrap();
        assert_eq!(Dataset::load(&path, Some(key)).unwrap(), dataset, "{suite}");
    }
}

#[test]
fn builder_refuses_bad_episodes() {
    let suite = Suite::CheetahVel;
    let key = sample_key();
    let build = |episodes: &[pd_data::Episode]| {
        Dataset::from_episodes(key, generator(), 0, episodes).unwrap_err()
    };
    let problem = |error: DataError| match error {
        DataError::InvalidEpisode {
            episode, problem, ..
        } => (episode, problem),
        other => panic!("expected InvalidEpisode, got {other:?}"),
    };

    let good = episode(suite, 4, 0.0, false, false);
    assert!(matches!(build(&[]), DataError::NoEpisodes { .. }));
    assert_eq!(
        problem(build(&[good.clone(), episode(suite, 0, 0.0, false, false)])),
        (1, EpisodeProblem::Empty)
    );
    assert_eq!(
        problem(build(&[episode(suite, 201, 0.0, false, true)])),
        (
            0,
            EpisodeProblem::LongerThanHorizon {
                len: 201,
                horizon: 200
            }
        )
    );

    let mut narrow = good.clone();
    narrow.observations.pop();
    assert_eq!(
        problem(build(&[narrow])),
        (
            0,
            EpisodeProblem::WrongSize {
                field: "observations",
                found: 79,
                steps: 4,
                width: 20
            }
        )
    );
    let mut short_actions = good.clone();
    short_actions.actions.truncate(6);
    assert_eq!(
        problem(build(&[short_actions])),
        (
            0,
            EpisodeProblem::WrongSize {
                field: "actions",
                found: 6,
                steps: 4,
                width: 6
            }
        )
    );

    let mut nan = good.clone();
    nan.observations[2 * 20 + 7] = f32::NAN;
    let (index, found) = problem(build(&[good.clone(), nan]));
    assert_eq!(index, 1);
    assert!(
        matches!(found, EpisodeProblem::NonFinite { field: "observations", step: 2, column: Some(7), value } if value.is_nan())
    );
    let mut infinite = good.clone();
    infinite.rewards[3] = f32::INFINITY;
    assert_eq!(
        problem(build(&[infinite])),
        (
            0,
            EpisodeProblem::NonFinite {
                field: "rewards",
                step: 3,
                column: None,
                value: f32::INFINITY
            }
        )
    );

    let message = build(&[episode(suite, 201, 0.0, false, true)]).to_string();
    assert_eq!(
        message,
        "cheetah-vel task 3 (expert): episode 0: it has 201 steps, more than the suite's horizon 200"
    );

    let no_task = Dataset::from_episodes(
        DatasetKey::new(suite, 40, Quality::Expert),
        generator(),
        0,
        &[good],
    )
    .unwrap_err();
    assert!(
        matches!(
            no_task,
            DataError::Sim(pd_sim::SimError::UnknownTask { index: 40, .. })
        ),
        "{no_task:?}"
    );
}

#[test]
fn quality_names() {
    for quality in Quality::ALL.into_iter().chain([Quality::Replay]) {
        assert_eq!(quality.to_string().parse::<Quality>().unwrap(), quality);
        assert_eq!(
            serde_json::to_value(quality).unwrap(),
            serde_json::Value::String(quality.to_string())
        );
    }
    let error = "great".parse::<Quality>().unwrap_err();
    assert_eq!(
        error.to_string(),
        "unknown dataset quality 'great': expected expert, medium, random or replay"
    );
    assert_eq!(
        sample_key().collect_command(),
        "pd collect --suite cheetah-vel --tasks 3 --quality expert"
    );
    assert_eq!(
        pd_data::dataset_file_name(41, Quality::Medium),
        "task041-medium.safetensors"
    );
}
