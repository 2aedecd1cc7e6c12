//! Running a launch plan as processes: start the prompt, policy and env
//! processes, collect the episode results (and latency samples) from the
//! run's telemetry topics, restart a process that dies per its restart
//! policy, and stop everything when the episodes are done, on Ctrl-C
//! (SIGINT/SIGTERM to the launcher) or on a failure.
//!
//! - A dead child is seen within [`WATCH_INTERVAL`] (`waitpid` without
//!   blocking), so a `kill -9` is detected well within a second.
//! - After a death, the dead process's iceoryx2 resources are reclaimed
//!   (`try_cleanup_dead_nodes`) before its successor starts.
//! - The episodes a death interrupts are rerun, never counted half-played: a
//!   restarted env process resumes after the episodes the launcher has
//!   results of; a restarted policy says hello, and the env process starts
//!   the interrupted episodes again from their seeds.
//! - Stopping sends SIGTERM, waits [`STOP_GRACE`], then SIGKILLs what is
//!   left and reaps every child (no zombies); then the run's files are removed
//!   from /dev/shm ([`pd_protocol::cleanup::remove_run_files`]).
//! - Children get SIGTERM if the launcher itself dies (`PR_SET_PDEATHSIG`),
//!   and the next launcher to start removes the dead run's files (the run
//!   is claimed, [`pd_protocol::cleanup::claim_run`]).
//! - A viewer starts first; the others wait until its reader of the denoise
//!   channel (the last it makes) is wholly set up (at most [`VIEWER_READY`]),
//!   so it sees the run from its first frame, and a viewer killed later
//!   cannot leave a service half-made for the others. At the end it is stopped first, while every sender is still
//!   there, and gets [`VIEWER_GRACE`] to record what it has read and close
//!   the recording. Its death never stops the run.

use std::collections::BTreeMap;
use std::os::unix::process::{CommandExt, ExitStatusExt};
use std::path::PathBuf;
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use pd_protocol::{
    DenoiseFrame, EpisodeResult, LatencySample, Receiver, RunId, WaitStrategy, cleanup,
    create_node, reader_ready,
};
use serde::Serialize;

use crate::{LaunchError, LaunchPlan, ProcessPlan, RestartPolicy};

/// How often the launcher looks at its children and the telemetry.
pub const WATCH_INTERVAL: Duration = Duration::from_millis(5);
/// How long children get to exit after SIGTERM before they are killed.
pub const STOP_GRACE: Duration = Duration::from_millis(1500);
/// How long the other processes wait for a starting viewer to listen.
pub const VIEWER_READY: Duration = Duration::from_secs(30);
/// How long a viewer gets after SIGTERM to finish its recording.
pub const VIEWER_GRACE: Duration = Duration::from_secs(120);

/// How a run ended.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "outcome", content = "reason", rename_all = "snake_case")]
pub enum Outcome {
    /// Every episode has a result.
    Completed,
    /// SIGINT or SIGTERM reached the launcher.
    Interrupted,
    Failed(String),
}

/// A death of a process, and what was done about it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RestartEvent {
    pub process: &'static str,
    pub pid: u32,
    /// "killed by signal 9" or "exited with status 1".
    pub status: String,
    /// Seconds since the run started.
    pub at_s: f64,
    /// Whether it was started again.
    pub restarted: bool,
}

/// What a run did.
#[derive(Debug, Clone, Serialize)]
pub struct RunReport {
    pub run_id: String,
    pub outcome: Outcome,
    /// Sorted by environment, then episode.
    #[serde(serialize_with = "serialize_results")]
    pub results: Vec<EpisodeResult>,
    pub deaths: Vec<RestartEvent>,
    /// (env, episode) pairs interrupted by a death and rerun.
    pub rerun: Vec<(usize, u32)>,
    /// Latency samples per hop id (nanoseconds), when profiling was on.
    #[serde(skip)]
    pub latency: BTreeMap<u8, Vec<u64>>,
    pub wall_s: f64,
    /// Files of the run still in /dev/shm or iceoryx2's folder after clean-up (none, normally).
    pub leftover_files: Vec<PathBuf>,
}

fn serialize_results<S: serde::Serializer>(
    results: &[EpisodeResult],
    s: S,
) -> Result<S::Ok, S::Error> {
    #[derive(Serialize)]
    struct Row {
        env: u32,
        task: u32,
        episode: u32,
        episode_return: f32,
        /// The return's bits, for comparisons that must be exact.
        return_bits: u32,
        length: u32,
        success: bool,
    }
    s.collect_seq(results.iter().map(|r| Row {
        env: r.env,
        task: r.task,
        episode: r.episode,
        episode_return: r.episode_return,
        return_bits: r.episode_return.to_bits(),
        length: r.length,
        success: r.success(),
    }))
}

