//! The SAC expert's training: it runs, checkpoints, resumes, refuses a
//! checkpoint of other settings, and its policy files are checked on load.

use std::path::PathBuf;
use std::sync::Mutex;

use pd_experts::{ExpertError, Sac, SacConfig, SacEvent, SacPolicy};
use pd_sim::Suite;

fn tempdir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("pd-sac-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn tiny(total_steps: usize) -> SacConfig {
    SacConfig {
        total_steps,
        learning_starts: 100,
        batch_size: 16,
        hidden: 8,
        envs: 2,
        checkpoint_every: 150,
        eval_every: 150,
        ..SacConfig::new(Suite::AntDir)
    }
}

fn train(
    config: SacConfig,
    dir: &std::path::Path,
) -> (Result<PathBuf, ExpertError>, Vec<SacEvent>) {
    let events = Mutex::new(Vec::new());
    let result = Sac::train(config, dir, &|e| events.lock().unwrap().push(e));
    (result, events.into_inner().unwrap())
}

#[test]
fn a_tiny_run_trains_checkpoints_and_resumes() {
    let dir = tempdir("resume");
    let (policy, events) = train(tiny(150), &dir);
    let policy = policy.unwrap();
    assert!(
        events
            .iter()
            .any(|e| matches!(e, SacEvent::Checkpoint { step: 150, .. })),
        "{events:?}"
    );
    let evals: Vec<_> = events
        .iter()
        .filter_map(|e| {
            if let SacEvent::Eval { returns, .. } = e {
                Some(returns.clone())
            } else {
                None
            }
        })
        .collect();
    assert_eq!(evals.len(), 1);
    assert_eq!(
        evals[0].iter().map(|r| r.0).collect::<Vec<_>>(),
        Suite::AntDir.test_tasks()
    );
    assert_eq!(
        SacPolicy::load(&policy, Suite::AntDir).unwrap().steps(),
        150
    );

    let (policy, events) = train(tiny(300), &dir);
    assert!(
        matches!(events.first(), Some(SacEvent::Resumed { step: 150 })),
        "{events:?}"
    );
    assert_eq!(
        SacPolicy::load(&policy.unwrap(), Suite::AntDirOod)
            .unwrap()
            .steps(),
        300
    );

    let other = SacConfig {
        gamma: 0.9,
        ..tiny(450)
    };
    let err = train(other, &dir).0.unwrap_err();
    assert!(matches!(err, ExpertError::BadCheckpoint { .. }), "{err:?}");
    assert!(err.to_string().contains("other settings"), "{err}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_policy_file_is_checked_on_load() {
    let dir = tempdir("load");
    let missing = SacPolicy::load(&dir.join("none.safetensors"), Suite::AntDir).unwrap_err();
    assert!(
        matches!(
            missing,
            ExpertError::MissingExpert {
                suite: "ant-dir",
                ..
            }
        ),
        "{missing:?}"
    );
    assert!(
        missing
            .to_string()
            .contains("pd expert train --suite ant-dir"),
        "{missing}"
    );

    let path = train(tiny(120), &dir).0.unwrap();
    let err = SacPolicy::load(&path, Suite::CheetahVel).unwrap_err();
    assert!(err.to_string().contains("not one for cheetah-vel"), "{err}");

    // The cheetah's direction and velocity goals are one robot's but read
    // differently: a cheetah-dir policy does not serve cheetah-vel.
    let cheetah = train(
        SacConfig {
            suite: Suite::CheetahDir,
            ..tiny(120)
        },
        &dir.join("cheetah-dir"),
    )
    .0
    .unwrap();
    assert_eq!(
        SacPolicy::load(&cheetah, Suite::CheetahDir)
            .unwrap()
            .steps(),
        120
    );
    let err = SacPolicy::load(&cheetah, Suite::CheetahVel).unwrap_err();
    assert!(
        err.to_string()
            .contains("a cheetah-dir policy, not one for cheetah-vel"),
        "{err}"
    );

    let bytes = std::fs::read(&path).unwrap();
    let truncated = dir.join("truncated.safetensors");
    std::fs::write(&truncated, &bytes[..bytes.len() / 2]).unwrap();
    let err = SacPolicy::load(&truncated, Suite::AntDir).unwrap_err();
    assert!(matches!(err, ExpertError::BadCheckpoint { .. }), "{err:?}");
    assert!(err.to_string().contains("truncated.safetensors"), "{err}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_run_keeps_its_snapshots_and_installs_them_as_a_history() {
    let dir = tempdir("snapshots");
    let config = SacConfig {
        snapshot_every: 60,
        ..tiny(150)
    };
    train(config, &dir).0.unwrap();
    let found = pd_experts::snapshots(&dir.join("snapshots")).unwrap();
    // Every 60 steps, and the last step.
    assert_eq!(
        found.iter().map(|s| s.0).collect::<Vec<_>>(),
        [60, 120, 150]
    );
    for (step, path) in &found {
        assert_eq!(SacPolicy::load(path, Suite::AntDir).unwrap().steps(), *step);
    }

    let history = dir.join("history");
    std::fs::create_dir_all(&history).unwrap();
    std::fs::write(
        history.join("policy-0000999.safetensors"),
        b"an earlier run's",
    )
    .unwrap();
    assert_eq!(pd_experts::install_snapshots(&dir, &history).unwrap(), 3);
    let replay = pd_experts::ReplayHistory::from_folder(Suite::AntDir, &history).unwrap();
    // The random warm-up, then each snapshot; the earlier run's is gone.
    assert_eq!(replay.stages.len(), 4);
    assert_eq!(replay.stages[0], pd_experts::ReplayStage::Warmup);
    assert!(
        matches!(
            &replay.stages[3],
            pd_experts::ReplayStage::Snapshot { step: 150, .. }
        ),
        "{:?}",
        replay.stages
    );

    let empty = dir.join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let err = pd_experts::ReplayHistory::from_folder(Suite::AntDir, &empty).unwrap_err();
    assert!(matches!(err, ExpertError::MissingHistory { .. }), "{err:?}");
    assert!(
        err.to_string()
            .contains("pd expert train --suite <suite> --install"),
        "{err}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn replay_episodes_spread_evenly_over_the_history_ends_included() {
    let reach =
        pd_experts::ReplayHistory::from_folder(Suite::Reach, std::path::Path::new("unused"))
            .unwrap();
    assert_eq!(reach.stages.len(), 11);
    assert_eq!(
        reach.stages[0],
        pd_experts::ReplayStage::Scripted { random_share: 1.0 }
    );
    assert_eq!(
        reach.stages[10],
        pd_experts::ReplayStage::Scripted { random_share: 0.0 }
    );
    // round(e·10/(E−1)): the first episode the all-random stage, the last the expert.
    assert_eq!(
        (0..5).map(|e| reach.stage_of(e, 5)).collect::<Vec<_>>(),
        [0, 3, 5, 8, 10]
    );
    assert_eq!(
        (0..11).map(|e| reach.stage_of(e, 11)).collect::<Vec<_>>(),
        (0..11).collect::<Vec<_>>()
    );
    // Twice as many episodes as stages: two of each.
    assert!((0..11).all(|stage| (0..22).filter(|&e| reach.stage_of(e, 22) == stage).count() == 2));
    assert_eq!(reach.stage_of(0, 1), 10);
}
