//! Every way a dataset file can be wrong gives its own error variant, and a
//! message that names the file, the field, and the command to regenerate it.

mod common;

use std::fs;
use std::path::Path;

use common::{RawFile, RawTensor, corrupted, sample_dataset, sample_key, scratch_dir};
use pd_data::{DataError, Dataset, DatasetKey, Quality, dataset_path};
use pd_sim::Suite;
use safetensors::Dtype;
use serde_json::json;

const REGENERATE: &str =
    "regenerate it with `pd collect --suite cheetah-vel --tasks 3 --quality expert`";

/// Loads `path` expecting the sample key, checks the error's message names
/// the file, every one of `words` and the regenerate command, and returns it.
fn load_error(path: &Path, words: &[&str]) -> DataError {
    let error = Dataset::load(path, Some(sample_key())).expect_err("the corrupt file loaded");
    let message = error.to_string();
    assert!(
        message.contains(&path.display().to_string()),
        "message does not name the file: {message}"
    );
    for word in words {
        assert!(
            message.contains(word),
            "message does not say {word:?}: {message}"
        );
    }
    assert!(
        message.ends_with(REGENERATE),
        "message does not say what to run: {message}"
    );
    error
}

fn edit_f32(tensor: &mut RawTensor, index: usize, value: f32) {
    tensor.bytes[index * 4..index * 4 + 4].copy_from_slice(&value.to_le_bytes());
}

fn set_i64s(tensor: &mut RawTensor, values: &[i64]) {
    tensor.shape = vec![values.len()];
    tensor.bytes = values.iter().flat_map(|v| v.to_le_bytes()).collect();
}

#[test]
fn missing_file() {
    let dir = scratch_dir("missing-file");
    let path = dataset_path(&dir, sample_key());
    // Without an expectation, the advice comes from the path's layout.
    let error = Dataset::load(&path, None).unwrap_err();
    assert!(matches!(error, DataError::MissingFile { .. }), "{error:?}");
    assert!(error.to_string().ends_with(REGENERATE), "{error}");
}

#[test]
fn truncated_file() {
    let dir = scratch_dir("truncated");
    let path = dataset_path(&dir, sample_key());
    sample_dataset().write(&path).unwrap();
    let bytes = fs::read(&path).unwrap();
    let full = bytes.len();
    fs::write(&path, &bytes[..full / 2]).unwrap();
    let error = load_error(
        &path,
        &[
            "cut short",
            &format!("{} bytes", full / 2),
            &format!("at least {full}"),
        ],
    );
    assert!(
        matches!(error, DataError::Truncated { found_bytes, needed_bytes, .. } if found_bytes == (full / 2) as u64 && needed_bytes == full as u64)
    );

    // Cut inside the header, and before the header's length.
    fs::write(&path, &bytes[..40]).unwrap();
    assert!(matches!(
        load_error(&path, &["cut short"]),
        DataError::Truncated {
            found_bytes: 40,
            ..
        }
    ));
    fs::write(&path, &bytes[..3]).unwrap();
    assert!(matches!(
        load_error(&path, &["at least 8"]),
        DataError::Truncated {
            found_bytes: 3,
            needed_bytes: 8,
            ..
        }
    ));
}

#[test]
fn not_safetensors() {
    let dir = scratch_dir("not-safetensors");
    let path = dataset_path(&dir, sample_key());
    sample_dataset().write(&path).unwrap();
    let mut bytes = fs::read(&path).unwrap();
    bytes[8] = b'x'; // the header's opening brace
    fs::write(&path, &bytes).unwrap();
    assert!(matches!(
        load_error(&path, &["header does not parse"]),
        DataError::NotSafetensors { .. }
    ));

    // Not a safetensors file at all: its "header length" is absurd.
    let text = dir.join("notes.safetensors");
    fs::write(&text, "these are my notes, not a dataset").unwrap();
    let error = Dataset::load(&text, Some(sample_key())).unwrap_err();
    assert!(
        matches!(error, DataError::NotSafetensors { .. }),
        "{error:?}"
    );
    assert!(
        error.to_string().contains("over safetensors' limit"),
        "{error}"
    );

    bytes[8] = b'{';
    bytes.extend_from_slice(&[0; 5]);
    fs::write(&path, &bytes).unwrap();
    assert!(matches!(
        load_error(&path, &["5 bytes follow the last tensor"]),
        DataError::NotSafetensors { .. }
    ));
}

