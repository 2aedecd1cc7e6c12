//! The baselines on a smoke-trained Prompt-DT: the Adaptor has the paper's
//! size and starts as the PLM, a tuned prompt is stored in raw units, the
//! fine-tuned model is a checkpoint the policy loads, and the ranking step
//! weighs candidates by rank alone.

use std::path::{Path, PathBuf};

use pd_data::{Dataset, DatasetKey, Quality, Segments, dataset_path};
use pd_model::baselines::{
    TuneSettings, TunedPrompt, adaptor, initial_prompt, parameter_count, prompt_dt_ft,
    prompt_tuning_dt, soft_prompt,
};
use pd_model::{
    DtData, DtPolicy, DtTrainConfig, ModelError, Observed, Scale, load_expert_data, read_dt_config,
    train_dt,
};
use pd_sim::Suite;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const SUITE: Suite = Suite::CheetahVel;
const TASK: usize = 2;

fn fewshot() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../data/fewshot")
}

fn temp(tag: &str) -> PathBuf {
    std::env::temp_dir().join(format!("pd-baselines-{tag}-{}", std::process::id()))
}

fn plm(tag: &str) -> PathBuf {
    let out = temp(tag);
    let datasets = load_expert_data(&fewshot(), SUITE, &SUITE.test_tasks()).unwrap();
    let config = DtTrainConfig {
        steps: 3,
        ..DtTrainConfig::new(SUITE, Scale::Smoke, true, 0)
    };
    train_dt(
        &config,
        &DtData::expert(datasets.clone()),
        &fewshot(),
        &out,
        1,
        &|_| {},
    )
    .unwrap();
    out
}

fn task_data(quality: Quality) -> Dataset {
    let key = DatasetKey::new(SUITE, TASK, quality);
    Dataset::load(&dataset_path(&fewshot(), key), Some(key)).unwrap()
}

/// The actions of a checkpoint for 5 steps of one environment with one fixed prompt.
fn actions(dir: &Path, prompt: &Segments) -> Vec<f32> {
    let mut policy = DtPolicy::load(dir, SUITE).unwrap();
    policy.start_episode(0, Some(prompt.clone())).unwrap();
    let mut all = Vec::new();
    for t in 0..5 {
        let observation: Vec<f32> = (0..20).map(|i| ((t * 7 + i) as f32 * 0.37).sin()).collect();
        let mut action = vec![0.0; 6];
        policy
            .act(
                &[Observed {
                    observation: &observation,
                    reward: -1.0,
                    episode_start: t == 0,
                }],
                &mut action,
            )
            .unwrap();
        all.extend(action);
    }
    all
}

#[test]
fn the_adaptor_has_the_papers_size_starts_as_the_plm_and_acts_once_tuned() {
    let dir = plm("adaptor");
    let checkpoint = read_dt_config(&dir, SUITE).unwrap();
    let prompt = initial_prompt(&task_data(Quality::Expert), &checkpoint, 0).unwrap();
    let untouched = temp("adaptor-0");
    let report = adaptor::tune(
        &dir,
        TASK,
        &task_data(Quality::Expert),
        &TuneSettings {
            batch_size: 4,
            ..TuneSettings::paper(0, 0)
        },
        &untouched,
    )
    .unwrap();
    // 3 layers × (128·16 + 16 + 16·128 + 128 + 2·128): the paper's 13.49K.
    assert_eq!(report.tuned_parameters, 13_488);
    assert_eq!(report.plm_parameters, parameter_count(&dir).unwrap());
    assert_eq!(
        parameter_count(&untouched).unwrap(),
        report.plm_parameters + 13_488
    );
    assert_eq!(
        actions(&untouched, &prompt),
        actions(&dir, &prompt),
        "U = 0, γ = 1, β = 0: the adapted model is the PLM"
    );
    let tuned = temp("adaptor-5");
    adaptor::tune(
        &dir,
        TASK,
        &task_data(Quality::Expert),
        &TuneSettings {
            batch_size: 4,
            lr: 1e-2,
            ..TuneSettings::paper(5, 0)
        },
        &tuned,
    )
    .unwrap();
    assert_ne!(
        actions(&tuned, &prompt),
        actions(&dir, &prompt),
        "the policy runs the tuned adaptors"
    );
    for d in [dir, untouched, tuned] {
        std::fs::remove_dir_all(d).unwrap();
    }
}

