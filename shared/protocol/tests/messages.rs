//! Message helpers without transport: capacities, shapes, the versioned type names.

use pd_protocol::version::type_name_of;
use pd_protocol::*;

#[test]
fn oversize_and_misshapen_slices_are_refused_not_panicked_on() {
    let mut obs = ObservationBatch::zeroed();
    let too_many_envs = vec![0.0; (MAX_ENVS + 1) * 20];
    assert_eq!(
        obs.write(0, 20, &too_many_envs),
        Err(ProtocolError::Capacity {
            what: "observation batch",
            len: MAX_ENVS + 1,
            capacity: MAX_ENVS
        })
    );
    assert!(matches!(
        obs.write(0, MAX_OBS_DIM + 1, &[0.0; MAX_OBS_DIM + 1]),
        Err(ProtocolError::Capacity { .. })
    ));
    assert!(matches!(
        obs.write(0, 20, &[0.0; 21]),
        Err(ProtocolError::Shape { .. })
    ));
    assert!(matches!(
        obs.write(0, 0, &[]),
        Err(ProtocolError::Shape { .. })
    ));
    obs.write(3, 2, &[1.0, 2.0, 3.0, 4.0]).unwrap();
    assert!(matches!(
        obs.set_episode(2, 0, true, false),
        Err(ProtocolError::OutOfRange {
            index: 2,
            len: 2,
            ..
        })
    ));
    assert_eq!(obs.observation(2), None);

    let mut act = ActionBatch::zeroed();
    assert!(matches!(
        act.write(0, MAX_ACT_DIM + 1, &[0.0; MAX_ACT_DIM + 1]),
        Err(ProtocolError::Capacity { .. })
    ));
    assert!(matches!(
        act.write(0, 8, &vec![0.0; 8 * (MAX_ENVS + 1)]),
        Err(ProtocolError::Capacity { .. })
    ));

    let mut prompt = Prompt::zeroed();
    assert!(matches!(
        prompt.reset(0, 0, 0, GeneratorId::Diffuser, 40, 4),
        Err(ProtocolError::Capacity { .. })
    ));
    prompt.reset(0, 0, 0, GeneratorId::Diffuser, 3, 2).unwrap();
    assert!(matches!(
        prompt.push_token(0.0, &[0.0; 4], &[0.0; 2], 0),
        Err(ProtocolError::Shape { .. })
    ));
    for t in 0..MAX_PROMPT_TOKENS {
        prompt
            .push_token(t as f32, &[0.0; 3], &[0.0; 2], t as u32)
            .unwrap();
    }
    assert_eq!(
        prompt.push_token(0.0, &[0.0; 3], &[0.0; 2], 0),
        Err(ProtocolError::Capacity {
            what: "prompt tokens",
            len: MAX_PROMPT_TOKENS + 1,
            capacity: MAX_PROMPT_TOKENS
        })
    );

    let mut frame = RolloutFrame::zeroed();
    assert!(matches!(
        frame.set_action(&[0.0; MAX_ACT_DIM + 1]),
        Err(ProtocolError::Capacity { .. })
    ));
    assert!(matches!(
        frame.set_body_positions(&vec![0.0; 3 * (MAX_BODIES + 1)]),
        Err(ProtocolError::Capacity { .. })
    ));
    assert!(matches!(
        frame.set_body_positions(&[0.0; 4]),
        Err(ProtocolError::Shape { .. })
    ));

    let mut denoise = DenoiseFrame::zeroed();
    assert!(matches!(
        denoise.write(3, 2, &[0.0; 6 * (MAX_PROMPT_TOKENS + 1)]),
        Err(ProtocolError::Capacity { .. })
    ));
    assert!(matches!(
        denoise.write(3, 2, &[0.0; 7]),
        Err(ProtocolError::Shape { .. })
    ));
}

#[test]
fn a_denoise_frame_holds_its_estimate_beside_x_k_where_both_fit() {
    let mut frame = DenoiseFrame::zeroed();
    let x: Vec<f32> = (0..12).map(|v| v as f32).collect();
    let estimate: Vec<f32> = (0..12).map(|v| -(v as f32)).collect();
    frame.write(3, 2, &x).unwrap();
    assert_eq!(frame.estimate(), None, "no estimate until one is written");
    assert!(frame.estimate_fits());
    frame.write_estimate(&estimate).unwrap();
    assert_eq!(frame.values(), &x[..], "x^k unchanged");
    assert_eq!(frame.estimate(), Some(&estimate[..]));
    assert!(matches!(
        frame.write_estimate(&estimate[..6]),
        Err(ProtocolError::Shape { .. })
    ));
    frame.write(3, 2, &x).unwrap();
    assert_eq!(frame.estimate(), None, "a new x^k drops the old estimate");

    // More than half the capacity (21 tokens of the widest suite): x^k alone.
    let long = vec![0.0; (MAX_OBS_DIM + MAX_ACT_DIM + 1) * (MAX_PROMPT_TOKENS / 2 + 1)];
    frame.write(MAX_OBS_DIM, MAX_ACT_DIM, &long).unwrap();
    assert!(!frame.estimate_fits());
    assert!(matches!(
        frame.write_estimate(&long),
        Err(ProtocolError::Capacity { .. })
    ));
    assert_eq!(frame.estimate(), None);
}

