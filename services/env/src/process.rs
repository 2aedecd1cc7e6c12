//! The `pd-env` process: its arguments and what it runs, so that
//! `main.rs` only parses them and reports the outcome.

use clap::Parser;
use pd_protocol::{RunId, WaitStrategy};
use pd_sim::Suite;

use crate::{EnvBatch, EnvConfig, EnvError, EnvService, Pacing, ShmChannels};

/// Steps a batch of environments for one run of the Prompt Diffuser runtime.
/// Normally started by `pd launch`, which passes these arguments.
#[derive(Parser)]
#[command(name = "pd-env", version)]
pub struct EnvArgs {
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

pub fn run_process(args: EnvArgs) -> Result<(), EnvError> {
    let run = RunId::new(&args.run)?;
    let mut env = EnvBatch::new(EnvConfig {
        suite: args.suite,
        tasks: args.tasks,
        episodes: args.episodes,
        seed: args.seed,
        completed: args.completed,
        threads: args.threads,
    })?;
    if args.rollout {
        env.record_rollout();
    }
    let mut channels = ShmChannels::open(&run, args.wait, args.rollout, args.latency)?;
    EnvService::new(env, args.pacing).run(&mut channels)?;
    Ok(())
}
