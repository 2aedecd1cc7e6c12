//! PolicyCore and its backends without transport.

use pd_env::{EnvBatch, EnvConfig};
use pd_policy::{BackendKind, BackendSpec, PolicyCore, PolicyError};
use pd_protocol::{GeneratorId, Message, ObservationBatch, Prompt};
use pd_sim::Suite;

fn prompt_for(core: &PolicyCore, task: usize) -> Prompt {
    let request = core.prompt_request(1, task).unwrap();
    let mut prompt = Prompt::zeroed();
    prompt
        .reset(
            request.request_id,
            request.suite,
            request.task,
            GeneratorId::Dataset,
            20,
            6,
        )
        .unwrap();
    prompt
}

fn first_observations(tasks: Vec<usize>) -> (EnvBatch, Box<ObservationBatch>) {
    let env = EnvBatch::new(EnvConfig {
        suite: Suite::CheetahVel,
        tasks,
        episodes: 1,
        seed: 1,
        completed: Vec::new(),
        threads: 1,
    })
    .unwrap();
    let mut obs = Box::new(ObservationBatch::zeroed());
    env.write_observations(&mut obs).unwrap();
    (env, obs)
}

#[test]
fn prompts_are_asked_once_per_task_and_required_at_episode_start() {
    let (_env, obs) = first_observations(vec![7, 2, 7]);
    let mut core = PolicyCore::new(
        Suite::CheetahVel,
        vec![7, 2, 7],
        BackendSpec::new(BackendKind::Random, 0, 1)
            .build(Suite::CheetahVel)
            .unwrap(),
    )
    .unwrap();
    assert_eq!(core.missing_prompts(&obs), vec![2, 7]);
    assert!(matches!(core.act(&obs), Err(PolicyError::NoPrompt { .. })));
    for task in [2, 7] {
        let prompt = prompt_for(&core, task);
        assert!(core.add_prompt(&prompt));
    }
    assert!(core.missing_prompts(&obs).is_empty());
    let request = core.prompt_request(3, 2).unwrap();
    assert_eq!(
        request.target_return, 0.0,
        "a backend without a target asks with 0"
    );
    assert_eq!(
        request.prompt_len(),
        Ok(5),
        "a backend that reads no prompt asks for the paper's K*"
    );
    let actions = core.act(&obs).unwrap();
    assert_eq!(actions.len(), 18);
    assert!(actions.iter().all(|a| (-1.0..=1.0).contains(a)));
}

#[test]
fn the_same_episode_gets_the_same_actions_from_a_fresh_policy() {
    for kind in [BackendKind::Random, BackendKind::Expert] {
        let (_env, obs) = first_observations(vec![2]);
        let mut answers = Vec::new();
        for _ in 0..2 {
            let mut core = PolicyCore::new(
                Suite::CheetahVel,
                vec![2],
                BackendSpec::new(kind, 4, 2)
                    .build(Suite::CheetahVel)
                    .unwrap(),
            )
            .unwrap();
            let prompt = prompt_for(&core, 2);
            core.add_prompt(&prompt);
            answers.push(core.act(&obs).unwrap().to_vec());
        }
        assert_eq!(answers[0], answers[1], "{kind}");
    }
}

#[test]
fn bad_batches_and_names_are_typed_errors() {
    let (_env, obs) = first_observations(vec![2, 7]);
    let mut core = PolicyCore::new(
        Suite::CheetahVel,
        vec![2],
        BackendSpec::new(BackendKind::Random, 0, 1)
            .build(Suite::CheetahVel)
            .unwrap(),
    )
    .unwrap();
    assert!(matches!(
        core.act(&obs),
        Err(PolicyError::ObservationShape {
            got: 2,
            envs: 1,
            ..
        })
    ));
    assert!(matches!(
        "oracle".parse::<BackendKind>(),
        Err(PolicyError::UnknownBackend { .. })
    ));
    assert!(matches!(
        PolicyCore::new(
            Suite::CheetahVel,
            vec![40],
            BackendSpec::new(BackendKind::Random, 0, 1)
                .build(Suite::CheetahVel)
                .unwrap()
        ),
        Err(PolicyError::Sim(_))
    ));
}

/// A Prompt-DT policy asks for prompts with its target return (what a
/// zero-shot diffuser is conditioned on) and its checkpoint's K*.
#[test]
fn prompt_requests_carry_the_prompt_dt_target_return_and_length() {
    let checkpoint = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../data/checkpoints/cheetah-vel/prompt-dt");
    let spec = BackendSpec {
        checkpoint: Some(checkpoint),
        target_return: Some(-40.0),
        ..BackendSpec::new(BackendKind::PromptDt, 0, 1)
    };
    let core = PolicyCore::new(
        Suite::CheetahVel,
        vec![2],
        spec.build(Suite::CheetahVel).unwrap(),
    )
    .unwrap();
    let request = core.prompt_request(1, 2).unwrap();
    assert_eq!(
        (request.target_return, request.prompt_len()),
        (-40.0, Ok(5))
    );
}