#[test]
fn a_prompt_request_asks_for_one_to_max_tokens() {
    for len in [1, 5, MAX_PROMPT_TOKENS] {
        assert_eq!(
            PromptRequest::new(1, 0, 2, -50.0, len, GeneratorId::Dataset)
                .unwrap()
                .prompt_len(),
            Ok(len)
        );
    }
    assert_eq!(
        PromptRequest::new(1, 0, 2, -50.0, 0, GeneratorId::Dataset),
        Err(ProtocolError::UnknownValue {
            what: "prompt length (K*, at least 1)",
            value: 0
        })
    );
    assert_eq!(
        PromptRequest::new(1, 0, 2, -50.0, MAX_PROMPT_TOKENS + 1, GeneratorId::Dataset),
        Err(ProtocolError::Capacity {
            what: "prompt length (K*)",
            len: MAX_PROMPT_TOKENS + 1,
            capacity: MAX_PROMPT_TOKENS
        })
    );
    // A zeroed request, as a peer that never set the length would send it, is refused when read.
    assert!(PromptRequest::zeroed().prompt_len().is_err());
}

#[test]
fn unknown_enum_values_are_errors() {
    assert!(matches!(
        GeneratorId::from_u8(9),
        Err(ProtocolError::UnknownValue { value: 9, .. })
    ));
    assert!(matches!(
        Hop::from_u8(200),
        Err(ProtocolError::UnknownValue { value: 200, .. })
    ));
    assert_eq!(Hop::from_u8(Hop::Prompt as u8), Ok(Hop::Prompt));
}

#[test]
fn every_type_name_carries_the_protocol_fingerprint() {
    let suffix = format!("@{PROTOCOL_FINGERPRINT:016x}");
    let names = [
        type_name_of::<ObservationBatch>(),
        type_name_of::<ActionBatch>(),
        type_name_of::<PromptRequest>(),
        type_name_of::<Prompt>(),
        type_name_of::<RolloutFrame>(),
        type_name_of::<EpisodeResult>(),
        type_name_of::<DenoiseFrame>(),
        type_name_of::<LatencySample>(),
    ];
    for name in names {
        assert!(
            name.starts_with("pd_protocol::") && name.ends_with(&suffix),
            "{name}"
        );
    }
    assert_eq!(
        type_name_of::<ObservationBatch>(),
        format!("pd_protocol::ObservationBatch{suffix}")
    );
}

#[test]
fn run_ids_are_validated() {
    for bad in ["", "Upper", "a/b", "a b", "-lead", &"x".repeat(33)] {
        let err = RunId::new(bad).unwrap_err();
        assert!(matches!(err, ProtocolError::InvalidRunId { .. }), "{bad:?}");
        assert!(err.to_string().contains("run id"), "{err}");
    }
    let run = RunId::new("exp-7_a").unwrap();
    assert_eq!(
        Channel::Observations.service_name(&run),
        "pd/exp-7_a/observations"
    );
    assert_eq!(
        Channel::Denoise.service_name(&run),
        "pd/exp-7_a/telemetry/denoise"
    );
    assert_eq!(
        Channel::Actions.wake_event_name(&run),
        "pd/exp-7_a/actions/wake"
    );
}

#[test]
fn monotonic_clock_moves_forward() {
    let a = monotonic_ns();
    let b = monotonic_ns();
    assert!(a > 0 && b >= a);
}

#[test]
fn hellos_rewards_wait_strategies_and_episode_seeds() {
    let mut act = ActionBatch::zeroed();
    act.write_hello(42);
    assert_eq!(act.hello_instance(), Some(42));
    act.write(3, 2, &[0.5, -0.5]).unwrap();
    assert_eq!(act.hello_instance(), None);

    let mut obs = ObservationBatch::zeroed();
    obs.write(0, 1, &[1.0, 2.0]).unwrap();
    obs.set_reward(1, -0.25).unwrap();
    assert_eq!(
        (obs.reward(0), obs.reward(1), obs.reward(2)),
        (Some(0.0), Some(-0.25), None)
    );
    assert!(matches!(
        obs.set_reward(2, 1.0),
        Err(ProtocolError::OutOfRange { .. })
    ));

    for text in ["spin", "block", "yield", "spin-then-block:50"] {
        assert_eq!(text.parse::<WaitStrategy>().unwrap().to_string(), text);
    }
    assert_eq!(
        "spin-then-block:50".parse::<WaitStrategy>(),
        Ok(WaitStrategy::HOT_PATH)
    );
    assert!(matches!(
        "spin-then-block:soon".parse::<WaitStrategy>(),
        Err(ProtocolError::InvalidWaitStrategy { .. })
    ));

    assert_eq!(episode_seed(1, 2, 3), episode_seed(1, 2, 3));
    assert_ne!(episode_seed(1, 2, 3), episode_seed(1, 3, 2));
    assert_ne!(episode_seed(1, 2, 3), episode_seed(2, 2, 3));
    assert!(Hop::ALL.iter().all(|&h| Hop::from_u8(h as u8) == Ok(h)));
}