#[test]
fn missing_and_unexpected_tensors() {
    let dir = scratch_dir("tensor-names");
    let path = corrupted(&dir, |raw| {
        raw.tensors.remove("timeouts");
    });
    assert!(matches!(
        load_error(&path, &["`timeouts`", "missing"]),
        DataError::MissingTensor {
            name: "timeouts",
            ..
        }
    ));

    let path = corrupted(&dir, |raw| {
        let extra = raw.tensors["rewards"].clone();
        raw.tensors.insert("next_observations".to_string(), extra);
    });
    let error = load_error(&path, &["unexpected tensor `next_observations`"]);
    assert!(
        matches!(error, DataError::UnexpectedTensor { ref name, .. } if name == "next_observations")
    );
}

#[test]
fn wrong_dtype() {
    let dir = scratch_dir("dtype");
    let path = corrupted(&dir, |raw| {
        let rewards = raw.tensor("rewards");
        let values: Vec<f64> = rewards
            .bytes
            .chunks_exact(4)
            .map(|c| f64::from(f32::from_le_bytes(c.try_into().unwrap())))
            .collect();
        rewards.dtype = Dtype::F64;
        rewards.bytes = values.iter().flat_map(|v| v.to_le_bytes()).collect();
    });
    let error = load_error(&path, &["`rewards`", "dtype F64", "expected F32"]);
    assert!(
        matches!(error, DataError::WrongDtype { tensor: "rewards", ref found, expected: "F32", .. } if found == "F64")
    );

    let path = corrupted(&dir, |raw| {
        let ends = raw.tensor("episode_ends");
        let values: Vec<i32> = ends
            .bytes
            .chunks_exact(8)
            .map(|c| i64::from_le_bytes(c.try_into().unwrap()) as i32)
            .collect();
        ends.dtype = Dtype::I32;
        ends.bytes = values.iter().flat_map(|v| v.to_le_bytes()).collect();
    });
    assert!(matches!(
        load_error(&path, &["`episode_ends`", "I32"]),
        DataError::WrongDtype {
            tensor: "episode_ends",
            expected: "I64",
            ..
        }
    ));
}

#[test]
fn wrong_shape() {
    let dir = scratch_dir("shape");
    // The same bytes seen as 10 columns instead of cheetah-vel's 20.
    let path = corrupted(&dir, |raw| raw.tensor("observations").shape = vec![516, 10]);
    let error = load_error(
        &path,
        &["`observations`", "[516, 10]", "[258, 20]", "obs_dim"],
    );
    assert!(
        matches!(error, DataError::WrongShape { tensor: "observations", ref found, .. } if found == &[516, 10])
    );

    // One action row fewer than there are steps.
    let path = corrupted(&dir, |raw| {
        let actions = raw.tensor("actions");
        actions.shape = vec![257, 6];
        actions.bytes.truncate(257 * 6 * 4);
    });
    assert!(matches!(
        load_error(&path, &["`actions`", "[257, 6]", "[258, 6]"]),
        DataError::WrongShape {
            tensor: "actions",
            ..
        }
    ));

    let path = corrupted(&dir, |raw| raw.tensor("rewards").shape = vec![258, 1]);
    assert!(matches!(
        load_error(&path, &["`rewards`", "[258, 1]"]),
        DataError::WrongShape {
            tensor: "rewards",
            ..
        }
    ));

    let path = corrupted(&dir, |raw| set_i64s(raw.tensor("episode_ends"), &[]));
    assert!(matches!(
        load_error(&path, &["`episode_ends`", "at least one episode"]),
        DataError::WrongShape {
            tensor: "episode_ends",
            ..
        }
    ));
}

