//! Prompt-DT segments on hand-built trajectories: windows, padding,
//! returns-to-go, normalisation, and the sampler's batches.

mod common;

use common::{episode, generator};
use pd_data::{
    DataError, Dataset, DatasetKey, PAD_ACTION, Quality, STD_FLOOR, SegmentConfig, SegmentSampler,
    Segments, StateStats, history_window, prompt_window, rtg_scale,
};
use pd_sim::Suite;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

const SUITE: Suite = Suite::CheetahVel;
const OBS: usize = 20;
const ACT: usize = 6;

/// A dataset of `lens` episodes; episode rewards are `reward_base + t`.
fn dataset(task: usize, quality: Quality, reward_base: f32, lens: &[usize]) -> Dataset {
    let episodes: Vec<_> = lens
        .iter()
        .map(|&len| episode(SUITE, len, reward_base, false, len == 200))
        .collect();
    Dataset::from_episodes(
        DatasetKey::new(SUITE, task, quality),
        generator(),
        0,
        &episodes,
    )
    .unwrap()
}

/// Statistics that leave states as they are.
fn identity_stats() -> StateStats {
    StateStats {
        suite: SUITE,
        mean: vec![0.0; OBS],
        std: vec![1.0; OBS],
    }
}

/// Σ_{u=from}^{to−1} (base + u), by formula.
fn reward_sum(base: f64, from: usize, to: usize) -> f64 {
    let (a, b) = (from as f64, to as f64);
    base * (b - a) + (b * (b - 1.0) - a * (a - 1.0)) / 2.0
}

fn close(a: f32, b: f64) -> bool {
    (f64::from(a) - b).abs() <= 1e-6 * b.abs().max(1.0)
}

#[test]
fn windows() {
    assert_eq!(prompt_window(200, 5), 194..199);
    assert_eq!(prompt_window(3, 5), 0..3);
    assert_eq!(prompt_window(6, 5), 0..5);
    assert_eq!(prompt_window(7, 5), 1..6);
    assert_eq!(history_window(100, 10, 20), 10..30);
    assert_eq!(history_window(50, 40, 20), 40..50);
    assert_eq!(history_window(3, 0, 20), 0..3);
    assert_eq!(pd_data::HISTORY_LEN, 20);
    assert_eq!(pd_data::PROMPT_LEN, 5);
}

#[test]
fn rtg_scales() {
    assert_eq!(rtg_scale(Suite::CheetahDir), 1000.0);
    for suite in [
        Suite::CheetahVel,
        Suite::AntDir,
        Suite::AntDirOod,
        Suite::Reach,
    ] {
        assert_eq!(rtg_scale(suite), 500.0);
    }
    let config = SegmentConfig::for_suite(Suite::CheetahDir);
    assert_eq!(
        (config.history_len, config.prompt_len, config.rtg_scale),
        (20, 5, 1000.0)
    );
}

#[test]
fn short_history_is_left_padded() {
    let data = dataset(0, Quality::Expert, 1.0, &[3]);
    let traj = data.episode(0).unwrap();
    let config = SegmentConfig::for_suite(SUITE);
    let segment = Segments::history(&traj, 0, &identity_stats(), &config).unwrap();
    assert_eq!(
        (segment.count, segment.len, segment.obs_dim, segment.act_dim),
        (1, 20, OBS, ACT)
    );

    for k in 0..17 {
        assert!(
            segment.states[k * OBS..(k + 1) * OBS]
                .iter()
                .all(|&s| s == 0.0),
            "state {k}"
        );
        assert!(
            segment.actions[k * ACT..(k + 1) * ACT]
                .iter()
                .all(|&a| a == PAD_ACTION && a == -10.0),
            "action {k}"
        );
        assert_eq!(
            (
                segment.rewards[k],
                segment.returns_to_go[k],
                segment.timesteps[k],
                segment.mask[k]
            ),
            (0.0, 0.0, 0, 0.0),
            "row {k}"
        );
    }
    // Rewards 1, 2, 3: returns-to-go 6, 5, 3, over cheetah-vel's 500.
    assert_eq!(&segment.timesteps[17..], &[0, 1, 2]);
    assert_eq!(&segment.mask[17..], &[1.0, 1.0, 1.0]);
    assert_eq!(&segment.rewards[17..], &[1.0, 2.0, 3.0]);
    for (k, expected) in (17..20).zip([6.0, 5.0, 3.0]) {
        assert!(
            close(segment.returns_to_go[k], expected / 500.0),
            "rtg {k}: {}",
            segment.returns_to_go[k]
        );
    }
    assert_eq!(&segment.states[17 * OBS..], traj.observations());
    assert_eq!(&segment.actions[17 * ACT..], traj.actions());
}

