//! Diffuser prompts from the committed tuned checkpoints.

use std::path::{Path, PathBuf};

use pd_data::Quality;
use pd_prompt::{Condition, DatasetPrompts, DiffuserPrompts, PromptBackend, PromptError};
use pd_protocol::{DenoiseFrame, GeneratorId, Message, Prompt, PromptRequest};

fn data(path: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../data")
        .join(path)
}

const CHEETAH_VEL: u32 = 1;

fn answer(
    backend: &mut dyn PromptBackend,
    task: u32,
) -> Result<(Prompt, Vec<DenoiseFrame>), PromptError> {
    let mut prompt = Prompt::zeroed();
    let mut frames = Vec::new();
    backend.generate(
        &PromptRequest::new(11, CHEETAH_VEL, task, 0.0, 5, GeneratorId::Diffuser).unwrap(),
        &mut |f| {
            frames.push(*f);
            Ok(())
        },
        &mut prompt,
    )?;
    Ok((prompt, frames))
}

#[test]
fn every_reverse_step_is_a_frame_with_its_estimate_and_the_last_is_the_prompt() {
    let mut backend = DiffuserPrompts::new(
        &data("checkpoints/cheetah-vel/diffuser-tuned"),
        &data("fewshot"),
        Quality::Expert,
        Condition::FewShot,
        0,
    );
    let (prompt, frames) = answer(&mut backend, 2).unwrap();
    assert_eq!(prompt.generator().unwrap(), GeneratorId::Diffuser);
    assert_eq!(
        (
            prompt.request_id,
            prompt.task,
            prompt.num_tokens(),
            prompt.obs_dim(),
            prompt.act_dim()
        ),
        (11, 2, 5, 20, 6)
    );
    // x^100 (noise) first, x^0 last, one frame per step.
    assert_eq!(
        frames.iter().map(|f| f.k).collect::<Vec<_>>(),
        (0..=100).rev().collect::<Vec<u32>>()
    );
    assert!(
        frames
            .iter()
            .all(|f| (f.request_id, f.task, f.total_steps, f.num_tokens()) == (11, 2, 100, 5))
    );
    // Beside every x^k but the prompt, the denoiser's x̂⁰; the one made from
    // x^1 is the prompt (the last step's posterior mean is x̂⁰ alone).
    assert!(frames.iter().all(|f| f.estimate().is_some() == (f.k > 0)));
    let last = frames.last().unwrap().values();
    let from_x1 = frames[frames.len() - 2].estimate().unwrap();
    for (a, b) in from_x1.iter().zip(last) {
        assert!(
            (a - b).abs() <= 1e-4 * b.abs().max(1.0),
            "x̂⁰ at k = 1 {a}, x⁰ {b}"
        );
    }
    for (i, token) in prompt.tokens().enumerate() {
        let row = &last[i * 27..(i + 1) * 27];
        assert_eq!(
            (&row[..20], &row[20..26]),
            (token.state, token.action),
            "token {i}"
        );
    }
    // The condition is the expert prompt's returns-to-go and timesteps; the states are generated.
    let mut dataset = Prompt::zeroed();
    DatasetPrompts::new(&data("fewshot"), Quality::Expert, 0)
        .generate(
            &PromptRequest::new(11, CHEETAH_VEL, 2, 0.0, 5, GeneratorId::Dataset).unwrap(),
            &mut |_| Ok(()),
            &mut dataset,
        )
        .unwrap();
    for (generated, expert) in prompt.tokens().zip(dataset.tokens()) {
        assert_eq!(
            (generated.rtg, generated.timestep),
            (expert.rtg, expert.timestep)
        );
        assert_ne!(generated.state, expert.state);
    }
    // Noise at k = 100 is far from the prompt; the chain ends near the data's range.
    let spread = |v: &[f32]| v.iter().map(|x| x.abs()).fold(0.0f32, f32::max);
    assert!(
        spread(frames[0].values()) > spread(last),
        "x^100 {} vs x^0 {}",
        spread(frames[0].values()),
        spread(last)
    );
    let (again, _) = answer(
        &mut DiffuserPrompts::new(
            &data("checkpoints/cheetah-vel/diffuser-tuned"),
            &data("fewshot"),
            Quality::Expert,
            Condition::FewShot,
            0,
        ),
        2,
    )
    .unwrap();
    assert_eq!(
        prompt, again,
        "the same seed gives the same prompt, so a restarted service answers alike"
    );
    let (other, _) = answer(
        &mut DiffuserPrompts::new(
            &data("checkpoints/cheetah-vel/diffuser-tuned"),
            &data("fewshot"),
            Quality::Expert,
            Condition::FewShot,
            1,
        ),
        2,
    )
    .unwrap();
    assert_ne!(prompt, other, "another seed, another draw");
}

#[test]
fn a_temperature_override_reaches_the_reverse_chain() {
    let backend = || {
        DiffuserPrompts::new(
            &data("checkpoints/cheetah-vel/diffuser-tuned"),
            &data("fewshot"),
            Quality::Expert,
            Condition::FewShot,
            0,
        )
    };
    let (own, own_frames) = answer(&mut backend(), 2).unwrap();
    // The committed copies were tuned, and so sample by default, at β = 0.5.
    let (half, _) = answer(&mut backend().at_temperature(Some(0.5)), 2).unwrap();
    assert_eq!(own, half);
    let (cold, cold_frames) = answer(&mut backend().at_temperature(Some(0.0)), 2).unwrap();
    // The same starting noise x^100; from the first reverse step on, no noise is added.
    assert_eq!(cold_frames[0].values(), own_frames[0].values());
    assert_ne!(cold_frames[1].values(), own_frames[1].values());
    assert_ne!(cold, own);
}

