//! `pd train ...`: pre-train the models.

use std::path::PathBuf;

use clap::{Args, Subcommand};
use pd_model::{DtData, DtEvent, DtTrainConfig, Scale, train_dt_with_snapshots};
use pd_sim::Suite;

use crate::data_cmd::parse_tasks;
use crate::error::CliError;
use crate::progress::progress_bar;
use crate::viewer_args::{CurveLog, ViewerOutputArgs};

#[derive(Subcommand)]
pub enum TrainCommand {
    /// Multi-task pre-training of Prompt-DT on the training tasks' data
    /// (expert or replay), each history segment with a prompt from its own
    /// task's expert data.
    /// Resumable: a stopped run leaves its state in --out (saved every
    /// minute), and the same command goes on from there to the weights an
    /// unbroken run would have.
    Dt(TrainDtArgs),
    /// Pre-train the prompt diffuser on the training tasks' prompts (the
    /// tails of their expert episodes), for a frozen Prompt-DT. By default
    /// with the diffusion loss alone (`--guidance dm`); `pd tune diffuser`
    /// then adds the PLM's guidance on a test task.
    Diffuser(crate::diffuser_cmd::TrainDiffuserArgs),
}

#[derive(Args)]
pub struct TrainDtArgs {
    /// Log the training curves (loss, gradient norm, learning rate) to Rerun.
    #[command(flatten)]
    viewer: ViewerOutputArgs,
    /// Suite name (see `pd env list`).
    #[arg(long)]
    suite: String,
    /// smoke (seconds, for CI), cpu or paper.
    #[arg(long, default_value = "cpu")]
    scale: String,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Data root holding <suite>/task<III>-<quality>.safetensors (see `pd collect`).
    #[arg(long, default_value = "datasets")]
    data: PathBuf,
    /// The history segments' data: expert, or replay (the learner's whole
    /// history, `pd collect --quality replay`); prompts always come from
    /// the expert files.
    #[arg(long, default_value = "expert")]
    quality: String,
    /// Draw --batch-size segments from every training task at each step
    /// (Prompt-DT's batching; the paper scale's default) instead of
    /// --batch-size in all.
    #[arg(long)]
    per_task: Option<bool>,
    /// Training tasks: indices, or `train` (the suite's split), `test` or `all`.
    #[arg(long, default_value = "train")]
    tasks: String,
    /// Checkpoint folder (model.safetensors and config.json).
    #[arg(long)]
    out: PathBuf,
    /// Optimisation steps instead of the scale's.
    #[arg(long)]
    steps: Option<usize>,
    /// Segments per step instead of the scale's.
    #[arg(long)]
    batch_size: Option<usize>,
    /// Steps of the linear learning-rate warm-up instead of the scale's.
    #[arg(long)]
    warmup_steps: Option<usize>,
    /// Peak learning rate instead of the scale's (AdamW, after the linear warm-up).
    #[arg(long)]
    lr: Option<f64>,
    /// The share (0 to 1) of history segments drawn from episodes' first
    /// K steps, where only the prompt tells the task (0: Prompt-DT's sampler).
    #[arg(long, default_value_t = 0.0)]
    episode_start_share: f64,
    /// What to train.
    #[arg(long, value_enum, default_value_t = DtMethod::PromptDt)]
    method: DtMethod,
    /// Also write a checkpoint every N steps into --out/step-NNNNNN, to
    /// score a long run while it goes on (`pd eval`, `pd probe`); 0: none.
    #[arg(long, default_value_t = 0)]
    snapshot_every: usize,
}

#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum DtMethod {
    /// Prompt-DT: each history segment with a prompt of its task.
    PromptDt,
    /// MT-ORL: the same network trained without prompts.
    MtOrl,
}

impl TrainCommand {
    pub fn run(self) -> Result<(), CliError> {
        match self {
            TrainCommand::Dt(args) => dt(&args),
            TrainCommand::Diffuser(args) => crate::diffuser_cmd::train_diffuser(&args),
        }
    }
}

fn dt(args: &TrainDtArgs) -> Result<(), CliError> {
    let suite: Suite = args.suite.parse()?;
    let scale: Scale = args.scale.parse()?;
    let mut config = DtTrainConfig::new(suite, scale, args.method == DtMethod::PromptDt, args.seed);
    if let Some(steps) = args.steps {
        config.steps = steps.max(1);
    }
    if let Some(batch_size) = args.batch_size {
        if batch_size == 0 {
            return Err(CliError::Zero {
                what: "--batch-size",
            });
        }
        config.batch_size = batch_size;
    }
    if let Some(warmup) = args.warmup_steps {
        config.warmup_steps = warmup;
    }
    if let Some(lr) = args.lr {
        if !(lr.is_finite() && lr > 0.0) {
            return Err(CliError::Usage(format!(
                "--lr {lr}: expected a positive learning rate such as 1e-4"
            )));
        }
        config.lr = lr;
    }
    config.episode_start_share = args.episode_start_share;
    config.history_quality = args.quality.parse()?;
    if let Some(per_task) = args.per_task {
        config.per_task = per_task;
    }
    let data = DtData::load(&args.data, &config, &parse_tasks(suite, &args.tasks)?)?;
    let name = if config.prompted {
        "Prompt-DT"
    } else {
        "MT-ORL"
    };
    let bar = progress_bar(
        config.steps as u64,
        "steps",
        format!("{name} {suite} ({})", args.scale),
    );
    let curves =
        std::cell::RefCell::new(CurveLog::start(&format!("{name} {suite}"), &args.viewer)?);
    let on_event = |event: DtEvent| match event {
        DtEvent::Progress {
            step,
            steps,
            loss,
            grad_norm,
            lr,
            segments_per_s,
        } => {
            bar.set_position(step as u64);
            curves.borrow_mut().log(
                step,
                &[
                    ("loss", loss),
                    ("grad_norm", grad_norm),
                    ("lr", lr),
                    ("segments_per_s", segments_per_s),
                ],
            );
            let line = format!(
                "loss {loss:.4}, grad norm {grad_norm:.3}, lr {lr:.1e}, {segments_per_s:.0} segments/s"
            );
            if bar.is_hidden() {
                println!("step {step}/{steps}: {line}");
            }
            bar.set_message(line);
        }
        DtEvent::Resumed { step, path } => {
            bar.set_position(step as u64);
            bar.println(format!(
                "resumed at step {step} from the stopped run in {}",
                path.display()
            ));
        }
        DtEvent::Saved { dir } => bar.println(format!("checkpoint -> {}", dir.display())),
    };
    let report_every = (config.steps / 100).max(1);
    let checkpoint = train_dt_with_snapshots(
        &config,
        &data,
        &args.data,
        &args.out,
        report_every,
        args.snapshot_every,
        &on_event,
    );
    bar.finish_and_clear();
    curves.into_inner().finish()?;
    let checkpoint = checkpoint?;
    println!(
        "{name} on {} tasks of {suite}: final loss {:.4} -> {}",
        checkpoint.tasks.len(),
        checkpoint.final_loss,
        args.out.display()
    );
    Ok(())
}
