//! `pd-policy`: the policy process. Wires [`pd_policy::PolicyCore`] to the
//! run's channels: says hello until observations come, asks the prompt
//! service for the prompts of the tasks whose episodes start (once per task),
//! and answers every observation batch with one action batch.

use std::collections::BTreeMap;
use std::process::ExitCode;
use std::time::{Duration, Instant};

use clap::Parser;
use pd_policy::{BackendKind, BackendSpec, PolicyCore, PolicyError};
use pd_protocol::qos::{POLL_INTERVAL, RETRY_INTERVAL};
use pd_protocol::{
    ActionBatch, Hop, LatencyLog, Message, MessageHeader, ObservationBatch, Prompt, PromptRequest,
    ProtocolError, Receiver, RunId, RunNode, Sender, WaitStrategy, create_node, monotonic_ns,
};
use pd_sim::Suite;

/// Computes the actions of a batch of environments for one run of the Prompt
/// Diffuser runtime. Normally started by `pd launch`, which passes these arguments.
#[derive(Parser)]
#[command(name = "pd-policy", version)]
struct Args {
    /// The run id: every channel of the run is named after it.
    #[arg(long)]
    run: String,
    /// The suite the environments run.
    #[arg(long)]
    suite: Suite,
    /// The task of each environment, comma-separated, as the env process has them.
    #[arg(long, value_delimiter = ',', required = true)]
    tasks: Vec<usize>,
    /// random, expert (pd-sim's data-collection expert) or prompt-dt (a checkpoint of `pd train dt`).
    #[arg(long, default_value = "random")]
    backend: BackendKind,
    /// The checkpoint folder of the prompt-dt backend.
    #[arg(long)]
    checkpoint: Option<std::path::PathBuf>,
    /// Seed of the policy's randomness.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Threads the backend may use.
    #[arg(long, default_value_t = 1)]
    threads: usize,
    /// How to wait for observations: spin, block, yield or spin-then-block:<µs>.
    #[arg(long, default_value_t = WaitStrategy::HOT_PATH)]
    wait: WaitStrategy,
    /// Publish latency samples (observation transport, policy compute, prompt round trip).
    #[arg(long)]
    latency: bool,
}

fn main() -> ExitCode {
    pd_numerics::threads::settle_candle_threads();
    match run(Args::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            pd_protocol::log_line(&format!("pd-policy: error: {e}"));
            ExitCode::FAILURE
        }
    }
}

/// The iceoryx2 ends the policy talks to the prompt service with.
struct PromptClient {
    requests: Sender<PromptRequest>,
    prompts: Receiver<Prompt>,
    next_id: u64,
}

impl PromptClient {
    /// Asks for the prompts of `tasks` until all have come, asking again every
    /// [`RETRY_INTERVAL`] (a prompt service that starts or restarts late
    /// misses an ask). `false` when a termination request came first.
    fn fetch(
        &mut self,
        core: &mut PolicyCore,
        tasks: &[usize],
        latency: &mut LatencyLog,
        node: &RunNode,
    ) -> Result<bool, PolicyError> {
        let mut pending: BTreeMap<u64, (usize, MessageHeader)> = BTreeMap::new();
        for &task in tasks {
            self.next_id += 1;
            pending.insert(
                self.next_id,
                (
                    task,
                    self.requests
                        .send(&core.prompt_request(self.next_id, task)?)?,
                ),
            );
        }
        let mut asked = Instant::now();
        while !pending.is_empty() {
            if node.wait(Duration::ZERO).is_err() {
                return Ok(false);
            }
            if asked.elapsed() >= RETRY_INTERVAL {
                for (&id, (task, sent)) in pending.iter_mut() {
                    *sent = self.requests.send(&core.prompt_request(id, *task)?)?;
                }
                asked = Instant::now();
            }
            let received = match self.prompts.receive(RETRY_INTERVAL) {
                Err(ProtocolError::Interrupted) => return Ok(false),
                received => received?,
            };
            let Some(prompt) = received else { continue };
            if let Some((_, sent)) = pending.remove(&prompt.request_id) {
                latency.record(
                    Hop::Prompt,
                    prompt.header().sequence,
                    prompt.header().send_time_ns,
                    prompt.receive_ns,
                )?;
                latency.record(
                    Hop::PromptRoundTrip,
                    sent.sequence,
                    sent.send_time_ns,
                    prompt.receive_ns,
                )?;
                core.add_prompt(&prompt);
            }
        }
        Ok(true)
    }
}

fn run(args: Args) -> Result<(), PolicyError> {
    let run = RunId::new(&args.run)?;
    let backend = BackendSpec {
        kind: args.backend,
        seed: args.seed,
        threads: args.threads,
        checkpoint: args.checkpoint.clone(),
        target_return: None,
    }
    .build(args.suite)?;
    let mut core = PolicyCore::new(args.suite, args.tasks, backend)?;
    pd_protocol::log_line(&format!(
        "pd-policy: {} backend, {} environments of {}",
        core.backend_name(),
        core.len(),
        args.suite
    ));
    let node = create_node(&run, "policy")?;
    let observations = Receiver::<ObservationBatch>::new(&node, &run, args.wait)?;
    let mut actions = Sender::<ActionBatch>::new(&node, &run)?;
    let mut prompts = PromptClient {
        requests: Sender::new(&node, &run)?,
        prompts: Receiver::new(&node, &run, WaitStrategy::RARE)?,
        // Ids of this process's requests, apart from a predecessor's.
        next_id: u64::from(std::process::id()) << 32,
    };
    let mut latency = LatencyLog::new(&node, &run, args.latency)?;
    // Unique per process start: tells the env process that a policy (re)started.
    let instance = monotonic_ns() ^ u64::from(std::process::id());
    let mut last_heard = Instant::now() - RETRY_INTERVAL;
    while node.wait(Duration::ZERO).is_ok() {
        if last_heard.elapsed() >= RETRY_INTERVAL {
            actions.send_with(|a| {
                a.write_hello(instance);
                Ok(())
            })?;
            last_heard = Instant::now();
        }
        let received = match observations.receive(POLL_INTERVAL.min(RETRY_INTERVAL)) {
            Err(ProtocolError::Interrupted) => break,
            received => received?,
        };
        let Some(batch) = received else { continue };
        last_heard = Instant::now();
        latency.record(
            Hop::Observations,
            batch.header().sequence,
            batch.header().send_time_ns,
            batch.receive_ns,
        )?;
        let missing = core.missing_prompts(&batch);
        if !missing.is_empty() && !prompts.fetch(&mut core, &missing, &mut latency, &node)? {
            break;
        }
        let act_dim = core.act_dim();
        let answer = core.act(&batch)?;
        let sent = actions.send_with(|a| a.write(batch.step(), act_dim, answer))?;
        latency.record(
            Hop::PolicyCompute,
            batch.header().sequence,
            batch.receive_ns,
            sent.send_time_ns,
        )?;
    }
    Ok(())
}