#[test]
fn zero_shot_prompts_are_conditioned_on_the_target_return_alone() {
    let mut backend = DiffuserPrompts::new(
        &data("checkpoints/cheetah-vel/diffuser"),
        &data("fewshot"),
        Quality::Expert,
        Condition::TargetReturn,
        0,
    );
    let mut prompt = Prompt::zeroed();
    backend
        .generate(
            &PromptRequest::new(3, CHEETAH_VEL, 7, -50.0, 5, GeneratorId::Diffuser).unwrap(),
            &mut |_| Ok(()),
            &mut prompt,
        )
        .unwrap();
    // The timesteps of every full episode's prompt, the ones the PLM was
    // trained on: those of the task's few-shot expert prompt.
    let mut dataset = Prompt::zeroed();
    DatasetPrompts::new(&data("fewshot"), Quality::Expert, 0)
        .generate(
            &PromptRequest::new(3, CHEETAH_VEL, 7, 0.0, 5, GeneratorId::Dataset).unwrap(),
            &mut |_| Ok(()),
            &mut dataset,
        )
        .unwrap();
    let tokens: Vec<_> = prompt.tokens().collect();
    assert_eq!(
        tokens.iter().map(|t| t.timestep).collect::<Vec<_>>(),
        dataset.tokens().map(|t| t.timestep).collect::<Vec<_>>()
    );
    assert_eq!(
        tokens.iter().map(|t| t.timestep).collect::<Vec<_>>(),
        vec![194, 195, 196, 197, 198]
    );
    // −50 over the 200-step horizon: −0.25 per step, from each step to the end.
    assert_eq!(
        tokens.iter().map(|t| t.rtg).collect::<Vec<_>>(),
        vec![-1.5, -1.25, -1.0, -0.75, -0.5]
    );
    assert_eq!(
        pd_prompt::target_return_condition(pd_sim::Suite::Reach, 500.0, 5)[1],
        494.0
    );
}

#[test]
fn a_request_for_another_prompt_length_than_the_diffusers_is_refused_by_name() {
    let mut backend = DiffuserPrompts::new(
        &data("checkpoints/cheetah-vel/diffuser-tuned"),
        &data("fewshot"),
        Quality::Expert,
        Condition::FewShot,
        0,
    );
    let mut prompt = Prompt::zeroed();
    match backend.generate(
        &PromptRequest::new(4, CHEETAH_VEL, 2, 0.0, 10, GeneratorId::Diffuser).unwrap(),
        &mut |_| Ok(()),
        &mut prompt,
    ) {
        Err(
            e @ PromptError::PromptLength {
                asked: 10,
                made: 5,
                task: 2,
                ..
            },
        ) => assert!(e.to_string().contains("segments.prompt_len is 5"), "{e}"),
        other => panic!("expected a prompt-length mismatch, got {other:?}"),
    }
}

#[test]
fn a_task_without_a_tuned_diffuser_is_named_with_the_command_that_makes_one() {
    let mut backend = DiffuserPrompts::new(
        &data("checkpoints/cheetah-vel/diffuser-tuned"),
        &data("fewshot"),
        Quality::Expert,
        Condition::FewShot,
        0,
    );
    match answer(&mut backend, 3) {
        Err(e @ PromptError::Diffuser { task: 3, .. }) => assert!(
            e.to_string().contains("pd tune diffuser --task 3 --out")
                && e.to_string().contains("task003"),
            "{e}"
        ),
        other => panic!("expected a missing diffuser, got {other:?}"),
    }
}

/// A VAE checkpoint (the generator ablation) is served by the same backend:
/// one frame (k = 0, the prompt itself), and the prompt says it is the VAE's.
#[test]
fn a_vae_checkpoint_answers_with_one_frame_and_its_generator_id() {
    use pd_model::{
        DiffuserData, DiffuserTrainConfig, DiffuserTrainer, FrozenPlm, GeneratorKind, Guidance,
        Scale, Stage,
    };
    use pd_sim::Suite;
    let plm_dir = data("checkpoints/cheetah-vel/prompt-dt");
    let plm = FrozenPlm::load(&plm_dir, Suite::CheetahVel).unwrap();
    let key = pd_data::DatasetKey::new(Suite::CheetahVel, 2, Quality::Expert);
    let fewshot =
        pd_data::Dataset::load(&pd_data::dataset_path(&data("fewshot"), key), Some(key)).unwrap();
    let datasets = [&fewshot];
    let config = DiffuserTrainConfig {
        generator: GeneratorKind::Vae,
        ..DiffuserTrainConfig::new(
            Suite::CheetahVel,
            Stage::Pretrain,
            Scale::Smoke,
            Guidance::Dm,
            1.0,
            0,
        )
    };
    let mut trainer =
        DiffuserTrainer::new(&config, &plm, DiffuserData::all(&datasets), None, None).unwrap();
    trainer.step().unwrap();
    let out = std::env::temp_dir().join(format!("pd-prompt-vae-{}", std::process::id()));
    trainer
        .save(&plm_dir, &data("fewshot"), &out, None, None)
        .unwrap();

    let mut backend = DiffuserPrompts::new(
        &out,
        &data("fewshot"),
        Quality::Expert,
        Condition::FewShot,
        0,
    );
    let (prompt, frames) = answer(&mut backend, 2).unwrap();
    std::fs::remove_dir_all(&out).unwrap();
    assert_eq!(prompt.generator().unwrap(), GeneratorId::Vae);
    assert_eq!(
        frames
            .iter()
            .map(|f| (f.k, f.total_steps))
            .collect::<Vec<_>>(),
        [(0, 0)]
    );
    for (i, token) in prompt.tokens().enumerate() {
        assert_eq!(
            &frames[0].values()[i * 27..i * 27 + 20],
            token.state,
            "token {i}"
        );
    }
}
