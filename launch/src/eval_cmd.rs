//! `pd eval`: a Prompt-DT or MT-ORL checkpoint's returns on a suite's test
//! tasks, with dataset or diffuser prompts, as text or JSON; and `pd
//! probe`: whether a Prompt-DT reads its prompt at all.

use std::path::PathBuf;

use clap::Args;
use pd_data::Quality;
use pd_harness::{EvalConfig, evaluate};
use pd_model::DtCheckpoint;
use pd_policy::{BackendKind, BackendSpec};
use pd_prompt::{Condition, PromptSource, PromptSpec, parse_temperature};
use pd_sim::Suite;

use crate::data_cmd::parse_tasks;
use crate::error::CliError;
use crate::progress::progress_bar;

#[derive(Args)]
pub struct EvalArgs {
    /// Suite name (see `pd env list`).
    #[arg(long)]
    suite: String,
    /// A checkpoint folder of `pd train dt` (`--method mt-orl` for MT-ORL's).
    #[arg(long)]
    checkpoint: PathBuf,
    /// prompt-dt-expert or prompt-dt-random (Prompt-DT with a prompt from
    /// the task's expert or random episodes), prompt-diffuser (Prompt-DT
    /// with the prompt the `--diffuser` generates), or mt-orl (no prompt).
    #[arg(long, value_enum, default_value_t = EvalMethod::PromptDtExpert)]
    method: EvalMethod,
    /// prompt-diffuser: a `pd train diffuser` checkpoint, or a folder of
    /// task<III> checkpoints (`pd tune diffuser`).
    #[arg(long, required_if_eq("method", "prompt-diffuser"))]
    diffuser: Option<PathBuf>,
    /// prompt-diffuser: few-shot (y from a few-shot expert episode) or
    /// target-return (zero-shot: y from the target return alone).
    #[arg(long, default_value = "few-shot")]
    condition: Condition,
    /// prompt-diffuser, few-shot: the quality of the episode y comes from,
    /// the initial prompt τ*_initial (Table 2): expert, medium or random.
    /// Default: expert.
    #[arg(long)]
    init_quality: Option<Quality>,
    /// prompt-diffuser: the reverse chain's temperature β, 0 ≤ β ≤ 1 (0:
    /// deterministic given the starting noise; 1: plain DDPM). Default: the
    /// one each diffuser was tuned with (its config.json).
    #[arg(long, value_parser = parse_temperature)]
    temperature: Option<f64>,
    /// Episodes per task and seed.
    #[arg(long, default_value_t = 10)]
    episodes: usize,
    /// Seeds, comma-separated: each draws its own prompts and resets.
    #[arg(long, value_delimiter = ',', default_value = "0")]
    seeds: Vec<u64>,
    /// Tasks: indices, or `test` (the suite's split), `train` or `all`.
    #[arg(long, default_value = "test")]
    tasks: String,
    /// Data root of the prompts, and of the expert and random returns of the normalised score.
    #[arg(long, default_value = "data/fewshot")]
    data: PathBuf,
    /// The return-to-go episodes start from (default: the checkpoint's, the suite's target in docs/design.md).
    #[arg(long, allow_negative_numbers = true)]
    target_return: Option<f64>,
    /// Threads that step the environments.
    #[arg(long, default_value_t = 1)]
    threads: usize,
    /// Print the report as JSON instead of a table.
    #[arg(long)]
    json: bool,
}

#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum EvalMethod {
    PromptDtExpert,
    PromptDtRandom,
    PromptDiffuser,
    MtOrl,
}

