//! Collection end to end on the real environments: the files it writes load
//! and hold what was asked for, a second run keeps them, a damaged file is
//! made anew, and the returns order by quality.

use std::sync::Mutex;

use pd_data::{collect, dataset_path, CollectEvent, CollectPlan, Dataset, DatasetKey, Quality, SuiteManifest};
use pd_sim::Suite;

fn plan(root: &std::path::Path) -> CollectPlan {
    CollectPlan { suite: Suite::Reach, tasks: vec![6, 9], qualities: vec![Quality::Expert, Quality::Random], episodes: 2, root: root.to_path_buf(), seed: 5, threads: 2, cheetah_expert: None }
}

fn run(plan: &CollectPlan) -> Vec<CollectEvent> {
    let events = Mutex::new(Vec::new());
    collect(plan, &|e| events.lock().unwrap().push(e)).expect("collection succeeds");
    events.into_inner().unwrap()
}

#[test]
fn collect_writes_valid_files_keeps_them_and_remakes_damaged_ones() {
    let root = std::env::temp_dir().join(format!("pd-collect-{}", std::process::id()));
    std::fs::remove_dir_all(&root).ok();
    let plan = plan(&root);

    let events = run(&plan);
    let written = events.iter().filter(|e| matches!(e, CollectEvent::Written { .. })).count();
    let episodes = events.iter().filter(|e| matches!(e, CollectEvent::EpisodeDone { .. })).count();
    assert_eq!((written, episodes), (4, 8));
    for task in [6, 9] {
        let expert = Dataset::load(&dataset_path(&root, DatasetKey::new(Suite::Reach, task, Quality::Expert)), None).unwrap();
        let random = Dataset::load(&dataset_path(&root, DatasetKey::new(Suite::Reach, task, Quality::Random)), None).unwrap();
        assert_eq!((expert.num_episodes(), expert.num_steps()), (2, 1000));
        assert_eq!(expert.metadata().generator.name, "reach-scripted");
        assert_eq!(random.metadata().generator.name, "uniform-random");
        assert!(expert.metadata().returns.mean > random.metadata().returns.mean + 1000.0);
    }
    let manifest = SuiteManifest::load(&root, Suite::Reach).unwrap();
    assert_eq!(manifest.files.len(), 4);

    // A second run keeps every file and collects nothing.
    let events = run(&plan);
    assert!(events.iter().all(|e| matches!(e, CollectEvent::Kept { .. })), "{events:?}");

    // A damaged file is made anew; the others are kept. Episodes are seeded
    // by their index, so the new file equals the old one.
    let damaged = dataset_path(&root, DatasetKey::new(Suite::Reach, 9, Quality::Random));
    let original = std::fs::read(&damaged).unwrap();
    std::fs::write(&damaged, &original[..original.len() / 2]).unwrap();
    // A writer killed mid-write leaves its temporary file; the next run
    // removes it (its process, pid 2^22 + 1 here, is gone).
    let stale = root.join("reach/.task009-random.safetensors.tmp-4194305-0");
    std::fs::write(&stale, b"half a file").unwrap();
    let events = run(&plan);
    let kept = events.iter().filter(|e| matches!(e, CollectEvent::Kept { .. })).count();
    assert_eq!(kept, 3);
    assert_eq!(std::fs::read(&damaged).unwrap(), original);
    assert!(!stale.exists(), "the stale temporary file is removed");
    std::fs::remove_dir_all(&root).ok();
}
