//! `pd-prompt`: the prompt process. Answers every prompt request of the run
//! with its backend, publishing the backend's denoise frames on the
//! telemetry topic as they come.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use clap::Parser;
use pd_data::Quality;
use pd_prompt::{DatasetPrompts, PromptBackend, PromptError};
use pd_protocol::qos::POLL_INTERVAL;
use pd_protocol::{DenoiseFrame, Hop, LatencyLog, Message, Prompt, PromptRequest, ProtocolError, Receiver, RunId, Sender, WaitStrategy, create_node};

/// Answers the prompt requests of one run of the Prompt Diffuser runtime.
/// Normally started by `pd launch`, which passes these arguments.
#[derive(Parser)]
#[command(name = "pd-prompt", version)]
struct Args {
    /// The run id: every channel of the run is named after it.
    #[arg(long)]
    run: String,
    /// dataset: the tail of an episode of the task's few-shot data.
    #[arg(long, default_value = "dataset", value_parser = ["dataset"])]
    backend: String,
    /// The data root holding {suite}/task{III}-{quality}.safetensors.
    #[arg(long, default_value = "data/fewshot")]
    data: PathBuf,
    /// Which dataset quality the prompts come from: expert, medium or random.
    #[arg(long, default_value = "expert")]
    quality: Quality,
    /// Seed of the choice of prompt episode.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Publish latency samples (request transport).
    #[arg(long)]
    latency: bool,
}

fn main() -> ExitCode {
    match run(Args::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("pd-prompt: error: {e}");
            ExitCode::FAILURE
        }
    }
}

fn run(args: Args) -> Result<(), PromptError> {
    let run = RunId::new(&args.run)?;
    let mut backend = DatasetPrompts::new(&args.data, args.quality, args.seed);
    eprintln!("pd-prompt: {} backend, {} prompts from {}", backend.name(), args.quality, args.data.display());
    let node = create_node(&run, "prompt")?;
    let requests = Receiver::<PromptRequest>::new(&node, &run, WaitStrategy::RARE)?;
    let mut prompts = Sender::<Prompt>::new(&node, &run)?;
    let mut denoise = Sender::<DenoiseFrame>::new(&node, &run)?;
    let mut latency = LatencyLog::new(&node, &run, args.latency)?;
    let mut prompt = Prompt::zeroed();
    while node.wait(Duration::ZERO).is_ok() {
        let received = match requests.receive(POLL_INTERVAL) {
            Err(ProtocolError::Interrupted) => break,
            received => received?,
        };
        let Some(request) = received else { continue };
        latency.record(Hop::PromptRequest, request.header().sequence, request.header().send_time_ns, request.receive_ns)?;
        backend.generate(&request, &mut |frame| denoise.send(frame).map(|_| ()), &mut prompt)?;
        prompts.send(&prompt)?;
    }
    Ok(())
}
