//! Dataset prompts from the committed few-shot data.

use std::path::{Path, PathBuf};

use pd_data::{DataError, Quality};
use pd_prompt::{DatasetPrompts, PromptBackend, PromptError};
use pd_protocol::{GeneratorId, Message, Prompt, PromptRequest};

fn fewshot() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../data/fewshot")
}

fn answer(backend: &mut DatasetPrompts, suite: u32, task: u32) -> Result<Prompt, PromptError> {
    answer_with(backend, suite, task, 5)
}

fn answer_with(
    backend: &mut DatasetPrompts,
    suite: u32,
    task: u32,
    prompt_len: usize,
) -> Result<Prompt, PromptError> {
    let mut prompt = Prompt::zeroed();
    let mut frames = 0;
    backend.generate(
        &PromptRequest::new(7, suite, task, 0.0, prompt_len, GeneratorId::Dataset).unwrap(),
        &mut |_| {
            frames += 1;
            Ok(())
        },
        &mut prompt,
    )?;
    assert_eq!(frames, 0, "a dataset prompt has no denoising steps");
    Ok(prompt)
}

#[test]
fn a_prompt_is_the_tail_of_an_episode_with_raw_returns_to_go() {
    let cheetah_vel = 1;
    let mut backend = DatasetPrompts::new(&fewshot(), Quality::Expert, 0);
    let prompt = answer(&mut backend, cheetah_vel, 2).unwrap();
    assert_eq!(
        (
            prompt.request_id,
            prompt.task,
            prompt.num_tokens(),
            prompt.obs_dim(),
            prompt.act_dim()
        ),
        (7, 2, 5, 20, 6)
    );
    let tokens: Vec<_> = prompt.tokens().collect();
    // The tail of a 200-step episode, its very last step left out (Prompt-DT's window).
    assert_eq!(
        tokens.iter().map(|t| t.timestep).collect::<Vec<_>>(),
        vec![194, 195, 196, 197, 198]
    );
    // Cheetah-vel rewards are negative: the return-to-go shrinks towards the end, unscaled.
    assert!(tokens.windows(2).all(|w| w[0].rtg < w[1].rtg), "{tokens:?}");
    // Six steps of the SAC expert's task-2 rewards (about −0.06 each);
    // scaled by the suite's 500 they would be under 0.001 in size.
    assert!(
        tokens[0].rtg < -0.05 && tokens[0].rtg > -30.0,
        "{}",
        tokens[0].rtg
    );
    let again = answer(
        &mut DatasetPrompts::new(&fewshot(), Quality::Expert, 0),
        cheetah_vel,
        2,
    )
    .unwrap();
    assert_eq!(
        prompt, again,
        "the same seed gives the same prompt, so a restarted service answers alike"
    );
}

#[test]
fn a_request_gets_as_many_tokens_as_it_asks_for() {
    let mut backend = DatasetPrompts::new(&fewshot(), Quality::Expert, 0);
    let five = answer(&mut backend, 1, 2).unwrap();
    for len in [2, 10, 40] {
        let prompt = answer_with(&mut backend, 1, 2, len).unwrap();
        let timesteps: Vec<u32> = prompt.tokens().map(|t| t.timestep).collect();
        assert_eq!(
            timesteps,
            (199 - len as u32..199).collect::<Vec<_>>(),
            "K* = {len}: the episode's tail"
        );
        let tail: Vec<f32> = prompt
            .tokens()
            .skip(len.saturating_sub(5))
            .map(|t| t.rtg)
            .collect();
        if len >= 5 {
            assert_eq!(
                tail,
                five.tokens().map(|t| t.rtg).collect::<Vec<_>>(),
                "the same episode: a longer prompt ends as the 5-token one"
            );
        }
    }
}

#[test]
fn a_missing_dataset_or_suite_is_a_typed_error() {
    let mut backend = DatasetPrompts::new(&fewshot(), Quality::Expert, 0);
    match answer(&mut backend, 1, 3) {
        Err(PromptError::Data(DataError::MissingFile { fix, .. })) => assert!(
            fix.contains("pd collect --suite cheetah-vel --tasks 3 --quality expert"),
            "{fix}"
        ),
        other => panic!("expected a missing file, got {other:?}"),
    }
    assert!(matches!(
        answer(&mut backend, 9, 0),
        Err(PromptError::UnknownSuite { index: 9, .. })
    ));
}