#[test]
fn non_finite_values() {
    let dir = scratch_dir("non-finite");
    let path = corrupted(&dir, |raw| {
        edit_f32(raw.tensor("observations"), 5 * 20 + 3, f32::NAN)
    });
    let error = load_error(&path, &["observations[5][3] is NaN", "finite"]);
    assert!(
        matches!(error, DataError::NonFiniteValue { tensor: "observations", step: 5, column: Some(3), value, .. } if value.is_nan())
    );

    let path = corrupted(&dir, |raw| {
        edit_f32(raw.tensor("actions"), 257 * 6 + 5, f32::NEG_INFINITY)
    });
    assert!(matches!(
        load_error(&path, &["actions[257][5] is -inf"]),
        DataError::NonFiniteValue {
            tensor: "actions",
            step: 257,
            column: Some(5),
            ..
        }
    ));

    let path = corrupted(&dir, |raw| {
        edit_f32(raw.tensor("rewards"), 100, f32::INFINITY)
    });
    assert!(matches!(
        load_error(&path, &["rewards[100] is inf"]),
        DataError::NonFiniteValue {
            tensor: "rewards",
            step: 100,
            column: None,
            ..
        }
    ));
}

#[test]
fn bad_episode_ends() {
    let dir = scratch_dir("episode-ends");
    let path = corrupted(&dir, |raw| {
        set_i64s(raw.tensor("episode_ends"), &[200, 200, 258])
    });
    let error = load_error(
        &path,
        &["episode_ends[1] is 200", "more than episode_ends[0] = 200"],
    );
    assert!(matches!(
        error,
        DataError::BadEpisodeEnds {
            index: 1,
            found: 200,
            ..
        }
    ));

    let path = corrupted(&dir, |raw| {
        set_i64s(raw.tensor("episode_ends"), &[0, 57, 258])
    });
    assert!(matches!(
        load_error(&path, &["episode_ends[0] is 0", "at least 1"]),
        DataError::BadEpisodeEnds {
            index: 0,
            found: 0,
            ..
        }
    ));

    let path = corrupted(&dir, |raw| {
        set_i64s(raw.tensor("episode_ends"), &[200, 257, 300])
    });
    assert!(matches!(
        load_error(&path, &["episode_ends[2] is 300", "at most N = 258"]),
        DataError::BadEpisodeEnds {
            index: 2,
            found: 300,
            ..
        }
    ));

    let path = corrupted(&dir, |raw| {
        set_i64s(raw.tensor("episode_ends"), &[200, 257])
    });
    assert!(matches!(
        load_error(&path, &["episode_ends[1] is 257", "N = 258"]),
        DataError::BadEpisodeEnds {
            index: 1,
            found: 257,
            ..
        }
    ));

    let path = corrupted(&dir, |raw| {
        set_i64s(raw.tensor("episode_ends"), &[-3, 200, 258])
    });
    assert!(matches!(
        load_error(&path, &["episode_ends[0] is -3"]),
        DataError::BadEpisodeEnds {
            index: 0,
            found: -3,
            ..
        }
    ));
}

#[test]
fn episode_longer_than_horizon() {
    let dir = scratch_dir("too-long");
    // Episodes 0 and 1 merged: 257 steps, over cheetah-vel's 200.
    let path = corrupted(&dir, |raw| {
        set_i64s(raw.tensor("episode_ends"), &[257, 258]);
        raw.tensor("timeouts").bytes[199] = 0;
    });
    let error = load_error(&path, &["episode 0 has 257 steps", "horizon 200"]);
    assert!(matches!(
        error,
        DataError::EpisodeTooLong {
            episode: 0,
            len: 257,
            horizon: 200,
            ..
        }
    ));
}

#[test]
fn bad_flags() {
    let dir = scratch_dir("flags");
    let path = corrupted(&dir, |raw| raw.tensor("terminals").bytes[10] = 2);
    assert!(matches!(
        load_error(&path, &["terminals[10] is 2", "0 or 1"]),
        DataError::BadFlag {
            tensor: "terminals",
            step: 10,
            found: 2,
            ..
        }
    ));

    let path = corrupted(&dir, |raw| raw.tensor("timeouts").bytes[210] = 1);
    let error = load_error(
        &path,
        &["timeouts[210] is 1 inside episode 1", "last step 256"],
    );
    assert!(matches!(
        error,
        DataError::FlagBeforeEpisodeEnd {
            tensor: "timeouts",
            step: 210,
            episode: 1,
            last_step: 256,
            ..
        }
    ));
}

