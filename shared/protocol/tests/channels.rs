//! Every message through real iceoryx2 publish-subscribe, in one process.

mod common;

use std::time::Duration;

use common::TestRun;
use iceoryx2::prelude::*;
use pd_protocol::version::type_name_of;
use pd_protocol::*;

const TIMEOUT: Duration = Duration::from_secs(2);

/// Sends `message` and checks it arrives equal, stamped, and not before it was sent.
fn round_trip<T: Message + PartialEq>(run: &TestRun, message: T) {
    let node = create_node(&run.id, "roundtrip").unwrap();
    let receiver = Receiver::<T>::new(&node, &run.id, WaitStrategy::Block).unwrap();
    let mut sender = Sender::<T>::new(&node, &run.id).unwrap();
    for sequence in 0..3 {
        let header = sender.send(&message).unwrap();
        assert_eq!(header.sequence, sequence);
        let received = receiver
            .receive(TIMEOUT)
            .unwrap()
            .expect("no sample within the timeout");
        let mut expected = message;
        *expected.header_mut() = header;
        assert_eq!(*received, expected);
        assert!(header.send_time_ns > 0 && header.send_time_ns <= received.receive_ns);
    }
}

#[test]
fn observation_batch_round_trip() {
    let run = TestRun::new("obs");
    let mut m = ObservationBatch::zeroed();
    let values: Vec<f32> = (0..3 * 27).map(|i| i as f32 * 0.5).collect();
    m.write(41, 27, &values).unwrap();
    m.set_episode(1, 7, true, false).unwrap();
    m.set_episode(2, 3, false, true).unwrap();
    round_trip(&run, m);

    // The getters see what was written.
    assert_eq!(m.observations(), &values[..]);
    assert_eq!(m.observation(1), Some(&values[27..54]));
    assert_eq!(
        (m.episode(1), m.episode_start(1), m.done(2)),
        (Some(7), Some(true), Some(true))
    );
}

#[test]
fn action_batch_round_trip() {
    let run = TestRun::new("act");
    let mut m = ActionBatch::zeroed();
    let values: Vec<f32> = (0..MAX_ENVS * MAX_ACT_DIM).map(|i| -(i as f32)).collect();
    m.write(9, MAX_ACT_DIM, &values).unwrap();
    assert_eq!(
        m.action(MAX_ENVS - 1),
        Some(&values[(MAX_ENVS - 1) * MAX_ACT_DIM..])
    );
    round_trip(&run, m);
}

#[test]
fn prompt_request_and_prompt_round_trip() {
    let run = TestRun::new("prompt");
    round_trip(
        &run,
        PromptRequest::new(5, 2, 17, 812.5, 5, GeneratorId::Diffuser).unwrap(),
    );

    let mut p = Prompt::zeroed();
    p.reset(5, 2, 17, GeneratorId::Dataset, 20, 6).unwrap();
    for t in 0..MAX_PROMPT_TOKENS {
        let state: Vec<f32> = (0..20).map(|i| (t * 100 + i) as f32).collect();
        p.push_token(100.0 - t as f32, &state, &[t as f32; 6], t as u32)
            .unwrap();
    }
    assert_eq!(p.generator(), Ok(GeneratorId::Dataset));
    let third = p.token(2).unwrap();
    assert_eq!(
        (
            third.rtg,
            third.timestep,
            third.state[1],
            third.action.len()
        ),
        (98.0, 2, 201.0, 6)
    );
    round_trip(&run, p);
}

#[test]
fn telemetry_round_trip() {
    let run = TestRun::new("telemetry");
    let mut frame = RolloutFrame::zeroed();
    frame.env = 3;
    frame.episode = 2;
    frame.step = 150;
    frame.reward = -0.25;
    frame.return_so_far = 33.0;
    frame.set_action(&[0.1, 0.2, 0.3, 0.4]).unwrap();
    frame
        .set_body_positions(&(0..13 * 3).map(|i| i as f32).collect::<Vec<_>>())
        .unwrap();
    round_trip(&run, frame);

    let mut episode = EpisodeResult::zeroed();
    episode.env = 1;
    episode.task = 41;
    episode.episode_return = 1234.5;
    episode.length = 200;
    episode.set_success(true);
    round_trip(&run, episode);

    let mut denoise = DenoiseFrame::zeroed();
    denoise.request_id = 5;
    denoise.k = 17;
    denoise.total_steps = 100;
    denoise
        .write(
            39,
            4,
            &(0..MAX_PROMPT_TOKENS * 44)
                .map(|i| i as f32)
                .collect::<Vec<_>>(),
        )
        .unwrap();
    round_trip(&run, denoise);

    round_trip(
        &run,
        LatencySample::new(Hop::StepRoundTrip, 12, 1_000, 81_000),
    );
    run.assert_clean_after_drop();
}