#[test]
fn history_returns_to_go_run_to_the_episode_end() {
    let data = dataset(0, Quality::Expert, 0.5, &[100]);
    let traj = data.episode(0).unwrap();
    let config = SegmentConfig::for_suite(SUITE);
    let segment = Segments::history(&traj, 10, &identity_stats(), &config).unwrap();
    assert!(segment.mask.iter().all(|&m| m == 1.0));
    for (k, t) in (10..30).enumerate() {
        assert_eq!(segment.timesteps[k], t as u32);
        let expected = reward_sum(0.5, t, 100) / 500.0;
        assert!(
            close(segment.returns_to_go[k], expected),
            "rtg at {t}: {} vs {expected}",
            segment.returns_to_go[k]
        );
        assert_eq!(segment.states[k * OBS + 7], t as f32 + 0.07);
    }

    // Near the end: 10 real steps, right-aligned after 10 padding steps.
    let segment = Segments::history(&traj, 90, &identity_stats(), &config).unwrap();
    assert_eq!(&segment.mask[..10], &[0.0; 10]);
    assert_eq!(&segment.mask[10..], &[1.0; 10]);
    assert_eq!(segment.timesteps[10..], (90..100).collect::<Vec<u32>>()[..]);
    assert!(close(segment.returns_to_go[19], 99.5 / 500.0));

    let error = Segments::history(&traj, 100, &identity_stats(), &config).unwrap_err();
    assert!(
        matches!(
            error,
            DataError::StartPastEnd {
                start: 100,
                len: 100
            }
        ),
        "{error:?}"
    );
}

#[test]
fn prompt_comes_from_the_tail() {
    let data = dataset(0, Quality::Expert, 2.0, &[200, 3]);
    let stats = identity_stats();

    let long = data.episode(0).unwrap();
    for suite in [Suite::CheetahVel, Suite::CheetahDir] {
        let config = SegmentConfig::for_suite(suite);
        let prompt = Segments::prompt(&long, &stats, &config).unwrap();
        assert_eq!(prompt.len, 5);
        assert_eq!(prompt.timesteps, vec![194, 195, 196, 197, 198]);
        assert_eq!(prompt.mask, vec![1.0; 5]);
        assert_eq!(prompt.rewards, vec![196.0, 197.0, 198.0, 199.0, 200.0]);
        for (k, t) in (194..199).enumerate() {
            // The return-to-go still counts step 199, which the prompt leaves out.
            let expected = reward_sum(2.0, t, 200) / f64::from(rtg_scale(suite));
            assert!(
                close(prompt.returns_to_go[k], expected),
                "{suite} rtg at {t}: {} vs {expected}",
                prompt.returns_to_go[k]
            );
        }
        assert_eq!(&prompt.states[..OBS], long.observation(194).unwrap());
        assert_eq!(&prompt.actions[4 * ACT..], long.action(198).unwrap());
    }

    let short = data.episode(1).unwrap();
    let prompt = Segments::prompt(&short, &stats, &SegmentConfig::for_suite(SUITE)).unwrap();
    assert_eq!(prompt.timesteps, vec![0, 0, 0, 1, 2]);
    assert_eq!(prompt.mask, vec![0.0, 0.0, 1.0, 1.0, 1.0]);
    assert_eq!(prompt.rewards, vec![0.0, 0.0, 2.0, 3.0, 4.0]);
    for (k, expected) in [0.0, 0.0, 9.0, 7.0, 4.0].into_iter().enumerate() {
        assert!(
            close(prompt.returns_to_go[k], expected / 500.0),
            "rtg {k}: {}",
            prompt.returns_to_go[k]
        );
    }
    assert!(prompt.states[..2 * OBS].iter().all(|&s| s == 0.0));
    assert!(prompt.actions[..2 * ACT].iter().all(|&a| a == -10.0));
    assert_eq!(&prompt.states[2 * OBS..], short.observations());
}

