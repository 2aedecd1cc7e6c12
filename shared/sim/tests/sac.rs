//! The SAC expert's training: it runs, checkpoints, resumes, refuses a
//! checkpoint of other settings, and its policy files are checked on load.

use std::path::PathBuf;
use std::sync::Mutex;

use pd_sim::{Sac, SacConfig, SacEvent, SacPolicy, SimError, Suite};

fn tempdir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("pd-sac-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn tiny(total_steps: usize) -> SacConfig {
    SacConfig { total_steps, learning_starts: 100, batch_size: 16, hidden: 8, envs: 2, checkpoint_every: 150, eval_every: 150, ..SacConfig::new(Suite::AntDir) }
}

fn train(config: SacConfig, dir: &std::path::Path) -> (Result<PathBuf, SimError>, Vec<SacEvent>) {
    let events = Mutex::new(Vec::new());
    let result = Sac::train(config, dir, &|e| events.lock().unwrap().push(e));
    (result, events.into_inner().unwrap())
}

#[test]
fn a_tiny_run_trains_checkpoints_and_resumes() {
    let dir = tempdir("resume");
    let (policy, events) = train(tiny(150), &dir);
    let policy = policy.unwrap();
    assert!(events.iter().any(|e| matches!(e, SacEvent::Checkpoint { step: 150, .. })), "{events:?}");
    let evals: Vec<_> = events.iter().filter_map(|e| if let SacEvent::Eval { returns, .. } = e { Some(returns.clone()) } else { None }).collect();
    assert_eq!(evals.len(), 1);
    assert_eq!(evals[0].iter().map(|r| r.0).collect::<Vec<_>>(), Suite::AntDir.test_tasks());
    assert_eq!(SacPolicy::load(&policy, Suite::AntDir).unwrap().steps(), 150);

    let (policy, events) = train(tiny(300), &dir);
    assert!(matches!(events.first(), Some(SacEvent::Resumed { step: 150 })), "{events:?}");
    assert_eq!(SacPolicy::load(&policy.unwrap(), Suite::AntDirOod).unwrap().steps(), 300);

    let other = SacConfig { gamma: 0.9, ..tiny(450) };
    let err = train(other, &dir).0.unwrap_err();
    assert!(matches!(err, SimError::BadCheckpoint { .. }), "{err:?}");
    assert!(err.to_string().contains("other settings"), "{err}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_policy_file_is_checked_on_load() {
    let dir = tempdir("load");
    let missing = SacPolicy::load(&dir.join("none.safetensors"), Suite::AntDir).unwrap_err();
    assert!(matches!(missing, SimError::MissingExpert { suite: "ant-dir", .. }), "{missing:?}");
    assert!(missing.to_string().contains("pd expert train --suite ant-dir"), "{missing}");

    let path = train(tiny(120), &dir).0.unwrap();
    let err = SacPolicy::load(&path, Suite::CheetahVel).unwrap_err();
    assert!(err.to_string().contains("not one for cheetah-vel"), "{err}");

    // The cheetah's direction and velocity goals are one robot's but read
    // differently: a cheetah-dir policy does not serve cheetah-vel.
    let cheetah = train(SacConfig { suite: Suite::CheetahDir, ..tiny(120) }, &dir.join("cheetah-dir")).0.unwrap();
    assert_eq!(SacPolicy::load(&cheetah, Suite::CheetahDir).unwrap().steps(), 120);
    let err = SacPolicy::load(&cheetah, Suite::CheetahVel).unwrap_err();
    assert!(err.to_string().contains("a cheetah-dir policy, not one for cheetah-vel"), "{err}");

    let bytes = std::fs::read(&path).unwrap();
    let truncated = dir.join("truncated.safetensors");
    std::fs::write(&truncated, &bytes[..bytes.len() / 2]).unwrap();
    let err = SacPolicy::load(&truncated, Suite::AntDir).unwrap_err();
    assert!(matches!(err, SimError::BadCheckpoint { .. }), "{err:?}");
    assert!(err.to_string().contains("truncated.safetensors"), "{err}");
    std::fs::remove_dir_all(&dir).unwrap();
}