#[test]
fn a_tuned_prompt_is_kept_in_raw_units_and_checked_on_load() {
    let dir = plm("soft");
    let expert = task_data(Quality::Expert);
    let (start, _) = soft_prompt::tune(
        &dir,
        TASK,
        &expert,
        &expert,
        &TuneSettings {
            batch_size: 4,
            ..TuneSettings::paper(0, 3)
        },
    )
    .unwrap();
    // No step: the prompt is the raw tail of the episode seed 3 draws.
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let episode = expert
        .episode(rng.random_range(0..expert.num_episodes()))
        .unwrap();
    let last = pd_data::prompt_window(episode.len(), 5).end - 1;
    assert!(
        start.states[4 * 20..]
            .iter()
            .zip(episode.observation(last).unwrap())
            .all(|(a, b)| (a - b).abs() < 1e-3),
        "states de-normalised: {:?} vs {:?}",
        &start.states[4 * 20..],
        episode.observation(last).unwrap()
    );
    assert_eq!(&start.actions[4 * 6..], episode.action(last).unwrap());
    let to_go: f32 = episode.rewards()[last..].iter().sum();
    assert!(
        (start.returns_to_go[4] - to_go).abs() < 1e-2,
        "the return-to-go unscaled: {} vs {to_go}",
        start.returns_to_go[4]
    );
    assert_eq!(start.timesteps[4] as usize, last);
    let (tuned, report) = soft_prompt::tune(
        &dir,
        TASK,
        &expert,
        &expert,
        &TuneSettings {
            batch_size: 4,
            lr: 1e-2,
            ..TuneSettings::paper(5, 3)
        },
    )
    .unwrap();
    assert_eq!(report.tuned_parameters, 5 * (20 + 6 + 1));
    assert_ne!(tuned.states, start.states, "AdamW moved the prompt");
    let folder = temp("soft-prompt");
    tuned.save(&folder).unwrap();
    assert_eq!(TunedPrompt::load(&folder, SUITE, TASK).unwrap(), tuned);
    let wrong = TunedPrompt::load(&folder, SUITE, 7).unwrap_err();
    assert!(
        matches!(wrong, ModelError::Checkpoint { .. })
            && wrong.to_string().contains("not for cheetah-vel task 7"),
        "{wrong}"
    );
    let mut broken = tuned.clone();
    broken.actions.pop();
    broken.save(&folder).unwrap();
    let short = TunedPrompt::load(&folder, SUITE, TASK)
        .unwrap_err()
        .to_string();
    assert!(
        short.contains("prompt.json") && short.contains("5 tokens of 20 state and 6 action values"),
        "{short}"
    );
    for d in [dir, folder] {
        std::fs::remove_dir_all(d).unwrap();
    }
}

#[test]
fn fine_tuning_writes_a_whole_checkpoint_with_the_plms_statistics() {
    let dir = plm("ft");
    let out = temp("ft-out");
    let report = prompt_dt_ft::tune(
        &dir,
        &task_data(Quality::Expert),
        &TuneSettings {
            batch_size: 4,
            ..TuneSettings::paper(2, 0)
        },
        &out,
    )
    .unwrap();
    assert_eq!(report.tuned_parameters, report.plm_parameters);
    let (plm, tuned) = (
        read_dt_config(&dir, SUITE).unwrap(),
        read_dt_config(&out, SUITE).unwrap(),
    );
    assert_eq!(
        tuned.state_stats, plm.state_stats,
        "the PLM's normalisation, not the task data's"
    );
    assert_eq!(tuned.training.steps, 2);
    let prompt = initial_prompt(&task_data(Quality::Expert), &plm, 0).unwrap();
    assert_ne!(actions(&out, &prompt), actions(&dir, &prompt));
    for d in [dir, out] {
        std::fs::remove_dir_all(d).unwrap();
    }
}

#[test]
fn ranking_weighs_candidates_by_rank_alone() {
    assert_eq!(
        prompt_tuning_dt::rank_utilities(&[0.3, 0.1, 0.2]),
        vec![-0.5, 0.5, 0.0]
    );
    assert_eq!(
        prompt_tuning_dt::rank_utilities(&[5.0, -1e9, 7.0, 6.0]),
        prompt_tuning_dt::rank_utilities(&[0.2, 0.1, 0.4, 0.3])
    );
    let dir = plm("ptdt");
    let expert = task_data(Quality::Expert);
    let odd = prompt_tuning_dt::RankSettings {
        population: 3,
        ..prompt_tuning_dt::RankSettings::new(1, 0)
    };
    assert!(
        prompt_tuning_dt::tune(&dir, TASK, &expert, &expert, &odd)
            .unwrap_err()
            .to_string()
            .contains("even population")
    );
    let (tuned, report) = prompt_tuning_dt::tune(
        &dir,
        TASK,
        &expert,
        &task_data(Quality::Random),
        &prompt_tuning_dt::RankSettings {
            batch_size: 4,
            ..prompt_tuning_dt::RankSettings::new(3, 0)
        },
    )
    .unwrap();
    assert_eq!(report.tuned_parameters, 5 * 27);
    assert!(
        tuned
            .states
            .iter()
            .chain(&tuned.actions)
            .all(|v| v.is_finite())
    );
    std::fs::remove_dir_all(dir).unwrap();
}