#[test]
fn state_statistics_by_hand() {
    // Observation (t, j) = t + j/100: over t ∈ {0,1,2} ∪ {0..4} ∪ {0,1} every
    // column has mean 1.4 + j/100 and variance 3.6 − 1.4² = 1.64.
    // Column 5 is made constant, as reach's zeroed goal slots are.
    let constant_column = |len: usize| {
        let mut e = episode(SUITE, len, 0.0, false, false);
        e.observations.chunks_mut(OBS).for_each(|row| row[5] = 7.0);
        e
    };
    let a = Dataset::from_episodes(
        DatasetKey::new(SUITE, 0, Quality::Expert),
        generator(),
        0,
        &[constant_column(3), constant_column(5)],
    )
    .unwrap();
    let b = Dataset::from_episodes(
        DatasetKey::new(SUITE, 1, Quality::Medium),
        generator(),
        0,
        &[constant_column(2)],
    )
    .unwrap();

    let stats = StateStats::from_datasets(&[&a, &b]).unwrap();
    assert_eq!(stats.suite, SUITE);
    let std = 1.64f64.sqrt();
    for j in (0..OBS).filter(|&j| j != 5) {
        assert!(
            close(stats.mean[j], 1.4 + j as f64 / 100.0),
            "mean {j}: {}",
            stats.mean[j]
        );
        assert!(close(stats.std[j], std), "std {j}: {}", stats.std[j]);
    }
    assert_eq!((stats.mean[5], stats.std[5]), (7.0, STD_FLOOR));

    let state: Vec<f32> = (0..OBS)
        .map(|j| if j == 5 { 7.0 } else { 3.0 + j as f32 / 100.0 })
        .collect();
    let normalised = stats.normalise(&state).unwrap();
    for j in (0..OBS).filter(|&j| j != 5) {
        assert!(
            close(normalised[j], (3.0 - 1.4) / std),
            "normalised {j}: {}",
            normalised[j]
        );
    }
    assert_eq!(normalised[5], 0.0);

    // Segments carry normalised states; padding stays 0 after normalisation.
    let segment = Segments::history(
        &a.episode(0).unwrap(),
        1,
        &stats,
        &SegmentConfig::for_suite(SUITE),
    )
    .unwrap();
    assert!(segment.states[..18 * OBS].iter().all(|&s| s == 0.0));
    let expected = stats
        .normalise(a.episode(0).unwrap().observation(1).unwrap())
        .unwrap();
    assert_eq!(&segment.states[18 * OBS..19 * OBS], &expected[..]);

    // Round trip through a checkpoint's JSON.
    let json = serde_json::to_string(&stats).unwrap();
    assert!(json.contains("\"suite\":\"cheetah-vel\""), "{json}");
    assert_eq!(serde_json::from_str::<StateStats>(&json).unwrap(), stats);

    let error = stats.normalise(&[0.0; 19]).unwrap_err();
    assert!(
        matches!(
            error,
            DataError::StateWidth {
                found: 19,
                expected: 20,
                ..
            }
        ),
        "{error:?}"
    );
    let ant = Dataset::from_episodes(
        DatasetKey::new(Suite::AntDir, 0, Quality::Expert),
        generator(),
        0,
        &[episode(Suite::AntDir, 2, 0.0, false, false)],
    )
    .unwrap();
    assert!(matches!(
        StateStats::from_datasets(&[&b, &ant]),
        Err(DataError::MixedSuites { .. })
    ));
    assert!(matches!(
        StateStats::from_datasets(&[]),
        Err(DataError::NoStates)
    ));
}

