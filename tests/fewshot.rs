//! The committed few-shot data (data/fewshot) is complete and valid: every
//! test task of every suite, 5 episodes each, loading with every check, and
//! the expert data better than the medium, the medium than the random,
//! and the medium 30–70 % of the way from the random to the expert.

mod common;

use pd_data::{
    Dataset, DatasetKey, MEDIUM_BAND, Quality, SuiteManifest, dataset_path, share_of_the_way,
};
use pd_sim::Suite;

#[test]
fn committed_few_shot_data_is_complete_and_valid() {
    let root = common::repo_root().join("data/fewshot");
    let all = &[Quality::Expert, Quality::Medium, Quality::Random];
    let wanted: [(Suite, &[Quality]); 5] = [
        (Suite::CheetahVel, all),
        (Suite::CheetahDir, &[Quality::Expert, Quality::Random]),
        (Suite::AntDir, all),
        (Suite::AntDirOod, all),
        (Suite::Reach, &[Quality::Expert, Quality::Random]),
    ];
    for (suite, qualities) in wanted {
        let manifest = SuiteManifest::load(&root, suite).expect("the suite's manifest loads");
        for task in suite.test_tasks() {
            for &quality in qualities {
                let key = DatasetKey::new(suite, task, quality);
                let dataset = Dataset::load(&dataset_path(&root, key), Some(key))
                    .unwrap_or_else(|e| panic!("{e}"));
                assert_eq!(dataset.num_episodes(), 5, "{key}");
                assert!(
                    manifest.entry(task, quality).is_some(),
                    "{key} is in the manifest"
                );
            }
            let mean = |q| {
                Dataset::load(&dataset_path(&root, DatasetKey::new(suite, task, q)), None)
                    .unwrap()
                    .metadata()
                    .returns
                    .mean
            };
            let means: Vec<f64> = qualities.iter().map(|&q| mean(q)).collect();
            assert!(
                means.windows(2).all(|pair| pair[0] > pair[1]),
                "{suite} task {task}: {qualities:?} means {means:?}"
            );
            if qualities.contains(&Quality::Medium) {
                let place = share_of_the_way(
                    mean(Quality::Medium),
                    mean(Quality::Expert),
                    mean(Quality::Random),
                )
                .unwrap();
                assert!(
                    (MEDIUM_BAND.0..=MEDIUM_BAND.1).contains(&place),
                    "{suite} task {task}: medium at {place} of the way from random to expert"
                );
            }
        }
    }
}

/// The committed replay samples span a learner's history: on every test
/// task, the best and the worst episode lie at least 70 % of the way from
/// the task's random to its expert return apart.
#[test]
fn committed_replay_data_spans_random_to_expert() {
    let root = common::repo_root().join("data/fewshot");
    for suite in [
        Suite::CheetahVel,
        Suite::CheetahDir,
        Suite::AntDir,
        Suite::AntDirOod,
        Suite::Reach,
    ] {
        for task in suite.test_tasks() {
            let load = |quality| {
                Dataset::load(
                    &dataset_path(&root, DatasetKey::new(suite, task, quality)),
                    None,
                )
                .unwrap_or_else(|e| panic!("{e}"))
            };
            let replay = load(Quality::Replay);
            let (expert, random) = (
                load(Quality::Expert).metadata().returns.mean,
                load(Quality::Random).metadata().returns.mean,
            );
            let spread = pd_data::replay_spread(&replay, expert, random).unwrap();
            assert!(
                spread >= 0.7,
                "{suite} task {task}: replay spans {spread:.2} of the expert−random gap"
            );
            let generator = &replay.metadata().generator;
            assert!(generator.name.ends_with("-history"), "{}", generator.name);
            let stages = generator.settings["episode_stage"].as_array().unwrap();
            assert_eq!(stages.len(), replay.num_episodes(), "one stage per episode");
        }
    }
}

