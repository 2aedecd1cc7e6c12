//! Collection end to end on the real environments: the files it writes load
//! and hold what was asked for, a second run keeps them, a damaged file is
//! made anew, and the returns order by quality.

use std::sync::Mutex;

use pd_data::{
    CollectEvent, CollectPlan, Dataset, DatasetKey, Episode, Generator, MEDIUM_BAND, Quality,
    SuiteManifest, collect, dataset_path, share_of_the_way,
};
use pd_sim::Suite;

fn plan(root: &std::path::Path) -> CollectPlan {
    CollectPlan {
        suite: Suite::Reach,
        tasks: vec![6, 9],
        qualities: vec![Quality::Expert, Quality::Random],
        episodes: 2,
        root: root.to_path_buf(),
        seed: 5,
        threads: 2,
        cheetah_expert: None,
    }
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
    let written = events
        .iter()
        .filter(|e| matches!(e, CollectEvent::Written { .. }))
        .count();
    let episodes = events
        .iter()
        .filter(|e| matches!(e, CollectEvent::EpisodeDone { .. }))
        .count();
    assert_eq!((written, episodes), (4, 8));
    for task in [6, 9] {
        let expert = Dataset::load(
            &dataset_path(&root, DatasetKey::new(Suite::Reach, task, Quality::Expert)),
            None,
        )
        .unwrap();
        let random = Dataset::load(
            &dataset_path(&root, DatasetKey::new(Suite::Reach, task, Quality::Random)),
            None,
        )
        .unwrap();
        assert_eq!((expert.num_episodes(), expert.num_steps()), (2, 1000));
        assert_eq!(expert.metadata().generator.name, "reach-scripted");
        assert_eq!(random.metadata().generator.name, "uniform-random");
        assert!(expert.metadata().returns.mean > random.metadata().returns.mean + 1000.0);
    }
    let manifest = SuiteManifest::load(&root, Suite::Reach).unwrap();
    assert_eq!(manifest.files.len(), 4);

    // A second run keeps every file and collects nothing.
    let events = run(&plan);
    assert!(
        events
            .iter()
            .all(|e| matches!(e, CollectEvent::Kept { .. })),
        "{events:?}"
    );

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
    let kept = events
        .iter()
        .filter(|e| matches!(e, CollectEvent::Kept { .. }))
        .count();
    assert_eq!(kept, 3);
    assert_eq!(std::fs::read(&damaged).unwrap(), original);
    assert!(!stale.exists(), "the stale temporary file is removed");

    // A complete file another expert made (here: the same episodes, labelled
    // as MPPI's) is made anew by this run's expert.
    let expert_path = dataset_path(&root, DatasetKey::new(Suite::Reach, 6, Quality::Expert));
    let original = std::fs::read(&expert_path).unwrap();
    let ours = Dataset::load(&expert_path, None).unwrap();
    let episodes: Vec<Episode> = ours
        .episodes()
        .map(|e| Episode {
            observations: e.observations().to_vec(),
            actions: e.actions().to_vec(),
            rewards: e.rewards().to_vec(),
            terminated: false,
            truncated: true,
        })
        .collect();
    let other = Generator {
        name: "mppi".into(),
        settings: serde_json::json!({ "expert": { "mppi": { "samples": 32 } }, "random_action_share": 0.0 }),
    };
    Dataset::from_episodes(ours.key(), other, 5, &episodes)
        .unwrap()
        .write(&expert_path)
        .unwrap();
    assert_ne!(std::fs::read(&expert_path).unwrap(), original);
    let events = run(&plan);
    assert_eq!(
        events
            .iter()
            .filter(|e| matches!(e, CollectEvent::Kept { .. }))
            .count(),
        3,
        "{events:?}"
    );
    assert_eq!(
        std::fs::read(&expert_path).unwrap(),
        original,
        "remade by the scripted expert"
    );
    std::fs::remove_dir_all(&root).ok();
}

/// Ant-dir task 12's expert runs faster than most, and at the suite's share
/// of random steps (0.3) its medium made only 24 % of the way from random
/// to expert (seed 0, 20 episodes). Asked for medium alone, collection
/// makes the task's expert and random files, places medium against them,
/// collects it again with the share bisected, and keeps one in the band.
#[test]
fn a_medium_outside_the_band_is_collected_again_with_a_bisected_random_share() {
    let root = std::env::temp_dir().join(format!("pd-collect-medium-{}", std::process::id()));
    std::fs::remove_dir_all(&root).ok();
    let plan = CollectPlan {
        suite: Suite::AntDir,
        tasks: vec![12],
        qualities: vec![Quality::Medium],
        episodes: 20,
        root: root.clone(),
        seed: 0,
        threads: 2,
        cheetah_expert: None,
    };
    assert_eq!(plan.qualities_collected(), Quality::ALL);
    let events = run(&plan);

    let load = |quality| {
        Dataset::load(
            &dataset_path(&root, DatasetKey::new(Suite::AntDir, 12, quality)),
            None,
        )
        .unwrap()
    };
    let (expert, medium, random) = (
        load(Quality::Expert),
        load(Quality::Medium),
        load(Quality::Random),
    );
    let retries: Vec<(f64, f64, f64)> = events
        .iter()
        .filter_map(|e| match e {
            CollectEvent::MediumRetried {
                random_share,
                share_of_the_way,
                next_random_share,
                ..
            } => Some((*random_share, *share_of_the_way, *next_random_share)),
            _ => None,
        })
        .collect();
    let (first_share, first_place, second_share) = retries[0];
    assert_eq!(
        (first_share, second_share),
        (0.3, 0.15),
        "the suite's share first, then half of it: {retries:?}"
    );
    assert!(first_place < MEDIUM_BAND.0, "{first_place}");
    let place = share_of_the_way(
        medium.metadata().returns.mean,
        expert.metadata().returns.mean,
        random.metadata().returns.mean,
    )
    .unwrap();
    assert!(
        (MEDIUM_BAND.0..=MEDIUM_BAND.1).contains(&place),
        "medium at {place} of the way"
    );
    let kept_share = medium.metadata().generator.settings["random_action_share"]
        .as_f64()
        .unwrap();
    assert_eq!(
        kept_share,
        retries.last().unwrap().2,
        "the file records the share that made it"
    );
    assert!(
        !events
            .iter()
            .any(|e| matches!(e, CollectEvent::MediumOutsideBand { .. })),
        "{events:?}"
    );
    assert_eq!(
        SuiteManifest::load(&root, Suite::AntDir)
            .unwrap()
            .files
            .len(),
        3
    );
    std::fs::remove_dir_all(&root).ok();
}
