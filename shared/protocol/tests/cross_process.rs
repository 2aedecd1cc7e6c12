//! Two real processes in lockstep: the test binary re-runs itself as the env
//! side (selected by an environment variable), which publishes N observation
//! batches, each after the action that answers the one before.

mod common;

use std::process::Command;
use std::time::Duration;

use common::TestRun;
use pd_protocol::*;

const CHILD_RUN: &str = "PD_PROTOCOL_TEST_CHILD_RUN";
const STEPS: u64 = 200;
const OBS_DIM: usize = 27;
const ENVS: usize = 16;
const TIMEOUT: Duration = Duration::from_secs(5);

fn observations(step: u64) -> Vec<f32> {
    (0..ENVS * OBS_DIM)
        .map(|i| step as f32 + i as f32 * 1e-3)
        .collect()
}

/// The child's role; a no-op when run as an ordinary test.
#[test]
fn child_env_process() {
    let Ok(run) = std::env::var(CHILD_RUN) else {
        return;
    };
    let run = RunId::new(&run).unwrap();
    let node = create_node(&run, "child-env").unwrap();
    let actions = Receiver::<ActionBatch>::new(&node, &run, WaitStrategy::HOT_PATH).unwrap();
    let mut sender = Sender::<ObservationBatch>::new(&node, &run).unwrap();
    // No hot-path history: start once the parent's subscriber is there.
    let t0 = std::time::Instant::now();
    while sender.subscribers() == 0 {
        assert!(t0.elapsed() < TIMEOUT, "the parent never subscribed");
        std::thread::sleep(Duration::from_millis(1));
    }
    for step in 0..STEPS {
        sender
            .send_with(|m| m.write(step, OBS_DIM, &observations(step)))
            .unwrap();
        let answer = actions
            .receive(TIMEOUT)
            .unwrap()
            .expect("the parent stopped answering");
        assert_eq!(answer.step(), step);
    }
}

#[test]
fn batches_cross_processes_in_order() {
    let run = TestRun::new("xproc");
    {
        let node = create_node(&run.id, "parent-policy").unwrap();
        let receiver =
            Receiver::<ObservationBatch>::new(&node, &run.id, WaitStrategy::HOT_PATH).unwrap();
        let mut actions = Sender::<ActionBatch>::new(&node, &run.id).unwrap();
        let mut child = Command::new(std::env::current_exe().unwrap())
            .args([
                "--exact",
                "child_env_process",
                "--quiet",
                "--test-threads=1",
            ])
            .env(CHILD_RUN, run.id.as_str())
            .spawn()
            .unwrap();
        let mut latencies = Vec::new();
        for step in 0..STEPS {
            let batch = receiver.receive(TIMEOUT).unwrap().unwrap_or_else(|| {
                let _ = child.kill();
                panic!("step {step}: nothing from the child within {TIMEOUT:?}")
            });
            assert_eq!((batch.header().sequence, batch.step()), (step, step));
            assert_eq!(batch.observations(), &observations(step)[..]);
            assert!(batch.header().send_time_ns <= batch.receive_ns);
            latencies.push(batch.latency_ns());
            actions
                .send_with(|a| a.write(step, 1, &[0.0; ENVS]))
                .unwrap();
        }
        assert!(child.wait().unwrap().success(), "the child process failed");
        latencies.sort_unstable();
        eprintln!(
            "observation hop across processes: median {} ns",
            latencies[latencies.len() / 2]
        );
    }
    run.assert_clean_after_drop();
}