#[test]
fn two_runs_do_not_cross() {
    let (a, b) = (TestRun::new("iso-a"), TestRun::new("iso-b"));
    let node = create_node(&a.id, "a").unwrap();
    let node_b = create_node(&b.id, "b").unwrap();
    let rx_a = Receiver::<ActionBatch>::new(&node, &a.id, WaitStrategy::Spin).unwrap();
    let rx_b = Receiver::<ActionBatch>::new(&node_b, &b.id, WaitStrategy::Spin).unwrap();
    let mut tx_a = Sender::<ActionBatch>::new(&node, &a.id).unwrap();
    tx_a.send_with(|m| m.write(1, 1, &[1.0])).unwrap();
    assert_eq!(rx_a.receive(TIMEOUT).unwrap().unwrap().step(), 1);
    assert!(rx_b.receive(Duration::from_millis(50)).unwrap().is_none());
}

#[test]
fn every_wait_strategy_receives_and_times_out() {
    let run = TestRun::new("wait");
    let node = create_node(&run.id, "wait").unwrap();
    for strategy in [
        WaitStrategy::Spin,
        WaitStrategy::Block,
        WaitStrategy::Yield,
        WaitStrategy::HOT_PATH,
    ] {
        let rx = Receiver::<ObservationBatch>::new(&node, &run.id, strategy).unwrap();
        let t0 = std::time::Instant::now();
        assert!(rx.receive(Duration::from_millis(20)).unwrap().is_none());
        assert!(t0.elapsed() >= Duration::from_millis(20));
        // Sent from another thread (ipc ports are not `Send`: it has its own
        // node) while the receiver waits: blocks, for `Block`.
        let received = std::sync::Barrier::new(2);
        std::thread::scope(|s| {
            s.spawn(|| {
                let node = create_node(&run.id, "wait-sender").unwrap();
                let mut tx = Sender::<ObservationBatch>::new(&node, &run.id).unwrap();
                std::thread::sleep(Duration::from_millis(10));
                tx.send_with(|m| m.write(7, 1, &[7.0])).unwrap();
                received.wait();
            });
            let got = rx.receive(TIMEOUT).unwrap();
            received.wait();
            assert_eq!(
                got.expect("a sample").observations(),
                &[7.0],
                "{strategy:?}"
            );
        });
    }
}

#[test]
fn sender_counts_subscribers_and_refuses_a_failed_fill() {
    let run = TestRun::new("subs");
    let node = create_node(&run.id, "subs").unwrap();
    let mut tx = Sender::<ActionBatch>::new(&node, &run.id).unwrap();
    assert_eq!(tx.subscribers(), 0);
    let rx = Receiver::<ActionBatch>::new(&node, &run.id, WaitStrategy::Spin).unwrap();
    assert_eq!(tx.subscribers(), 1);
    let err = tx.send_with(|m| m.write(0, 9, &[0.0; 9])).unwrap_err();
    assert!(matches!(err, ProtocolError::Capacity { .. }));
    assert!(
        rx.try_receive().unwrap().is_none(),
        "a failed fill sends nothing"
    );
    assert_eq!(tx.send_with(|m| m.write(0, 1, &[0.0])).unwrap().sequence, 0);
}

/// Same type name as this build's `ObservationBatch`, another size: a build
/// that added a field.
#[repr(C)]
#[derive(Debug, Clone, Copy)]
struct GrownObservationBatch {
    inner: ObservationBatch,
    extra: u64,
}
unsafe impl ZeroCopySend for GrownObservationBatch {
    unsafe fn type_name() -> &'static str {
        type_name_of::<ObservationBatch>()
    }
}

/// Same size as this build's `ObservationBatch`, another fingerprint: a build
/// that reordered fields or bumped the layout revision.
#[repr(C)]
#[derive(Debug, Clone, Copy)]
struct OtherRevisionObservationBatch(ObservationBatch);
unsafe impl ZeroCopySend for OtherRevisionObservationBatch {
    unsafe fn type_name() -> &'static str {
        "pd_protocol::ObservationBatch@0000000000000000"
    }
}

fn create_foreign<T: core::fmt::Debug + ZeroCopySend>(
    node: &Node<ipc::Service>,
    run: &RunId,
) -> qos::PubSubService<T> {
    let qos = Channel::Observations.qos();
    let name = ServiceName::new(&Channel::Observations.service_name(run)).unwrap();
    node.service_builder(&name)
        .publish_subscribe::<T>()
        .subscriber_max_buffer_size(qos.subscriber_max_buffer_size)
        .history_size(qos.history_size)
        .max_publishers(qos.max_publishers)
        .max_subscribers(qos.max_subscribers)
        .max_nodes(qos.max_nodes)
        .enable_safe_overflow(qos.enable_safe_overflow)
        .subscriber_max_borrowed_samples(qos.subscriber_max_borrowed_samples)
        .create()
        .unwrap()
}

