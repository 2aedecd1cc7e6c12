//! `pd data export --format minari` and `pd data import --format minari` on
//! the committed few-shot data: Minari's own loader (tests/minari_reference.py
//! in the venv of `scripts/setup.sh --venv`) reads the export with the
//! lengths, returns and spaces `pd data info` and `pd env list` give, the
//! import gives back every file byte for byte, and broken Minari datasets
//! are refused with errors that name the dataset, the episode and the field.

mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use common::{pd, repo_root, tempdir, venv_python};
use pd_data::{Dataset, DatasetKey, Quality, minari_dataset_id};
use pd_sim::Suite;
use serde_json::Value;

fn run_pd(args: &[&str]) -> String {
    let out = pd(args);
    assert!(
        out.status.success(),
        "pd {}: {}",
        args.join(" "),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// tests/minari_reference.py COMMAND ROOT, its JSON.
fn reference(command: &str, root: &Path) -> Value {
    let out = Command::new(venv_python())
        .arg(repo_root().join("tests/minari_reference.py"))
        .arg(command)
        .arg(root)
        .output()
        .expect("running tests/minari_reference.py");
    assert!(
        out.status.success(),
        "minari_reference.py {command}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("minari_reference.py prints JSON")
}

/// Bounds as JSON ("inf", "-inf" or a number), compared as f32: Minari's
/// Boxes are float32, the suite's bounds f64.
fn bound(value: &Value) -> f32 {
    match value {
        Value::String(s) => s.parse().expect("inf or -inf"),
        other => other.as_f64().expect("a number") as f32,
    }
}

fn assert_space(what: &str, minari: &Value, suite: &Value, dim: usize) {
    assert_eq!(minari["type"], "Box", "{what}");
    assert_eq!(minari["dtype"], "float32", "{what}");
    assert_eq!(minari["shape"], serde_json::json!([dim]), "{what}");
    for side in ["low", "high"] {
        let ours: Vec<f32> = suite[side].as_array().unwrap().iter().map(bound).collect();
        let theirs: Vec<f32> = minari[side].as_array().unwrap().iter().map(bound).collect();
        assert_eq!(theirs, ours, "{what} {side}");
    }
}

/// Every file of the few-shot root by (suite, quality), in the export's
/// order (suites as `Suite::ALL`, then qualities), each in task order.
fn fewshot_files(root: &Path) -> Vec<((Suite, Quality), Vec<PathBuf>)> {
    let mut files: BTreeMap<(usize, Quality), (Suite, Vec<PathBuf>)> = BTreeMap::new();
    for path in pd_data::find_datasets(root).unwrap() {
        let dataset = Dataset::load(&path, None).unwrap();
        let suite = dataset.suite();
        let index = Suite::ALL.iter().position(|&s| s == suite).unwrap();
        let entry = files
            .entry((index, dataset.quality()))
            .or_insert_with(|| (suite, Vec::new()));
        entry.1.push(path);
    }
    files
        .into_iter()
        .map(|((_, quality), (suite, mut paths))| {
            paths.sort();
            ((suite, quality), paths)
        })
        .collect()
}

#[test]
fn committed_few_shot_data_round_trips_through_minari() {
    let fewshot = repo_root().join("data/fewshot");
    let dir = tempdir("minari");
    let exported = dir.join("minari");
    let out = run_pd(&[
        "data",
        "export",
        "--format",
        "minari",
        fewshot.to_str().unwrap(),
        exported.to_str().unwrap(),
    ]);
    let files = fewshot_files(&fewshot);
    assert!(
        out.contains(&format!("{} Minari datasets", files.len())),
        "{out}"
    );

    // Minari's loader: one dataset per (suite, quality), the suite's spaces,
    // each file's episodes in task order with their lengths and returns.
    let read = reference("read", &exported);
    assert_eq!(read.as_object().unwrap().len(), files.len(), "{read}");
    let suites: Value = serde_json::from_str(&run_pd(&["env", "list", "--json"])).unwrap();
    for ((suite, quality), paths) in &files {
        let id = minari_dataset_id("prompt-diffuser", *suite, *quality);
        let dataset = &read[&id];
        let info = suites
            .as_array()
            .unwrap()
            .iter()
            .find(|s| s["info"]["name"] == suite.name())
            .map(|s| &s["info"])
            .unwrap();
        assert_space(
            &id,
            &dataset["observation_space"],
            &info["observation_space"],
            suite.info().obs_dim,
        );
        assert_space(
            &id,
            &dataset["action_space"],
            &info["action_space"],
            suite.info().act_dim,
        );
        let mut episodes = dataset["episodes"].as_array().unwrap().iter();
        let mut total_steps = 0;
        for path in paths {
            let ours = Dataset::load(path, None).unwrap();
            let info: Value =
                serde_json::from_str(&run_pd(&["data", "info", path.to_str().unwrap()])).unwrap();
            let returns = info["returns"]["per_episode"].as_array().unwrap();
            for (index, (episode, stated)) in ours.episodes().zip(returns).enumerate() {
                let theirs = episodes
                    .next()
                    .unwrap_or_else(|| panic!("{id}: too few episodes"));
                let what = format!("{id}: {} episode {index}", ours.key());
                assert_eq!(theirs["task"], ours.task(), "{what}");
                assert_eq!(theirs["episode_in_file"], index, "{what}");
                assert_eq!(theirs["length"], episode.len(), "{what}");
                assert_eq!(
                    theirs["observations_shape"],
                    serde_json::json!([episode.len() + 1, ours.obs_dim()]),
                    "{what}"
                );
                assert_eq!(theirs["last_observation_is_nan"], true, "{what}");
                assert_eq!(theirs["return"].as_f64(), stated.as_f64(), "{what}: return");
                let end = ours.episode_ends()[index] - 1;
                assert_eq!(theirs["terminated"], ours.terminals()[end] == 1, "{what}");
                assert_eq!(theirs["truncated"], ours.timeouts()[end] == 1, "{what}");
                total_steps += episode.len();
            }
        }
        assert!(
            episodes.next().is_none(),
            "{id}: more episodes than the files"
        );
        assert_eq!(dataset["total_steps"], total_steps, "{id}");
        assert!(
            !dataset["algorithm_name"].as_str().unwrap().is_empty(),
            "{id}"
        );
    }

    // Import, one call per suite with all its datasets: every file and
    // every manifest as committed.
    let imported = dir.join("imported");
    for suite in Suite::ALL {
        let sources: Vec<String> = files
            .iter()
            .map(|(key, _)| *key)
            .filter(|(s, _)| *s == suite)
            .map(|(s, q)| {
                exported
                    .join(minari_dataset_id("prompt-diffuser", s, q))
                    .to_string_lossy()
                    .into_owned()
            })
            .collect();
        let mut args = vec!["data", "import", "--format", "minari"];
        args.extend(sources.iter().map(String::as_str));
        args.extend(["--suite", suite.name(), "--out", imported.to_str().unwrap()]);
        run_pd(&args);
    }
    let mut compared = 0;
    for suite in Suite::ALL {
        for entry in std::fs::read_dir(fewshot.join(suite.name())).unwrap() {
            let name = entry.unwrap().file_name();
            let committed = std::fs::read(fewshot.join(suite.name()).join(&name)).unwrap();
            let back = std::fs::read(imported.join(suite.name()).join(&name))
                .unwrap_or_else(|e| panic!("{suite}/{name:?} was not imported: {e}"));
            assert!(
                back == committed,
                "{suite}/{name:?} differs from the committed file"
            );
            compared += 1;
        }
    }
    assert_eq!(
        compared,
        files.iter().map(|(_, paths)| paths.len()).sum::<usize>() + Suite::ALL.len()
    );

    // A second export to the same folder overwrites nothing.
    let again = pd(&[
        "data",
        "export",
        "--format",
        "minari",
        fewshot.join("reach").to_str().unwrap(),
        exported.to_str().unwrap(),
    ]);
    let err = String::from_utf8_lossy(&again.stderr);
    assert!(
        !again.status.success() && err.contains("already exists"),
        "{err}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn broken_minari_datasets_are_refused_naming_the_dataset_episode_and_field() {
    let dir = tempdir("minari-broken");
    let root = dir.join("minari");
    std::fs::create_dir_all(&root).unwrap();
    let ids = reference("malformed", &root);
    let expected = [
        (
            "broken/observation-width-v0",
            "episode 1",
            "observations has shape [11, 19], expected [11, 20]",
        ),
        ("broken/no-rewards-v0", "episode 2", "rewards is missing"),
        (
            "broken/no-end-v0",
            "episode 1",
            "neither terminations nor truncations is set on the last step (9)",
        ),
    ];
    assert_eq!(ids.as_array().unwrap().len(), expected.len());
    let out = dir.join("imported");
    for (id, episode, problem) in expected {
        let path = root.join(id);
        let result = pd(&[
            "data",
            "import",
            "--format",
            "minari",
            path.to_str().unwrap(),
            "--suite",
            "cheetah-vel",
            "--task",
            "2",
            "--quality",
            "random",
            "--out",
            out.to_str().unwrap(),
        ]);
        let err = String::from_utf8_lossy(&result.stderr);
        assert!(!result.status.success(), "{id} was imported");
        assert!(
            err.contains(&format!("Minari dataset {id}: {episode}: {problem}")),
            "{id}: {err}"
        );
        assert!(!out.exists(), "{id}: nothing is written");
    }
    // The same dataset found by its id (MINARI_DATASETS_PATH), and a suite
    // it does not fit.
    let result = Command::new(common::binary("pd"))
        .args([
            "data",
            "import",
            "--format",
            "minari",
            "broken/no-end-v0",
            "--suite",
            "ant-dir",
            "--task",
            "2",
            "--quality",
            "random",
        ])
        .arg("--out")
        .arg(&out)
        .env("MINARI_DATASETS_PATH", &root)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&result.stderr);
    assert!(
        err.contains("Minari dataset broken/no-end-v0: observation_space has shape [20], expected [27] (the ant-dir obs_dim)"),
        "{err}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_missing_venv_is_named_with_the_command_that_makes_it() {
    let dir = tempdir("minari-venv");
    let key = DatasetKey::new(Suite::CheetahVel, 2, Quality::Expert);
    let file = pd_data::dataset_path(&repo_root().join("data/fewshot"), key);
    let result = Command::new(common::binary("pd"))
        .args(["data", "export", "--format", "minari"])
        .arg(&file)
        .arg(dir.join("out"))
        .env("PD_VENV_DIR", dir.join("no-venv"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&result.stderr);
    assert!(!result.status.success(), "{err}");
    assert!(
        err.contains("no-venv/bin/python: no such file") && err.contains("scripts/setup.sh --venv"),
        "{err}"
    );
    assert!(
        !dir.join("out").join("prompt-diffuser").exists(),
        "nothing is exported"
    );
    std::fs::remove_dir_all(&dir).ok();
}