#[test]
fn missing_metadata() {
    let dir = scratch_dir("missing-metadata");
    let path = corrupted(&dir, |raw| raw.metadata = None);
    assert!(matches!(
        load_error(&path, &["__metadata__", "\"pd\""]),
        DataError::MissingMetadata { .. }
    ));

    let path = corrupted(&dir, |raw| {
        let json = raw.metadata.as_mut().unwrap().remove("pd").unwrap();
        raw.metadata
            .as_mut()
            .unwrap()
            .insert("format".to_string(), json);
    });
    assert!(matches!(
        load_error(&path, &["\"pd\""]),
        DataError::MissingMetadata { .. }
    ));
}

#[test]
fn bad_metadata_json() {
    let dir = scratch_dir("bad-metadata");
    let path = corrupted(&dir, |raw| {
        raw.metadata.as_mut().unwrap().insert(
            "pd".to_string(),
            "{\"format_version\": 1, \"suite\": ".to_string(),
        );
    });
    assert!(matches!(
        load_error(&path, &["not valid dataset JSON", "EOF"]),
        DataError::BadMetadataJson { .. }
    ));

    let path = corrupted(&dir, |raw| {
        let mut meta = raw.pd_metadata();
        meta.as_object_mut().unwrap().remove("seed");
        raw.set_pd_metadata(&meta);
    });
    assert!(matches!(
        load_error(&path, &["missing field `seed`"]),
        DataError::BadMetadataJson { .. }
    ));

    let path = corrupted(&dir, |raw| {
        let mut meta = raw.pd_metadata();
        meta["quality"] = json!("superb");
        raw.set_pd_metadata(&meta);
    });
    assert!(matches!(
        load_error(&path, &["superb"]),
        DataError::BadMetadataJson { .. }
    ));

    let path = corrupted(&dir, |raw| {
        let mut meta = raw.pd_metadata();
        meta["suite"] = json!("cheetah-run");
        raw.set_pd_metadata(&meta);
    });
    assert!(matches!(
        load_error(&path, &["unknown variant `cheetah-run`"]),
        DataError::BadMetadataJson { .. }
    ));

    let path = corrupted(&dir, |raw| {
        let mut meta = raw.pd_metadata();
        meta.as_object_mut().unwrap().remove("format_version");
        raw.set_pd_metadata(&meta);
    });
    assert!(matches!(
        load_error(&path, &["`format_version`"]),
        DataError::BadMetadataJson { .. }
    ));
}

#[test]
fn wrong_format_version() {
    let dir = scratch_dir("version");
    let path = corrupted(&dir, |raw| {
        let mut meta = raw.pd_metadata();
        meta["format_version"] = json!(2);
        // A newer version may lay out the rest differently: it must still be
        // reported as a version problem.
        meta.as_object_mut().unwrap().remove("returns");
        raw.set_pd_metadata(&meta);
    });
    let error = load_error(&path, &["format_version is 2", "reads version 1"]);
    assert!(matches!(
        error,
        DataError::WrongVersion {
            found: 2,
            supported: 1,
            ..
        }
    ));
}

#[test]
fn not_the_expected_dataset() {
    let dir = scratch_dir("not-expected");
    let path = dataset_path(&dir, sample_key());
    sample_dataset().write(&path).unwrap();
    for (expected, field) in [
        (
            DatasetKey::new(Suite::CheetahDir, 3, Quality::Expert),
            "suite",
        ),
        (
            DatasetKey::new(Suite::CheetahVel, 4, Quality::Expert),
            "task",
        ),
        (
            DatasetKey::new(Suite::CheetahVel, 3, Quality::Random),
            "quality",
        ),
    ] {
        let error = Dataset::load(&path, Some(expected)).unwrap_err();
        assert!(
            matches!(error, DataError::NotExpectedDataset { field: f, .. } if f == field),
            "{error:?}"
        );
        let message = error.to_string();
        assert!(
            message.contains(&format!("metadata {field} is")),
            "{message}"
        );
        assert!(
            message.ends_with(&format!(
                "regenerate it with `{}`",
                expected.collect_command()
            )),
            "{message}"
        );
    }
}

