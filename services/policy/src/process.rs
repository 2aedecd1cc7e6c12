//! The `pd-policy` process: its arguments and what it runs, so that
//! `main.rs` only parses them and reports the outcome.

use clap::Parser;
use pd_protocol::{RunId, WaitStrategy, monotonic_ns};
use pd_sim::Suite;

use crate::{BackendKind, BackendSpec, PolicyCore, PolicyError, PolicyService, open_shm_channels};

/// Computes the actions of a batch of environments for one run of the Prompt
/// Diffuser runtime. Normally started by `pd launch`, which passes these arguments.
#[derive(Parser)]
#[command(name = "pd-policy", version)]
pub struct PolicyArgs {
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

pub fn run_process(args: PolicyArgs) -> Result<(), PolicyError> {
    let run = RunId::new(&args.run)?;
    let backend = BackendSpec {
        kind: args.backend,
        seed: args.seed,
        threads: args.threads,
        checkpoint: args.checkpoint.clone(),
        target_return: None,
    }
    .build(args.suite)?;
    let core = PolicyCore::new(args.suite, args.tasks, backend)?;
    pd_protocol::log_line(&format!(
        "pd-policy: {} backend, {} environments of {}",
        core.backend_name(),
        core.len(),
        args.suite
    ));
    let (mut observations, mut links) = open_shm_channels(&run, args.wait, args.latency)?;
    let pid = u64::from(std::process::id());
    // The instance is unique per process start; request ids apart from a predecessor's.
    let mut service = PolicyService::new(core, monotonic_ns() ^ pid, pid << 32);
    service.run(&mut observations, &mut links)?;
    Ok(())
}