#[test]
fn batches_pair_history_and_prompt_of_one_task() {
    // History rewards start at 100·task, prompt rewards at 1000 + 100·task,
    // so each row says where its steps came from.
    let history = [
        dataset(0, Quality::Medium, 0.0, &[200, 30]),
        dataset(3, Quality::Medium, 300.0, &[12, 200]),
    ];
    let prompts = [
        dataset(0, Quality::Expert, 1000.0, &[200, 7]),
        dataset(3, Quality::Expert, 1300.0, &[3]),
    ];
    let stats = identity_stats();
    let config = SegmentConfig::for_suite(SUITE);
    let sampler = SegmentSampler::new(
        config,
        &stats,
        &[&history[0], &history[1]],
        &[&prompts[0], &prompts[1]],
    )
    .unwrap();
    assert_eq!(sampler.tasks(), vec![0, 3]);

    let batch = sampler.sample(64, &mut ChaCha8Rng::seed_from_u64(1));
    assert_eq!(batch.tasks.len(), 64);
    assert!(batch.tasks.contains(&0) && batch.tasks.contains(&3));
    let (h, p) = (&batch.history, &batch.prompt);
    assert_eq!((h.count, h.len, p.count, p.len), (64, 20, 64, 5));
    assert_eq!(
        (
            h.states.len(),
            h.actions.len(),
            h.rewards.len(),
            h.returns_to_go.len(),
            h.timesteps.len(),
            h.mask.len()
        ),
        (
            64 * 20 * OBS,
            64 * 20 * ACT,
            64 * 20,
            64 * 20,
            64 * 20,
            64 * 20
        )
    );
    assert_eq!(
        (p.states.len(), p.actions.len(), p.mask.len()),
        (64 * 5 * OBS, 64 * 5 * ACT, 64 * 5)
    );

    for (row, &task) in batch.tasks.iter().enumerate() {
        let history_base = 100.0 * task as f32;
        let steps = row * 20..(row + 1) * 20;
        let real: Vec<usize> = steps.clone().filter(|&k| h.mask[k] == 1.0).collect();
        assert!(!real.is_empty());
        // Padding first, then consecutive steps of one episode.
        assert!(
            steps
                .clone()
                .take(20 - real.len())
                .all(|k| h.mask[k] == 0.0)
        );
        let start = h.timesteps[real[0]];
        for (i, &k) in real.iter().enumerate() {
            let t = start + i as u32;
            assert_eq!(h.timesteps[k], t);
            assert_eq!(
                h.rewards[k],
                history_base + t as f32,
                "row {row} is not from task {task}'s history"
            );
            assert_eq!(h.states[k * OBS + 3], t as f32 + 0.03);
        }
        let prompt_rewards = &p.rewards[row * 5..(row + 1) * 5];
        let prompt_mask = &p.mask[row * 5..(row + 1) * 5];
        for (&r, &m) in prompt_rewards.iter().zip(prompt_mask) {
            assert!(
                m == 0.0 || (r >= 1000.0 + history_base && r < 1000.0 + history_base + 200.0),
                "row {row}: prompt reward {r} is not from task {task}'s prompts"
            );
        }
    }

    let only_three = sampler
        .sample_task(3, 16, &mut ChaCha8Rng::seed_from_u64(2))
        .unwrap();
    assert!(only_three.tasks.iter().all(|&t| t == 3));
    let error = sampler
        .sample_task(5, 16, &mut ChaCha8Rng::seed_from_u64(2))
        .unwrap_err();
    assert!(
        matches!(error, DataError::UnknownSamplerTask { task: 5, .. }),
        "{error:?}"
    );
    assert_eq!(
        error.to_string(),
        "the sampler has no data for cheetah-vel task 5; it has tasks [0, 3]"
    );
}

