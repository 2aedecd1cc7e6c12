//! Prompt-DT acting for a batch: each environment's actions do not depend on
//! the others in the batch, the context slides after K steps, and a
//! checkpoint refuses the wrong kind of prompt; a copy read with a longer
//! K* acts as the original on the original's prompt.

use std::path::{Path, PathBuf};

use pd_model::{
    DtData, DtPolicy, DtTrainConfig, ModelError, Observed, PromptStep, Scale, load_expert_data,
    train_dt, with_prompt_len,
};
use pd_sim::Suite;

fn fewshot() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../data/fewshot")
}

fn checkpoint(tag: &str, prompted: bool) -> PathBuf {
    let out = std::env::temp_dir().join(format!("pd-dt-policy-{tag}-{}", std::process::id()));
    let suite = Suite::CheetahVel;
    let datasets = load_expert_data(&fewshot(), suite, &suite.test_tasks()).unwrap();
    let config = DtTrainConfig {
        steps: 3,
        ..DtTrainConfig::new(suite, Scale::Smoke, prompted, 0)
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

/// A deterministic observation of env `env` at step `t`.
fn observation(env: usize, t: usize) -> Vec<f32> {
    (0..20)
        .map(|i| ((env * 31 + t * 7 + i) as f32 * 0.37).sin())
        .collect()
}

#[test]
fn batched_actions_equal_one_environment_at_a_time() {
    let dir = checkpoint("batch", true);
    let mut batch = DtPolicy::load(&dir, Suite::CheetahVel).unwrap();
    let mut single = DtPolicy::load(&dir, Suite::CheetahVel).unwrap();
    let prompt_states: Vec<Vec<f32>> = (0..5).map(|t| observation(9, t)).collect();
    let action = [0.5f32; 6];
    let steps = |shift: f32| -> Vec<PromptStep> {
        (0..5)
            .map(|t| PromptStep {
                return_to_go: -10.0 * (5 - t) as f32 + shift,
                timestep: 195 + t as u32,
                state: &prompt_states[t],
                action: &action,
            })
            .collect()
    };
    let (p0, p1) = (
        batch.prompt_segments(&steps(0.0)).unwrap(),
        batch.prompt_segments(&steps(-40.0)).unwrap(),
    );
    batch.start_episode(0, Some(p0)).unwrap();
    batch.start_episode(1, Some(p1.clone())).unwrap();
    single.start_episode(0, Some(p1)).unwrap();
    // Past K = 20 steps, so the window slides.
    for t in 0..25 {
        let (o0, o1) = (observation(0, t), observation(1, t));
        let reward = -(t as f32) * 0.1;
        let both = [
            Observed {
                observation: &o0,
                reward,
                episode_start: t == 0,
            },
            Observed {
                observation: &o1,
                reward,
                episode_start: t == 0,
            },
        ];
        let mut actions = vec![0.0; 12];
        batch.act(&both, &mut actions).unwrap();
        let mut alone = vec![0.0; 6];
        single.act(&both[1..], &mut alone).unwrap();
        for (a, b) in actions[6..].iter().zip(&alone) {
            assert!(
                (a - b).abs() < 1e-5,
                "step {t}: {:?} vs {alone:?}",
                &actions[6..]
            );
        }
        assert!(
            actions.iter().all(|a| a.abs() <= 1.0),
            "tanh actions: {actions:?}"
        );
        assert_ne!(
            actions[..6],
            actions[6..],
            "different prompts and states give different actions"
        );
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_checkpoint_takes_only_its_kind_of_prompt() {
    let prompted = checkpoint("prompted", true);
    let mut policy = DtPolicy::load(&prompted, Suite::CheetahVel).unwrap();
    let err = policy.start_episode(0, None).unwrap_err();
    assert!(
        matches!(err, ModelError::Prompt { .. }) && err.to_string().contains("needs a prompt"),
        "{err}"
    );
    let short = vec![0.0; 3];
    let state = observation(0, 0);
    let err = policy
        .prompt_segments(&[PromptStep {
            return_to_go: 0.0,
            timestep: 0,
            state: &state,
            action: &short,
        }])
        .unwrap_err();
    assert!(
        err.to_string()
            .contains("prompt action: 3 values, expected 6"),
        "{err}"
    );
    std::fs::remove_dir_all(&prompted).unwrap();

    let mt_orl = checkpoint("mt-orl", false);
    let mut policy = DtPolicy::load(&mt_orl, Suite::CheetahVel).unwrap();
    assert!(!policy.prompted());
    let segments = DtPolicy::load(&mt_orl, Suite::CheetahVel)
        .unwrap()
        .prompt_segments(&[])
        .unwrap();
    let err = policy.start_episode(0, Some(segments)).unwrap_err();
    assert!(
        err.to_string().contains("trained without prompts (MT-ORL)"),
        "{err}"
    );
    policy.start_episode(0, None).unwrap();
    let mut actions = vec![0.0; 6];
    policy
        .act(
            &[Observed {
                observation: &state,
                reward: 0.0,
                episode_start: true,
            }],
            &mut actions,
        )
        .unwrap();
    std::fs::remove_dir_all(&mt_orl).unwrap();
}

/// The prompt-length ablation's copies: the same weights read with K* = 10
/// tokens. A 5-token prompt is left-padded to 10 with masked tokens, so the
/// copy's actions are the original's; K* = 0 is refused.
#[test]
fn a_copy_with_a_longer_prompt_length_acts_as_the_original_on_a_short_prompt() {
    let dir = checkpoint("k10", true);
    let long = dir.with_file_name(format!(
        "{}-long",
        dir.file_name().unwrap().to_string_lossy()
    ));
    let copy = with_prompt_len(&dir, Suite::CheetahVel, 10, &long).unwrap();
    assert_eq!(copy.segments.prompt_len, 10);
    let (mut original, mut read_long) = (
        DtPolicy::load(&dir, Suite::CheetahVel).unwrap(),
        DtPolicy::load(&long, Suite::CheetahVel).unwrap(),
    );
    assert_eq!(read_long.checkpoint().segments.prompt_len, 10);
    let prompt_states: Vec<Vec<f32>> = (0..5).map(|t| observation(3, t)).collect();
    let action = [0.25f32; 6];
    let steps: Vec<PromptStep> = (0..5)
        .map(|t| PromptStep {
            return_to_go: -8.0 * (5 - t) as f32,
            timestep: 195 + t as u32,
            state: &prompt_states[t],
            action: &action,
        })
        .collect();
    let padded = read_long.prompt_segments(&steps).unwrap();
    assert_eq!(
        padded.mask,
        [0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 1.0, 1.0]
    );
    original
        .start_episode(0, Some(original.prompt_segments(&steps).unwrap()))
        .unwrap();
    read_long.start_episode(0, Some(padded)).unwrap();
    for t in 0..3 {
        let o = observation(0, t);
        let now = [Observed {
            observation: &o,
            reward: -0.1,
            episode_start: t == 0,
        }];
        let (mut a, mut b) = (vec![0.0; 6], vec![0.0; 6]);
        original.act(&now, &mut a).unwrap();
        read_long.act(&now, &mut b).unwrap();
        assert!(
            a.iter().zip(&b).all(|(x, y)| (x - y).abs() < 1e-5),
            "step {t}: {a:?} vs {b:?}"
        );
    }
    assert!(matches!(
        with_prompt_len(&dir, Suite::CheetahVel, 0, &long),
        Err(ModelError::Data(_))
    ));
    std::fs::remove_dir_all(&dir).unwrap();
    std::fs::remove_dir_all(&long).unwrap();
}