struct Supervised<'a> {
    plan: &'a ProcessPlan,
    child: Option<Child>,
    restarts: u32,
    start_at: Option<Instant>,
}

fn describe(status: ExitStatus) -> String {
    match (status.code(), status.signal()) {
        (_, Some(signal)) => format!("was killed by signal {signal}"),
        (Some(code), _) => format!("exited with status {code}"),
        _ => format!("ended ({status})"),
    }
}

fn spawn(
    plan: &LaunchPlan,
    process: &ProcessPlan,
    completed: &[u32],
) -> Result<Child, LaunchError> {
    let mut command = Command::new(&process.program);
    command
        .args(plan.arguments(process, completed))
        .stdin(Stdio::null());
    for variable in pd_numerics::threads::settled_variables() {
        command.env_remove(variable);
    }
    // The CPU set is made here, not in the child, where only async-signal-safe calls may run.
    // SAFETY: an all-zero cpu_set_t is the empty set; the indices were checked below CPU_SETSIZE.
    let cpus = (!process.cpus.is_empty()).then(|| unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        process
            .cpus
            .iter()
            .for_each(|&cpu| libc::CPU_SET(cpu, &mut set));
        set
    });
    // SAFETY: prctl and sched_setaffinity are system calls, async-signal-safe;
    // nothing else runs between fork and exec.
    unsafe {
        command.pre_exec(move || {
            libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
            match &cpus {
                Some(set)
                    if libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), set)
                        != 0 =>
                {
                    Err(std::io::Error::last_os_error())
                }
                _ => Ok(()),
            }
        });
    }
    command.spawn().map_err(|source| LaunchError::Spawn {
        process: process.name,
        program: process.program.clone(),
        source,
    })
}