#[test]
fn episodes_are_drawn_by_length_and_starts_uniformly() {
    let data = dataset(0, Quality::Expert, 0.0, &[1, 199]);
    let stats = identity_stats();
    let sampler =
        SegmentSampler::new(SegmentConfig::for_suite(SUITE), &stats, &[&data], &[&data]).unwrap();
    let batch = sampler.sample(2000, &mut ChaCha8Rng::seed_from_u64(3));
    let mut starts = vec![0usize; 200];
    let mut short_episode = 0;
    for row in 0..2000 {
        let mask = &batch.history.mask[row * 20..(row + 1) * 20];
        let first = mask.iter().position(|&m| m == 1.0).unwrap();
        let start = batch.history.timesteps[row * 20 + first] as usize;
        let real = mask.iter().filter(|&&m| m == 1.0).count();
        if real == 1 && start == 0 {
            short_episode += 1;
        }
        starts[start] += 1;
    }
    // 1 step in 200 is the short episode's; the long one's 199 starts all come up.
    assert!(
        short_episode < 40,
        "the 1-step episode was drawn {short_episode} times in 2000"
    );
    assert!(
        starts[..199].iter().all(|&n| n > 0),
        "some start never came up: {starts:?}"
    );
}

/// With an episode-start share, that share of the segments begins at step 0
/// (the rest as before); share 0 is the plain sampler, draw for draw.
#[test]
fn an_episode_start_share_draws_that_share_from_step_zero() {
    let data = dataset(0, Quality::Expert, 0.0, &[200]);
    let stats = identity_stats();
    let plain = || {
        SegmentSampler::new(SegmentConfig::for_suite(SUITE), &stats, &[&data], &[&data]).unwrap()
    };
    let first_steps = |sampler: &SegmentSampler| {
        let batch = sampler.sample(2000, &mut ChaCha8Rng::seed_from_u64(5));
        (0..2000)
            .filter(|row| {
                batch.history.mask[row * 20] == 1.0 && batch.history.timesteps[row * 20] == 0
            })
            .count()
    };
    // Uniform starts over 200 steps put ~10 of 2000 at step 0; a share of 0.5 about 1000 more.
    let (none, half, all) = (
        first_steps(&plain()),
        first_steps(&plain().with_episode_starts(0.5).unwrap()),
        first_steps(&plain().with_episode_starts(1.0).unwrap()),
    );
    assert!(none < 40, "{none}");
    assert!((900..1100).contains(&half), "{half}");
    assert_eq!(all, 2000);
    let draw = |sampler: SegmentSampler| sampler.sample(16, &mut ChaCha8Rng::seed_from_u64(9));
    assert_eq!(
        draw(plain().with_episode_starts(0.0).unwrap()),
        draw(plain())
    );
    for bad in [-0.1, 1.5, f64::NAN] {
        assert!(
            matches!(
                plain().with_episode_starts(bad),
                Err(DataError::BadEpisodeStartShare { .. })
            ),
            "{bad}"
        );
    }
}

#[test]
fn per_task_batches_draw_as_many_pairs_from_every_task() {
    let datasets = [
        dataset(7, Quality::Expert, 0.0, &[50]),
        dataset(2, Quality::Expert, 100.0, &[40, 60]),
        dataset(15, Quality::Expert, 200.0, &[30]),
    ];
    let refs: Vec<&Dataset> = datasets.iter().collect();
    let stats = identity_stats();
    let sampler =
        SegmentSampler::new(SegmentConfig::for_suite(SUITE), &stats, &refs, &refs).unwrap();
    let batch = sampler.sample_per_task(3, &mut ChaCha8Rng::seed_from_u64(4));
    // In task order, three each.
    assert_eq!(batch.tasks, [2, 2, 2, 7, 7, 7, 15, 15, 15]);
    assert_eq!(batch.history.count, 9);
    // Each pair's history and prompt come from its own task's episodes
    // (rewards are base + t: the base tells the task).
    for (row, &task) in batch.tasks.iter().enumerate() {
        let base = match task {
            2 => 100.0,
            7 => 0.0,
            _ => 200.0,
        };
        let reward = batch.prompt.rewards[row * batch.prompt.len + batch.prompt.len - 1];
        assert!(
            (base..base + 60.0).contains(&reward),
            "task {task}: prompt reward {reward}"
        );
    }
}

