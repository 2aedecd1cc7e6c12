//! `pd launch` and `pd profile`: run a launch file's processes, print what
//! they did. The work is in the `pd_launch` library.

use std::path::PathBuf;

use clap::Args;
use pd_launch::{CpuTimes, LatencyProfile, LaunchPlan, Outcome, RunReport};
use pd_protocol::WaitStrategy;

use crate::error::CliError;
use crate::viewer_args::ViewerOutputArgs;

#[derive(Args)]
pub struct LaunchArgs {
    /// The launch file (TOML). Its fields: see the top of launch/demo.toml
    /// or docs/runtime.md.
    file: PathBuf,
    /// Only read and check the file, start nothing.
    #[arg(long)]
    check: bool,
    /// Print the run's report as JSON on stdout (events still go to stderr).
    #[arg(long)]
    json: bool,
    #[command(flatten)]
    viewer: ViewerArgs,
}

/// Where the run's viewer records, over the launch file's `[viewer]`.
#[derive(Args)]
pub struct ViewerArgs {
    /// Run without the launch file's viewer.
    #[arg(long, conflicts_with = "viewer")]
    no_viewer: bool,
    #[command(flatten)]
    output: ViewerOutputArgs,
}

impl ViewerArgs {
    /// The plan with the viewer these flags ask for (the file's when none).
    fn apply(&self, plan: LaunchPlan) -> Result<LaunchPlan, CliError> {
        match (self.no_viewer, self.output.flags()) {
            (true, _) => Ok(plan.with_viewer(None)?),
            (false, Some(flags)) => Ok(plan.with_viewer(Some(flags))?),
            (false, None) => Ok(plan),
        }
    }
}

#[derive(Args)]
pub struct ProfileArgs {
    /// The launch file (TOML) to run with latency samples on.
    file: PathBuf,
    /// The hot-path wait strategies to run it with, one run each
    /// (spin, block, yield, spin-then-block:<µs>); default: the file's, then block.
    #[arg(long, value_delimiter = ',')]
    wait: Vec<WaitStrategy>,
    /// Print the profiles as JSON instead of tables.
    #[arg(long)]
    json: bool,
    #[command(flatten)]
    viewer: ViewerArgs,
}

fn describe(plan: &LaunchPlan) -> String {
    format!(
        "run {}: {} tasks {:?}, {} environments × {} episodes, policy {}, prompts {}, {}, hot-path wait {}, viewer {}",
        plan.run_id,
        plan.suite,
        plan.tasks,
        plan.tasks.len(),
        plan.episodes,
        plan.policy.kind,
        plan.prompt.describe(),
        plan.pacing,
        plan.wait,
        plan.viewer
            .as_ref()
            .map_or("none".to_string(), |flags| flags.join(" "))
    )
}

fn check_outcome(report: &RunReport) -> Result<(), CliError> {
    match &report.outcome {
        Outcome::Completed if report.leftover_files.is_empty() => Ok(()),
        Outcome::Completed => Err(CliError::RunFailed {
            what: format!(
                "files of the run were left behind: {:?}",
                report.leftover_files
            ),
        }),
        Outcome::Interrupted => Err(CliError::RunFailed {
            what: "interrupted before every episode had ended".into(),
        }),
        Outcome::Failed(why) => Err(CliError::RunFailed { what: why.clone() }),
    }
}

pub fn launch(args: &LaunchArgs) -> Result<(), CliError> {
    let plan = args.viewer.apply(LaunchPlan::load(&args.file)?)?;
    if args.check {
        println!("{}: valid; {}", args.file.display(), describe(&plan));
        return Ok(());
    }
    pd_protocol::log_line(&format!("pd launch: {}", describe(&plan)));
    let report = pd_launch::launch(&plan, &mut pd_protocol::log_line)?;
    let in_process = match (&report.outcome, plan.check_in_process) {
        (Outcome::Completed, true) => Some(pd_launch::run_in_process(&plan)?),
        _ => None,
    };
    let identical = in_process
        .as_ref()
        .map(|reference| pd_harness::same_returns(&report.results, reference));
    if args.json {
        let latency = plan.telemetry.latency.then(|| {
            LatencyProfile::new(
                plan.wait.to_string(),
                plan.tasks.len(),
                None,
                &report.latency,
            )
        });
        let json = serde_json::json!({ "report": &report, "in_process_identical": identical, "latency": latency });
        println!(
            "{}",
            serde_json::to_string_pretty(&json).expect("a report serialises")
        );
    } else {
        print!("{}", pd_launch::supervise::summary(&plan, &report));
        match identical {
            Some(true) => {
                println!("in-process run of the same plan: the same returns, bit for bit")
            }
            Some(false) => println!(
                "in-process run of the same plan: DIFFERENT returns: {:?}",
                in_process
            ),
            None => {}
        }
    }
    check_outcome(&report)?;
    if identical == Some(false) {
        return Err(CliError::RunFailed {
            what: "the multi-process returns differ from the in-process run's".into(),
        });
    }
    Ok(())
}

pub fn profile(args: &ProfileArgs) -> Result<(), CliError> {
    let plan = args.viewer.apply(LaunchPlan::load(&args.file)?)?;
    let waits = if args.wait.is_empty() {
        let mut waits = vec![plan.wait];
        if plan.wait != WaitStrategy::Block {
            waits.push(WaitStrategy::Block);
        }
        waits
    } else {
        args.wait.clone()
    };
    let mut profiles = Vec::new();
    for (index, &wait) in waits.iter().enumerate() {
        let plan = plan.profiled(index, wait);
        pd_protocol::log_line(&format!("pd profile: {}", describe(&plan)));
        let before = CpuTimes::now();
        let report = pd_launch::launch(&plan, &mut pd_protocol::log_line)?;
        let steal = before
            .zip(CpuTimes::now())
            .and_then(|(before, after)| before.steal_share(after));
        check_outcome(&report)?;
        let profile =
            LatencyProfile::new(wait.to_string(), plan.tasks.len(), steal, &report.latency);
        if !args.json {
            println!("{}", profile.table());
        }
        profiles.push(profile);
    }
    if args.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&profiles).expect("profiles serialise")
        );
    }
    Ok(())
}
