//! `pd expert ...`: train a goal-conditioned SAC expert and measure an expert policy.

use std::path::PathBuf;

use clap::{Args, Subcommand};
use pd_experts::{
    Sac, SacConfig, SacEvent, SacPolicy, expert_history_path, expert_policy_path, install_snapshots,
};
use pd_sim::{RobotModel, Suite};

use crate::error::CliError;
use crate::progress::progress_bar;

#[derive(Subcommand)]
pub enum ExpertCommand {
    /// Train the goal-conditioned SAC expert of a suite across all its tasks
    /// (the expert of the ant's and the cheetah's data; reach's is
    /// scripted). Resumable: rerun the same command after a stop.
    Train(TrainArgs),
    /// Mean return of a trained policy on a suite's test tasks.
    Eval(EvalArgs),
}

#[derive(Args)]
pub struct TrainArgs {
    /// Suite name (see `pd env list`).
    #[arg(long, default_value = "ant-dir")]
    suite: String,
    /// Environment steps (one gradient step each).
    #[arg(long, default_value_t = 600_000)]
    steps: usize,
    /// Folder of the run's checkpoint and policy, resumed if present
    /// (default: experts-train/<suite>).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Copy the finished policy to FILE (without FILE: to the file data
    /// collection uses, data/experts/<expert>.safetensors, where <expert> is
    /// "ant" for ant-dir and ant-dir-ood, else the suite). Without the flag
    /// the policy stays in OUT/policy.safetensors: check it with `pd expert
    /// eval --policy` first.
    #[arg(long, value_name = "FILE", num_args = 0..=1)]
    install: Option<Option<PathBuf>>,
    /// Copy the run's policy snapshots to DIR (without DIR: to the history
    /// replay collection uses, data/experts/<expert>-history/), leaving the
    /// installed expert as it is.
    #[arg(long, value_name = "DIR", num_args = 0..=1)]
    install_history: Option<Option<PathBuf>>,
    /// Keep the policy every N steps in OUT/snapshots/ (the learner's
    /// history that `pd collect --quality replay` rolls out).
    #[arg(long, default_value_t = 10_000)]
    snapshot_every: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Width of the actor's and critics' two hidden layers (the issue's
    /// reference run, which took off after ~230k steps, used 256; a run at
    /// 128 stood still for 600k steps).
    #[arg(long, default_value_t = 256)]
    hidden: usize,
}

#[derive(Args)]
pub struct EvalArgs {
    #[arg(long, default_value = "ant-dir")]
    suite: String,
    /// A policy file written by `pd expert train` (default: the one data
    /// collection uses, data/experts/<expert>.safetensors).
    #[arg(long)]
    policy: Option<PathBuf>,
    /// Episodes per test task.
    #[arg(long, default_value_t = 10)]
    episodes: usize,
}

impl ExpertCommand {
    pub fn run(self) -> Result<(), CliError> {
        match self {
            ExpertCommand::Train(args) => train(&args),
            ExpertCommand::Eval(args) => eval(&args),
        }
    }
}

fn train(args: &TrainArgs) -> Result<(), CliError> {
    let suite: Suite = args.suite.parse()?;
    if args.steps == 0 {
        return Err(CliError::Zero { what: "--steps" });
    }
    if args.hidden == 0 {
        return Err(CliError::Zero { what: "--hidden" });
    }
    if args.snapshot_every == 0 {
        return Err(CliError::Zero {
            what: "--snapshot-every",
        });
    }
    let config = SacConfig {
        total_steps: args.steps,
        seed: args.seed,
        hidden: args.hidden,
        snapshot_every: args.snapshot_every,
        ..SacConfig::new(suite)
    };
    let bar = progress_bar(args.steps as u64, "steps", format!("SAC {suite}"));
    let say = |line: String| {
        if bar.is_hidden() {
            println!("{line}")
        } else {
            bar.println(line)
        }
    };
    let on_event = |event: SacEvent| match event {
        SacEvent::Progress {
            step,
            steps_per_s,
            q_loss,
            actor_loss,
            alpha,
            episode_return,
            ..
        } => {
            bar.set_position(step as u64);
            let ret = episode_return.map_or("-".to_string(), |r| format!("{r:.1}"));
            let line = format!(
                "{steps_per_s:.0} steps/s, q loss {q_loss:.3}, actor loss {actor_loss:.2}, alpha {alpha:.4}, episode return {ret}"
            );
            if bar.is_hidden() && step.is_multiple_of(10_000) {
                println!("step {step}: {line}");
            }
            bar.set_message(line);
        }
        SacEvent::Eval { step, returns } => {
            let mean = returns.iter().map(|r| r.1).sum::<f64>() / returns.len() as f64;
            let each = returns
                .iter()
                .map(|(task, r)| format!("task {task}: {r:.1}"))
                .collect::<Vec<_>>()
                .join(", ");
            say(format!("step {step}: test return mean {mean:.1} ({each})"));
        }
        SacEvent::Checkpoint { step, path } => {
            say(format!("step {step}: checkpoint {}", path.display()))
        }
        SacEvent::Resumed { step } => {
            bar.set_position(step as u64);
            say(format!("resumed at step {step}"));
        }
    };
    let out = args
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from("experts-train").join(suite.name()));
    let policy_path = Sac::train(config, &out, &on_event);
    bar.finish_and_clear();
    let policy_path = policy_path?;
    let policy = SacPolicy::load(&policy_path, suite)?;
    println!(
        "policy after {} steps -> {}",
        policy.steps(),
        policy_path.display()
    );
    if let Some(install) = &args.install {
        let install = install.clone().unwrap_or_else(|| expert_policy_path(suite));
        policy.save(&install)?;
        println!("installed -> {}", install.display());
    }
    if let Some(history) = &args.install_history {
        let history = history
            .clone()
            .unwrap_or_else(|| expert_history_path(suite));
        let copied = install_snapshots(&out, &history)?;
        println!("installed {copied} snapshots -> {}", history.display());
    }
    Ok(())
}

fn eval(args: &EvalArgs) -> Result<(), CliError> {
    let suite: Suite = args.suite.parse()?;
    if args.episodes == 0 {
        return Err(CliError::Zero { what: "--episodes" });
    }
    let policy = SacPolicy::load(
        &args
            .policy
            .clone()
            .unwrap_or_else(|| expert_policy_path(suite)),
        suite,
    )?;
    let model = RobotModel::load(suite.info().robot)?;
    let mut means = Vec::new();
    for task in suite.test_tasks() {
        let episodes = (0..args.episodes as u64)
            .map(|seed| policy.rollout(&model, suite, task, seed))
            .collect::<Result<Vec<_>, _>>()?;
        let returns: Vec<f64> = episodes.iter().map(|e| e.episode_return).collect();
        let mean = returns.iter().sum::<f64>() / returns.len() as f64;
        let min = returns.iter().copied().fold(f64::INFINITY, f64::min);
        let upright = episodes.iter().map(|e| e.upright_share).sum::<f64>() / episodes.len() as f64;
        let fell = episodes.iter().filter(|e| e.terminated).count();
        println!(
            "{suite} task {task:>2}: mean return {mean:8.1} over {} episodes (min {min:.1}), upright {:.0} % of steps, {fell} ended early",
            returns.len(),
            100.0 * upright
        );
        means.push(mean);
    }
    println!(
        "{suite}: mean over test tasks {:.1} ({} steps of training)",
        means.iter().sum::<f64>() / means.len() as f64,
        policy.steps()
    );
    Ok(())
}