#[test]
fn sampling_is_deterministic_for_a_seed() {
    let data = [
        dataset(0, Quality::Expert, 0.0, &[200, 50]),
        dataset(1, Quality::Expert, 100.0, &[80]),
    ];
    let stats = StateStats::from_datasets(&[&data[0], &data[1]]).unwrap();
    let sampler = SegmentSampler::new(
        SegmentConfig::for_suite(SUITE),
        &stats,
        &[&data[0], &data[1]],
        &[&data[0], &data[1]],
    )
    .unwrap();
    let draw = |seed| sampler.sample(32, &mut ChaCha8Rng::seed_from_u64(seed));
    assert_eq!(draw(7), draw(7));
    assert_ne!(draw(7), draw(8));
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let first = sampler.sample(32, &mut rng);
    assert_ne!(sampler.sample(32, &mut rng), first, "the rng must advance");
}

#[test]
fn sampler_refuses_bad_inputs() {
    let data = dataset(0, Quality::Expert, 0.0, &[10]);
    let other_task = dataset(1, Quality::Expert, 0.0, &[10]);
    let ant = Dataset::from_episodes(
        DatasetKey::new(Suite::AntDir, 0, Quality::Expert),
        generator(),
        0,
        &[episode(Suite::AntDir, 2, 0.0, false, false)],
    )
    .unwrap();
    let stats = identity_stats();
    let config = SegmentConfig::for_suite(SUITE);
    let error = |result: Result<SegmentSampler<'_>, DataError>| result.unwrap_err();

    assert!(matches!(
        error(SegmentSampler::new(config, &stats, &[], &[&data])),
        DataError::NoHistoryDatasets
    ));
    assert!(matches!(
        error(SegmentSampler::new(config, &stats, &[&data], &[&ant])),
        DataError::MixedSuites { .. }
    ));
    let dir_stats = StateStats {
        suite: Suite::CheetahDir,
        ..identity_stats()
    };
    assert!(matches!(
        error(SegmentSampler::new(config, &dir_stats, &[&data], &[&data])),
        DataError::MixedSuites { .. }
    ));
    let narrow_stats = StateStats {
        mean: vec![0.0; 19],
        ..identity_stats()
    };
    assert!(matches!(
        error(SegmentSampler::new(
            config,
            &narrow_stats,
            &[&data],
            &[&data]
        )),
        DataError::StateWidth { found: 19, .. }
    ));
    let no_prompt = error(SegmentSampler::new(
        config,
        &stats,
        &[&data, &other_task],
        &[&data],
    ));
    assert!(
        matches!(no_prompt, DataError::NoPromptEpisodes { task: 1, .. }),
        "{no_prompt:?}"
    );

    let zero_history = SegmentConfig {
        history_len: 0,
        ..config
    };
    assert!(matches!(
        error(SegmentSampler::new(
            zero_history,
            &stats,
            &[&data],
            &[&data]
        )),
        DataError::ZeroLength { .. }
    ));
    let zero_prompt = SegmentConfig {
        prompt_len: 0,
        ..config
    };
    assert!(matches!(
        Segments::prompt(&data.episode(0).unwrap(), &stats, &zero_prompt),
        Err(DataError::ZeroLength { .. })
    ));
    for scale in [0.0, -1.0, f32::NAN] {
        let bad_scale = SegmentConfig {
            rtg_scale: scale,
            ..config
        };
        assert!(matches!(
            error(SegmentSampler::new(bad_scale, &stats, &[&data], &[&data])),
            DataError::BadRtgScale { .. }
        ));
    }

    let ant_traj = ant.episode(0).unwrap();
    assert!(matches!(
        Segments::prompt(&ant_traj, &stats, &config),
        Err(DataError::StateWidth {
            found: 27,
            expected: 20,
            ..
        })
    ));
}