pub fn eval(args: &EvalArgs) -> Result<(), CliError> {
    let suite: Suite = args.suite.parse()?;
    let (checkpoint, _) = pd_model::load_checkpoint(&args.checkpoint, suite)?;
    check_method(&checkpoint, args)?;
    let quality = match (args.method, args.init_quality) {
        (EvalMethod::PromptDiffuser, init) => init.unwrap_or(Quality::Expert),
        (_, Some(_)) => {
            return Err(CliError::Usage(
                "--init-quality is for --method prompt-diffuser".into(),
            ));
        }
        (EvalMethod::PromptDtRandom, None) => Quality::Random,
        (_, None) => Quality::Expert,
    };
    let source = match (&args.diffuser, args.method) {
        (Some(dir), EvalMethod::PromptDiffuser) => PromptSource::Diffuser {
            checkpoint: dir.clone(),
            condition: args.condition,
            temperature: args.temperature,
        },
        (Some(_), _) => {
            return Err(CliError::Usage(
                "--diffuser is for --method prompt-diffuser".into(),
            ));
        }
        (None, _) if args.temperature.is_some() => {
            return Err(CliError::Usage(
                "--temperature is for --method prompt-diffuser (with --diffuser)".into(),
            ));
        }
        _ => PromptSource::Dataset,
    };
    let config = EvalConfig {
        suite,
        tasks: parse_tasks(suite, &args.tasks)?,
        policy: BackendSpec {
            checkpoint: Some(args.checkpoint.clone()),
            target_return: args.target_return,
            ..BackendSpec::new(BackendKind::PromptDt, 0, 1)
        },
        prompts: PromptSpec {
            source,
            data: args.data.clone(),
            quality,
            seed: 0,
        },
        data: args.data.clone(),
        episodes: args.episodes,
        seeds: args.seeds.clone(),
        env_threads: args.threads.max(1),
    };
    let bar = progress_bar(config.seeds.len() as u64, "seeds", format!("eval {suite}"));
    let report = evaluate(&config, &mut |done, _| bar.set_position(done as u64));
    bar.finish_and_clear();
    let report = report?;
    if args.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&report).expect("the report serialises")
        );
    } else {
        print!("{}", report.table());
    }
    Ok(())
}

/// MT-ORL needs a checkpoint trained without prompts, Prompt-DT one trained with them.
fn check_method(checkpoint: &DtCheckpoint, args: &EvalArgs) -> Result<(), CliError> {
    let mt_orl = args.method == EvalMethod::MtOrl;
    if checkpoint.training.prompted == mt_orl {
        let (made, wanted) = if mt_orl {
            ("with prompts (Prompt-DT)", "--method mt-orl")
        } else {
            ("without prompts (MT-ORL)", "--method prompt-dt")
        };
        return Err(CliError::Model(pd_model::ModelError::Checkpoint {
            path: args.checkpoint.clone(),
            reason: format!(
                "trained {made}, which the chosen method cannot use: evaluate it with the other method, or train one with `pd train dt --suite {} {wanted}`",
                checkpoint.suite
            ),
        }));
    }
    Ok(())
}

#[derive(Args)]
pub struct ProbeArgs {
    /// Suite name (see `pd env list`).
    #[arg(long)]
    suite: String,
    /// A Prompt-DT checkpoint folder of `pd train dt`.
    #[arg(long)]
    checkpoint: PathBuf,
    /// Data root of the tasks' expert files (history segments and prompts).
    #[arg(long, default_value = "data/fewshot")]
    data: PathBuf,
    /// Tasks: indices, or `test` (the suite's split), `train` or `all`.
    #[arg(long, default_value = "test")]
    tasks: String,
    /// History segments per task.
    #[arg(long, default_value_t = 256)]
    segments: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Print the probe as JSON instead of a table.
    #[arg(long)]
    json: bool,
}

pub fn probe(args: &ProbeArgs) -> Result<(), CliError> {
    let suite: Suite = args.suite.parse()?;
    if args.segments == 0 {
        return Err(CliError::Zero { what: "--segments" });
    }
    let (checkpoint, model) = pd_model::load_frozen(&args.checkpoint, suite)?;
    if !checkpoint.training.prompted {
        return Err(CliError::Usage(format!(
            "{}: an MT-ORL checkpoint has no prompt to probe",
            args.checkpoint.display()
        )));
    }
    let datasets =
        pd_model::load_expert_data(&args.data, suite, &parse_tasks(suite, &args.tasks)?)?;
    let refs: Vec<&pd_data::Dataset> = datasets.iter().collect();
    let probe = pd_model::probe_prompts(&model, &checkpoint, &refs, args.segments, args.seed)?;
    if args.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&probe).expect("the probe serialises")
        );
    } else {
        print!("{}", probe.table());
    }
    Ok(())
}