#[test]
fn metadata_disagrees_with_suite() {
    let dir = scratch_dir("task-params");
    let path = corrupted(&dir, |raw| {
        let mut meta = raw.pd_metadata();
        meta["task_params"]["goal_vel"] = json!(1.5);
        raw.set_pd_metadata(&meta);
    });
    let error = load_error(&path, &["task_params", "1.5", "0.3"]);
    assert!(matches!(
        error,
        DataError::MetadataDisagreesWithSuite {
            field: "task_params",
            ..
        }
    ));

    let path = corrupted(&dir, |raw| {
        let mut meta = raw.pd_metadata();
        meta["task"] = json!(45);
        raw.set_pd_metadata(&meta);
    });
    // Without an expectation the task check is the suite's.
    let error = Dataset::load(&path, None).unwrap_err();
    assert!(
        matches!(
            error,
            DataError::MetadataDisagreesWithSuite { field: "task", .. }
        ),
        "{error:?}"
    );
    assert!(error.to_string().contains("0 to 39"), "{error}");
}

#[test]
fn metadata_disagrees_with_arrays() {
    let dir = scratch_dir("episode-count");
    let path = corrupted(&dir, |raw| {
        let mut meta = raw.pd_metadata();
        meta["episodes"] = json!(4);
        raw.set_pd_metadata(&meta);
    });
    let error = load_error(&path, &["metadata episodes is 4", "arrays give 3"]);
    assert!(matches!(
        error,
        DataError::MetadataDisagreesWithArrays {
            field: "episodes",
            ..
        }
    ));

    let path = corrupted(&dir, |raw| {
        let mut meta = raw.pd_metadata();
        meta["returns"]["per_episode"].as_array_mut().unwrap().pop();
        raw.set_pd_metadata(&meta);
    });
    assert!(matches!(
        load_error(&path, &["per_episode"]),
        DataError::MetadataDisagreesWithArrays { .. }
    ));
}

#[test]
fn returns_summary_disagrees_with_rewards() {
    let dir = scratch_dir("returns");
    let path = corrupted(&dir, |raw| {
        let mut meta = raw.pd_metadata();
        meta["returns"]["mean"] = json!(meta["returns"]["mean"].as_f64().unwrap() * 1.01);
        raw.set_pd_metadata(&meta);
    });
    let error = load_error(&path, &["returns.mean"]);
    assert!(matches!(error, DataError::ReturnsMismatch { ref field, .. } if field == "mean"));

    let path = corrupted(&dir, |raw| {
        let mut meta = raw.pd_metadata();
        meta["returns"]["per_episode"][1] = json!(1490.0);
        raw.set_pd_metadata(&meta);
    });
    let error = load_error(
        &path,
        &["returns.per_episode[1] is 1490", "rewards give 1482"],
    );
    assert!(
        matches!(error, DataError::ReturnsMismatch { ref field, found, computed, .. } if field == "per_episode[1]" && found == 1490.0 && computed == 1482.0)
    );

    // A reward changed without the summary: the file disagrees with itself.
    let path = corrupted(&dir, |raw| edit_f32(raw.tensor("rewards"), 257, 50.0));
    assert!(matches!(
        load_error(&path, &["returns."]),
        DataError::ReturnsMismatch { .. }
    ));

    // Within tolerance is fine.
    let path = corrupted(&dir, |raw| {
        let mut meta = raw.pd_metadata();
        meta["returns"]["max"] = json!(20000.0 * (1.0 + 5e-4));
        raw.set_pd_metadata(&meta);
    });
    Dataset::load(&path, Some(sample_key())).unwrap();
}

#[test]
fn a_failed_load_names_the_file_it_read() {
    // The advice follows the metadata when the path does not say.
    let dir = scratch_dir("odd-name");
    let path = dir.join("some-name.safetensors");
    sample_dataset().write(&path).unwrap();
    let mut raw = RawFile::read(&path);
    raw.tensor("terminals").bytes[0] = 7;
    raw.write(&path);
    let error = Dataset::load(&path, None).unwrap_err();
    assert!(matches!(error, DataError::BadFlag { .. }));
    assert!(error.to_string().ends_with(REGENERATE), "{error}");
}
