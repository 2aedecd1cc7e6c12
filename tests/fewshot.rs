//! The committed few-shot data (data/fewshot) is complete and valid: every
//! test task of the suites that have an expert, 5 episodes each, loading
//! with every check, and the expert data better than the random.

mod common;

use pd_data::{dataset_path, Dataset, DatasetKey, Quality, SuiteManifest};
use pd_sim::Suite;

#[test]
fn committed_few_shot_data_is_complete_and_valid() {
    let root = common::repo_root().join("data/fewshot");
    let wanted: [(Suite, &[Quality]); 3] = [
        (Suite::CheetahVel, &[Quality::Expert, Quality::Medium, Quality::Random]),
        (Suite::CheetahDir, &[Quality::Expert]),
        (Suite::Reach, &[Quality::Expert]),
    ];
    for (suite, qualities) in wanted {
        let manifest = SuiteManifest::load(&root, suite).expect("the suite's manifest loads");
        for task in suite.test_tasks() {
            for &quality in qualities {
                let key = DatasetKey::new(suite, task, quality);
                let dataset = Dataset::load(&dataset_path(&root, key), Some(key)).unwrap_or_else(|e| panic!("{e}"));
                assert_eq!(dataset.num_episodes(), 5, "{key}");
                assert!(manifest.entry(task, quality).is_some(), "{key} is in the manifest");
            }
            if suite == Suite::CheetahVel {
                let mean = |q| Dataset::load(&dataset_path(&root, DatasetKey::new(suite, task, q)), None).unwrap().metadata().returns.mean;
                assert!(mean(Quality::Expert) > mean(Quality::Medium) && mean(Quality::Medium) > mean(Quality::Random), "task {task}");
            }
        }
    }
}