/// Runs `plan` as processes until its episodes are done, it fails, or the
/// launcher is told to stop; `log` gets a line for every event on the way.
pub fn launch(plan: &LaunchPlan, log: &mut dyn FnMut(&str)) -> Result<RunReport, LaunchError> {
    let run: &RunId = &plan.run_id;
    let started = Instant::now();
    for stale in cleanup::sweep_stale_runs()? {
        log(&format!(
            "pd launch: removed {} files of run {}: {} (pid {})",
            stale.removed.len(),
            stale.run_id,
            stale.reason,
            stale.pid
        ));
    }
    // A run id is this launcher's: anything under it is a leftover of a dead process of the same pid.
    cleanup::remove_run_files(run)?;
    cleanup::claim_run(run)?;
    let node = create_node(run, "launcher")?;
    let episodes = Receiver::<EpisodeResult>::new(&node, run, WaitStrategy::Block)?;
    let latency = if plan.telemetry.latency {
        Some(Receiver::<LatencySample>::new(
            &node,
            run,
            WaitStrategy::Block,
        )?)
    } else {
        None
    };
    let envs = plan.tasks.len();
    let expected = envs * plan.episodes as usize;
    let mut results: BTreeMap<(u32, u32), EpisodeResult> = BTreeMap::new();
    let mut samples: BTreeMap<u8, Vec<u64>> = BTreeMap::new();
    let mut deaths = Vec::new();
    let mut rerun: Vec<(usize, u32)> = Vec::new();
    let completed = |results: &BTreeMap<(u32, u32), EpisodeResult>| -> Vec<u32> {
        (0..envs as u32)
            .map(|env| results.range((env, 0)..(env + 1, 0)).count() as u32)
            .collect()
    };
    let mut children: Vec<Supervised> = plan
        .processes
        .iter()
        .map(|p| Supervised {
            plan: p,
            child: None,
            restarts: 0,
            start_at: Some(started),
        })
        .collect();
    let mut viewer_waited = !plan.processes.iter().any(|p| p.name == "viewer");

    let outcome = 'watch: loop {
        if node.wait(WATCH_INTERVAL).is_err() {
            log("pd launch: interrupted; stopping the run");
            break Outcome::Interrupted;
        }
        while let Some(result) = episodes.try_receive()? {
            results.insert((result.env, result.episode), *result);
        }
        drain_latency(latency.as_ref(), &mut samples)?;
        if results.len() >= expected {
            break Outcome::Completed;
        }
        if started.elapsed() > plan.timeout {
            break Outcome::Failed(format!(
                "the run took longer than timeout_s = {} s",
                plan.timeout.as_secs()
            ));
        }
        if !viewer_waited {
            let viewer = children
                .iter()
                .find(|s| s.plan.name == "viewer")
                .expect("a viewer is planned");
            if reader_ready::<DenoiseFrame>(&node, run) {
                viewer_waited = true;
            } else if (viewer.child.is_none() && viewer.start_at.is_none())
                || started.elapsed() > VIEWER_READY
            {
                log(&format!(
                    "pd launch: the viewer is not listening after {:.1} s; the run starts without waiting for it",
                    started.elapsed().as_secs_f64()
                ));
                viewer_waited = true;
            }
        }
        for s in &mut children {
            let waits_for_viewer = !viewer_waited && s.plan.name != "viewer";
            if s.start_at.is_some_and(|at| Instant::now() >= at) && !waits_for_viewer {
                let child = spawn(plan, s.plan, &completed(&results))?;
                if s.restarts > 0 {
                    log(&format!(
                        "pd launch: restarted {} (restart {} of {}) as pid {}",
                        s.plan.name,
                        s.restarts,
                        max_restarts(s.plan),
                        child.id()
                    ));
                } else {
                    log(&format!(
                        "pd launch: started {} as pid {}",
                        s.plan.name,
                        child.id()
                    ));
                }
                s.child = Some(child);
                s.start_at = None;
            }
            let Some(child) = &mut s.child else { continue };
            let Some(status) = child.try_wait().map_err(|source| LaunchError::Spawn {
                process: s.plan.name,
                program: s.plan.program.clone(),
                source,
            })?
            else {
                continue;
            };
            let pid = child.id();
            s.child = None;
            let at_s = started.elapsed().as_secs_f64();
            let what = format!("{} (pid {pid}) {}", s.plan.name, describe(status));
            // Its iceoryx2 ports and node are the survivors' to reclaim.
            node.try_cleanup_dead_nodes();
            let restart = match s.plan.restart {
                RestartPolicy::OnFailure {
                    max_restarts,
                    backoff,
                } if s.restarts < max_restarts => Some(backoff * 2u32.saturating_pow(s.restarts)),
                _ => None,
            };
            deaths.push(RestartEvent {
                process: s.plan.name,
                pid,
                status: describe(status),
                at_s,
                restarted: restart.is_some(),
            });
            let Some(delay) = restart else {
                if !s.plan.essential {
                    log(&format!(
                        "pd launch: {what} at {at_s:.3} s; the run goes on without it"
                    ));
                    continue;
                }
                let why = match s.plan.restart {
                    RestartPolicy::Never => "its restart policy is never".to_string(),
                    RestartPolicy::OnFailure { max_restarts, .. } => {
                        format!("it was restarted max_restarts = {max_restarts} times already")
                    }
                };
                log(&format!(
                    "pd launch: {what} at {at_s:.3} s; {why}: stopping the run"
                ));
                break 'watch Outcome::Failed(format!("{what}; {why}"));
            };
            if matches!(s.plan.name, "env" | "policy") {
                let done = completed(&results);
                for (env, &count) in done.iter().enumerate() {
                    if count < plan.episodes && !rerun.contains(&(env, count)) {
                        rerun.push((env, count));
                    }
                }
            }
            s.restarts += 1;
            s.start_at = Some(Instant::now() + delay);
            log(&format!(
                "pd launch: {what} at {at_s:.3} s; restarting it in {} ms; interrupted episodes are rerun",
                delay.as_millis()
            ));
        }
    };
    stop(&mut children, log);
    // A hop is recorded once it ends, the policy's compute after its action
    // is sent: the last step's sample can come after the last episode's
    // result. Every service has stopped now, so all of them are in.
    drain_latency(latency.as_ref(), &mut samples)?;
    drop(latency);
    drop(episodes);
    drop(node);
    cleanup::remove_run_files(run)?;
    Ok(RunReport {
        run_id: run.to_string(),
        outcome,
        results: results.into_values().collect(),
        deaths,
        rerun,
        latency: samples,
        wall_s: started.elapsed().as_secs_f64(),
        leftover_files: cleanup::run_files(run),
    })
}

fn max_restarts(plan: &ProcessPlan) -> u32 {
    match plan.restart {
        RestartPolicy::Never => 0,
        RestartPolicy::OnFailure { max_restarts, .. } => max_restarts,
    }
}