/// The collect commands of docs/datasets.md reproduce the committed files byte for
/// byte (here the files that are quick to remake), the SAC experts' too.
#[test]
fn readme_collect_commands_reproduce_the_committed_files() {
    let out = common::tempdir("fewshot");
    for (suite, quality, task, episodes) in [
        ("reach", "expert", "6", "5"),
        ("cheetah-vel", "medium", "23", "5"),
        ("cheetah-dir", "expert", "1", "5"),
        ("ant-dir", "medium", "6", "5"),
        ("cheetah-vel", "replay", "7", "11"),
        ("reach", "replay", "9", "6"),
    ] {
        let run = common::pd(&[
            "collect",
            "--suite",
            suite,
            "--tasks",
            task,
            "--episodes",
            episodes,
            "--quality",
            quality,
            "--out",
            out.to_str().unwrap(),
        ]);
        assert!(
            run.status.success(),
            "{}",
            String::from_utf8_lossy(&run.stderr)
        );
        let name = format!(
            "{suite}/task{:03}-{quality}.safetensors",
            task.parse::<usize>().unwrap()
        );
        let remade = std::fs::read(out.join(&name)).unwrap();
        let committed =
            std::fs::read(common::repo_root().join("data/fewshot").join(&name)).unwrap();
        assert!(
            remade == committed,
            "{name} differs from the committed file"
        );
    }
    std::fs::remove_dir_all(&out).ok();
}

/// The Python snippet of docs/datasets.md runs as written (from the repository root,
/// on the committed data) with the venv of `scripts/setup.sh --venv`.
#[test]
fn readme_python_snippet_reads_a_dataset() {
    let root = common::repo_root();
    let readme = std::fs::read_to_string(root.join("docs/datasets.md")).unwrap();
    let snippet = readme
        .split("```python\n")
        .nth(1)
        .and_then(|rest| rest.split("```").next())
        .expect("a python block in docs/datasets.md");
    let python = root.join(".cache/venv/bin/python");
    assert!(python.is_file(), "run scripts/setup.sh --venv");
    let out = std::process::Command::new(python)
        .arg("-c")
        .arg(snippet)
        .current_dir(&root)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let printed = String::from_utf8_lossy(&out.stdout);
    assert!(printed.starts_with("cheetah-vel 2 expert -"), "{printed}");
}

/// Table 2 conditions the cheetah-vel diffuser on expert, medium and random
/// episodes of the test tasks. A scaler fitted as `pd train diffuser` fits
/// it, on the training tasks' episodes of every quality (collected here, 2
/// per file), holds every one of those conditions inside [−1, 1]; the
/// expert-only scaler of the first diffusers put the random ones far below.
#[test]
fn every_initialisations_condition_lies_inside_the_diffusers_scaler() {
    use pd_model::FrozenPlm;
    use pd_model::train_diffuser::{episode_tail_prompts, fit_scaling};
    let suite = Suite::CheetahVel;
    let train = common::tempdir("scaler-train");
    let out = common::pd(&[
        "collect",
        "--suite",
        "cheetah-vel",
        "--tasks",
        "train",
        "--quality",
        "expert,medium,random",
        "--episodes",
        "2",
        "--threads",
        "1",
        "--out",
        train.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let root = common::repo_root();
    let plm = FrozenPlm::load(&root.join("data/checkpoints/cheetah-vel/prompt-dt"), suite).unwrap();
    let load = |dir: &std::path::Path, tasks: &[usize], qualities: &[Quality]| -> Vec<Dataset> {
        let mut found = Vec::new();
        for &task in tasks {
            for &quality in qualities {
                let key = DatasetKey::new(suite, task, quality);
                found.push(Dataset::load(&dataset_path(dir, key), Some(key)).unwrap());
            }
        }
        found
    };
    let every = Quality::ALL;
    let training = load(&train, &suite.train_tasks(), &every);
    let scaler = |qualities: &[Quality]| {
        let refs: Vec<&Dataset> = training
            .iter()
            .filter(|d| qualities.contains(&d.quality()))
            .collect();
        fit_scaling(&plm, &refs).unwrap()
    };
    let (all, expert_only) = (scaler(&every), scaler(&[Quality::Expert]));
    let few_shot = root.join("data/fewshot");
    let range = |scaling: &pd_model::prompt_diffuser::PromptScaling, quality| {
        let data = load(&few_shot, &suite.test_tasks(), &[quality]);
        let y = episode_tail_prompts(&plm, &data.iter().collect::<Vec<_>>())
            .unwrap()
            .y;
        let y: Vec<f32> = scaling
            .y
            .normalise(&y)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        y.iter()
            .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), &v| {
                (lo.min(v), hi.max(v))
            })
    };
    for quality in every {
        let (lo, hi) = range(&all, quality);
        assert!(
            (-1.0..=1.0).contains(&lo) && (-1.0..=1.0).contains(&hi),
            "{quality} conditions span {lo:.3}..{hi:.3} of the scaler"
        );
    }
    let (lo, _) = range(&expert_only, Quality::Random);
    assert!(
        lo < -2.0,
        "an expert-only scaler puts random conditions at {lo:.3}"
    );
}
