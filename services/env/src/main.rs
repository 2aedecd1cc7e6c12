//! `pd-env`: the environment process. Wires [`pd_env::EnvBatch`] to the
//! run's channels: waits for a policy's hello, publishes observations,
//! steps with the actions that answer them, publishes episode results (and
//! rollout frames and latency samples when asked), then keeps its
//! publishers alive until the launcher ends it (iceoryx2 drops the unread
//! samples of a publisher that goes away).

use std::process::ExitCode;
use std::time::{Duration, Instant};

use clap::Parser;
use pd_env::{EnvBatch, EnvConfig, EnvError, Pacing};
use pd_protocol::qos::POLL_INTERVAL;
use pd_protocol::{
    ActionBatch, EpisodeResult, Hop, LatencyLog, Message, MessageHeader, ObservationBatch,
    ProtocolError, Receiver, RolloutFrame, RunId, Sender, WaitStrategy, create_node, monotonic_ns,
};
use pd_sim::Suite;

/// Steps a batch of environments for one run of the Prompt Diffuser runtime.
/// Normally started by `pd launch`, which passes these arguments.
#[derive(Parser)]
#[command(name = "pd-env", version)]
struct Args {
    /// The run id: every channel of the run is named after it.
    #[arg(long)]
    run: String,
    /// cheetah-dir, cheetah-vel, ant-dir, ant-dir-ood or reach.
    #[arg(long)]
    suite: Suite,
    /// The task of each environment, comma-separated (one environment per entry).
    #[arg(long, value_delimiter = ',', required = true)]
    tasks: Vec<usize>,
    /// Episodes per environment.
    #[arg(long, default_value_t = 1)]
    episodes: u32,
    /// Seed of the resets.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Per environment, episodes already played (a restart resumes after them).
    #[arg(long, value_delimiter = ',')]
    completed: Vec<u32>,
    /// lockstep, or realtime:<steps per second>.
    #[arg(long, default_value = "lockstep")]
    pacing: Pacing,
    /// How to wait for actions: spin, block, yield or spin-then-block:<µs>.
    #[arg(long, default_value_t = WaitStrategy::HOT_PATH)]
    wait: WaitStrategy,
    /// Threads that step the batch.
    #[arg(long, default_value_t = 1)]
    threads: usize,
    /// Publish a rollout frame per environment and step.
    #[arg(long)]
    rollout: bool,
    /// Publish latency samples (action transport, env step, step round trip).
    #[arg(long)]
    latency: bool,
}

fn main() -> ExitCode {
    match run(Args::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            pd_protocol::log_line(&format!("pd-env: error: {e}"));
            ExitCode::FAILURE
        }
    }
}

fn run(args: Args) -> Result<(), EnvError> {
    let run = RunId::new(&args.run)?;
    let config = EnvConfig {
        suite: args.suite,
        tasks: args.tasks,
        episodes: args.episodes,
        seed: args.seed,
        completed: args.completed,
        threads: args.threads,
    };
    let mut env = EnvBatch::new(config)?;
    if args.rollout {
        env.record_rollout();
    }
    let node = create_node(&run, "env")?;
    let mut observations = Sender::<ObservationBatch>::new(&node, &run)?;
    let actions = Receiver::<ActionBatch>::new(&node, &run, args.wait)?;
    let mut episodes = Sender::<EpisodeResult>::new(&node, &run)?;
    let mut rollout = if args.rollout {
        Some(Sender::<RolloutFrame>::new(&node, &run)?)
    } else {
        None
    };
    let mut latency = LatencyLog::new(&node, &run, args.latency)?;

    let mut policy: Option<u64> = None;
    let mut sent = MessageHeader::default();
    let mut finished = Vec::new();
    let mut held = vec![0.0f32; env.len() * env.act_dim()];
    let mut missed = 0u64;
    let mut deadline: Option<Instant> = None;
    while !env.is_finished() && node.wait(Duration::ZERO).is_ok() {
        let timeout = deadline.map_or(POLL_INTERVAL, |d| {
            d.saturating_duration_since(Instant::now())
                .min(POLL_INTERVAL)
        });
        let received = match actions.receive(timeout) {
            Err(ProtocolError::Interrupted) => break,
            received => received?,
        };
        let answer = match received {
            Some(a) => match a.hello_instance() {
                Some(instance) if policy != Some(instance) => {
                    if policy.is_some() {
                        let rerun = env.restart_episodes();
                        pd_protocol::log_line(&format!(
                            "pd-env: a new policy process answered at step {}: rerunning the interrupted episodes {rerun:?} (env, episode)",
                            env.step_index()
                        ));
                    }
                    policy = Some(instance);
                    sent = observations.send_with(|o| env.write_observations(o))?;
                    deadline = args.pacing.period().map(|p| Instant::now() + p);
                    continue;
                }
                Some(_) => continue,
                // Answers to an earlier step (late in realtime mode) are dropped.
                None if a.step() != env.step_index() || policy.is_none() => continue,
                None => Some(a),
            },
            None => None,
        };
        if let Some(a) = &answer {
            latency.record(
                Hop::Actions,
                a.header().sequence,
                a.header().send_time_ns,
                a.receive_ns,
            )?;
            latency.record(
                Hop::StepRoundTrip,
                sent.sequence,
                sent.send_time_ns,
                a.receive_ns,
            )?;
        }
        let step_started = monotonic_ns();
        match (&answer, deadline) {
            (Some(a), _) => {
                env.step(a.actions(), a.act_dim(), &mut finished)?;
                held.copy_from_slice(a.actions());
            }
            (None, Some(d)) if Instant::now() >= d => {
                missed += 1;
                env.step(&held, env.act_dim(), &mut finished)?;
            }
            (None, _) => continue,
        }
        drop(answer);
        latency.record(Hop::EnvStep, sent.sequence, step_started, monotonic_ns())?;
        if let Some(frames) = &mut rollout {
            for frame in env.rollout_frames() {
                frames.send(frame)?;
            }
        }
        for result in finished.drain(..) {
            episodes.send(&result)?;
        }
        if env.is_finished() {
            break;
        }
        if let Some(d) = deadline {
            std::thread::sleep(d.saturating_duration_since(Instant::now()));
            deadline = Some(d + args.pacing.period().unwrap_or_default());
        }
        sent = observations.send_with(|o| env.write_observations(o))?;
    }
    if let Pacing::Realtime { hz } = args.pacing {
        pd_protocol::log_line(&format!(
            "pd-env: realtime at {hz} steps/s: {} steps, {missed} deadlines missed (the last actions were held)",
            env.step_index()
        ));
    }
    // Until the launcher has read the results and ends the run.
    while node.wait(POLL_INTERVAL).is_ok() {}
    Ok(())
}
