//! The suite manifest: recording datasets, the atomic write, and the checks
//! on load.

mod common;

use std::fs;

use common::{episode, generator, sample_dataset, scratch_dir};
use pd_data::{
    DataError, Dataset, DatasetKey, FORMAT_VERSION, Quality, SuiteManifest, manifest_path,
};
use pd_sim::Suite;
use serde_json::json;

#[test]
fn record_write_and_load() {
    let dir = scratch_dir("manifest-round-trip");
    let suite = Suite::CheetahVel;
    let mut manifest = SuiteManifest::new(suite);
    let medium = Dataset::from_episodes(
        DatasetKey::new(suite, 0, Quality::Medium),
        generator(),
        2,
        &[episode(suite, 4, 1.0, false, false)],
    )
    .unwrap();
    manifest.record(&sample_dataset()).unwrap();
    manifest.record(&medium).unwrap();
    // Recording the same (task, quality) again replaces the entry.
    manifest.record(&sample_dataset()).unwrap();

    let files: Vec<(usize, Quality, &str)> = manifest
        .files
        .iter()
        .map(|e| (e.task, e.quality, e.file.as_str()))
        .collect();
    assert_eq!(
        files,
        vec![
            (0, Quality::Medium, "task000-medium.safetensors"),
            (3, Quality::Expert, "task003-expert.safetensors")
        ]
    );
    let entry = manifest.entry(0, Quality::Medium).unwrap();
    assert_eq!((entry.episodes, entry.mean_return), (1, 10.0));
    assert!(manifest.entry(0, Quality::Expert).is_none());

    let path = manifest.write(&dir).unwrap();
    assert_eq!(path, manifest_path(&dir, suite));
    assert!(path.ends_with("cheetah-vel/manifest.json"));
    assert_eq!(
        fs::read_dir(path.parent().unwrap()).unwrap().count(),
        1,
        "a temporary file was left behind"
    );
    assert_eq!(SuiteManifest::load(&dir, suite).unwrap(), manifest);

    let ant = Dataset::from_episodes(
        DatasetKey::new(Suite::AntDir, 0, Quality::Random),
        generator(),
        2,
        &[episode(Suite::AntDir, 2, 0.0, false, false)],
    )
    .unwrap();
    assert!(matches!(
        manifest.record(&ant),
        Err(DataError::MixedSuites { .. })
    ));
}

#[test]
fn load_refuses_bad_manifests() {
    let dir = scratch_dir("manifest-bad");
    let suite = Suite::CheetahVel;
    let error = SuiteManifest::load(&dir, suite).unwrap_err();
    assert!(
        matches!(error, DataError::MissingManifest { .. }),
        "{error:?}"
    );
    assert!(
        error.to_string().contains("pd collect --suite cheetah-vel"),
        "{error}"
    );

    let mut manifest = SuiteManifest::new(suite);
    manifest.record(&sample_dataset()).unwrap();
    let path = manifest.write(&dir).unwrap();
    let good: serde_json::Value =
        serde_json::from_str(&fs::read_to_string(&path).unwrap()).unwrap();
    let with = |edit: &dyn Fn(&mut serde_json::Value)| {
        let mut value = good.clone();
        edit(&mut value);
        fs::write(&path, value.to_string()).unwrap();
        SuiteManifest::load(&dir, suite).unwrap_err()
    };
    let reason = |error: DataError| match error {
        DataError::BadManifest { reason, .. } => reason,
        other => panic!("expected BadManifest, got {other:?}"),
    };

    fs::write(&path, "{ \"files\": [").unwrap();
    assert!(matches!(
        SuiteManifest::load(&dir, suite).unwrap_err(),
        DataError::BadManifest { .. }
    ));

    let error = with(&|v| v["format_version"] = json!(FORMAT_VERSION + 1));
    assert!(
        matches!(error, DataError::WrongVersion { found: 2, .. }),
        "{error:?}"
    );
    assert!(
        error
            .to_string()
            .ends_with("regenerate the suite with `pd collect --suite cheetah-vel`"),
        "{error}"
    );

    assert!(
        reason(with(&|v| v["suite"] = json!("ant-dir")))
            .contains("suite is ant-dir, expected cheetah-vel")
    );
    assert!(reason(with(&|v| v["files"][0]["task"] = json!(40))).contains("files[0].task is 40"));
    assert!(
        reason(with(&|v| v["files"][0]["file"] = json!("other.safetensors")))
            .contains("\"task003-expert.safetensors\"")
    );
    let duplicated = reason(with(&|v| {
        let entry = v["files"][0].clone();
        v["files"].as_array_mut().unwrap().push(entry);
    }));
    assert!(
        duplicated.contains("files[1] lists task 3 (expert) a second time"),
        "{duplicated}"
    );
    assert!(
        reason(with(&|v| {
            v["files"][0].as_object_mut().unwrap().remove("episodes");
        }))
        .contains("episodes")
    );
}