/// Takes every latency sample waiting on the channel, by hop.
fn drain_latency(
    latency: Option<&Receiver<LatencySample>>,
    samples: &mut BTreeMap<u8, Vec<u64>>,
) -> Result<(), LaunchError> {
    while let Some(sample) = latency.map(|l| l.try_receive()).transpose()?.flatten() {
        // The sample's own hop time, not `Received::latency_ns` (how late the launcher read it).
        samples
            .entry(sample.hop().map_or(u8::MAX, |h| h as u8))
            .or_default()
            .push(LatencySample::latency_ns(&sample));
    }
    Ok(())
}

/// Stops the viewer (within [`VIEWER_GRACE`]) while the senders it reads
/// are still there, then the others (within [`STOP_GRACE`]).
fn stop(children: &mut [Supervised], log: &mut dyn FnMut(&str)) {
    let (observers, workers): (Vec<&mut Supervised>, Vec<&mut Supervised>) =
        children.iter_mut().partition(|s| !s.plan.essential);
    stop_all(observers, VIEWER_GRACE, log);
    stop_all(workers, STOP_GRACE, log);
}

/// SIGTERM to each child, SIGKILL to any still there after `grace`, and every one reaped.
fn stop_all(mut children: Vec<&mut Supervised>, grace: Duration, log: &mut dyn FnMut(&str)) {
    for child in children.iter().filter_map(|s| s.child.as_ref()) {
        // SAFETY: kill(2) on our own child's pid, which is not reaped yet, so not reused.
        unsafe { libc::kill(child.id() as libc::pid_t, libc::SIGTERM) };
    }
    let deadline = Instant::now() + grace;
    for s in children.iter_mut() {
        let Some(mut child) = s.child.take() else {
            continue;
        };
        loop {
            match child.try_wait() {
                Ok(Some(_)) | Err(_) => break,
                Ok(None) if Instant::now() < deadline => std::thread::sleep(WATCH_INTERVAL),
                Ok(None) => {
                    log(&format!(
                        "pd launch: {} (pid {}) did not stop within {} ms of SIGTERM; killing it",
                        s.plan.name,
                        child.id(),
                        grace.as_millis()
                    ));
                    let _ = child.kill();
                    let _ = child.wait();
                    break;
                }
            }
        }
    }
}

/// The run's results as the terminal shows them: every episode, the mean per
/// task, the deaths and reruns, the wall time.
pub fn summary(plan: &LaunchPlan, report: &RunReport) -> String {
    use std::fmt::Write;
    let mut out = String::new();
    let _ = writeln!(
        out,
        "{} episodes of {} in {:.1} s ({} processes):",
        report.results.len(),
        plan.suite,
        report.wall_s,
        plan.processes.len()
    );
    let mut per_task: BTreeMap<u32, Vec<f32>> = BTreeMap::new();
    for r in &report.results {
        let _ = writeln!(
            out,
            "  task {:>2}  env {:>2}  episode {}  return {:>10.3}  ({} steps{})",
            r.task,
            r.env,
            r.episode,
            r.episode_return,
            r.length,
            if r.success() { ", goal reached" } else { "" }
        );
        per_task.entry(r.task).or_default().push(r.episode_return);
    }
    let _ = writeln!(out, "mean return per task:");
    for (task, returns) in &per_task {
        let _ = writeln!(
            out,
            "  task {:>2}: {:>10.3} over {} episodes",
            task,
            returns.iter().sum::<f32>() / returns.len() as f32,
            returns.len()
        );
    }
    if report.deaths.is_empty() {
        let _ = writeln!(out, "no process died");
    }
    for d in &report.deaths {
        let _ = writeln!(
            out,
            "{} (pid {}) {} at {:.3} s{}",
            d.process,
            d.pid,
            d.status,
            d.at_s,
            if d.restarted {
                ", restarted"
            } else {
                ", not restarted"
            }
        );
    }
    if !report.rerun.is_empty() {
        let _ = writeln!(
            out,
            "episodes interrupted and rerun (env, episode): {:?}",
            report.rerun
        );
    }
    match &report.outcome {
        Outcome::Completed => {}
        Outcome::Interrupted => {
            let _ = writeln!(
                out,
                "interrupted: {} of {} episodes ended",
                report.results.len(),
                plan.tasks.len() * plan.episodes as usize
            );
        }
        Outcome::Failed(why) => {
            let _ = writeln!(out, "failed: {why}");
        }
    }
    out
}