fn assert_refused(run: &TestRun, node: &Node<ipc::Service>) {
    let err = match Receiver::<ObservationBatch>::new(node, &run.id, WaitStrategy::Block) {
        Ok(_) => panic!("a service of another layout was opened"),
        Err(e) => e,
    };
    let service = Channel::Observations.service_name(&run.id);
    assert!(
        matches!(&err, ProtocolError::IncompatibleBuild { service: s, .. } if *s == service),
        "{err:?}"
    );
    let text = err.to_string();
    assert!(
        text.contains("built from different protocol layouts") && text.contains("rebuild both"),
        "{text}"
    );
}

#[test]
fn a_different_layout_is_refused_with_a_clear_error() {
    let run = TestRun::new("layout");
    let node = create_node(&run.id, "other-build").unwrap();
    {
        let _service = create_foreign::<GrownObservationBatch>(&node, &run.id);
        assert_refused(&run, &node);
    }
    {
        let _service = create_foreign::<OtherRevisionObservationBatch>(&node, &run.id);
        assert_refused(&run, &node);
    }
}

#[test]
fn smaller_qos_is_refused_with_a_clear_error() {
    let run = TestRun::new("qos");
    let node = create_node(&run.id, "old-build").unwrap();
    let name = ServiceName::new(&Channel::Actions.service_name(&run.id)).unwrap();
    let _service = node
        .service_builder(&name)
        .publish_subscribe::<ActionBatch>()
        .subscriber_max_buffer_size(1)
        .enable_safe_overflow(true)
        .create()
        .unwrap();
    let err = Sender::<ActionBatch>::new(&node, &run.id)
        .err()
        .expect("opened a service with a smaller buffer");
    assert!(
        matches!(err, ProtocolError::IncompatibleQos { .. }),
        "{err:?}"
    );
}

#[test]
fn nothing_of_the_run_is_left_after_drop() {
    let run = TestRun::new("residue");
    {
        let node = create_node(&run.id, "residue").unwrap();
        let rx = Receiver::<Prompt>::new(&node, &run.id, WaitStrategy::Block).unwrap();
        let mut tx = Sender::<Prompt>::new(&node, &run.id).unwrap();
        tx.send(&Prompt::zeroed()).unwrap();
        let _sample = rx.receive(TIMEOUT).unwrap().unwrap();
        // The run's files exist while it lives, under its own prefix ...
        assert!(
            !run.leftovers().is_empty(),
            "no files carry the run's prefix: the residue check would prove nothing"
        );
    }
    // ... and none once everything is dropped.
    run.assert_clean_after_drop();
}

/// A service config a killed creator left unfinished (written, never made
/// read-only) no longer blocks the run: the next `Sender` of that channel
/// removes it once it is older than iceoryx2's creation timeout and creates
/// the service afresh, where iceoryx2 alone fails with `HangsInCreation`.
#[test]
fn a_service_config_left_unfinished_by_a_killed_creator_is_replaced() {
    use std::os::unix::fs::PermissionsExt;
    let run = TestRun::new("unfinished");
    let node = create_node(&run.id, "creator").unwrap();
    let configs = || -> Vec<(std::path::PathBuf, Vec<u8>)> {
        run.leftovers()
            .into_iter()
            .filter(|p| p.to_string_lossy().ends_with(".service"))
            .map(|p| {
                let bytes = std::fs::read(&p).unwrap();
                (p, bytes)
            })
            .collect()
    };
    let sender = Sender::<ActionBatch>::new(&node, &run.id).unwrap();
    let written = configs();
    assert_eq!(
        written.len(),
        2,
        "the channel and its wake-up event: {written:?}"
    );
    drop(sender);
    assert!(
        configs().is_empty(),
        "dropping the last port removes the configs"
    );

    // What a creator killed mid-creation leaves: the configs, owner
    // read-write, a second old.
    let old = std::time::SystemTime::now() - Duration::from_secs(5);
    for (path, bytes) in &written {
        std::fs::write(path, bytes).unwrap();
        std::fs::set_permissions(path, std::fs::Permissions::from_mode(0o600)).unwrap();
        std::fs::File::options()
            .write(true)
            .open(path)
            .unwrap()
            .set_modified(old)
            .unwrap();
    }
    let mut sender = Sender::<ActionBatch>::new(&node, &run.id).unwrap();
    let receiver = Receiver::<ActionBatch>::new(&node, &run.id, WaitStrategy::Block).unwrap();
    sender.send(&ActionBatch::zeroed()).unwrap();
    assert!(receiver.receive(TIMEOUT).unwrap().is_some());
    drop((sender, receiver, node));
    run.assert_clean_after_drop();
}
