//! The multi-process runtime end to end: `pd launch` starts the real
//! pd-env, pd-policy and pd-prompt processes over iceoryx2 shared memory.
//! Determinism against the in-process run, kill -9 of each service with its
//! restart, Ctrl-C, malformed launch files, two runs at once, env and policy
//! pinned to one CPU, the committed latency profiles. Smoke-sized: one or two
//! environments, one episode, on cheetah-vel (the profiles: 32 environments,
//! 1000 steps).

mod common;

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::thread;
use std::time::{Duration, Instant};

use common::{binary, repo_root, tempdir};
use pd_launch::LaunchPlan;
use pd_protocol::EpisodeResult;
use serde_json::Value;

/// A launch file in a fresh folder: cheetah-vel `tasks`, one episode each.
fn launch_file(tag: &str, tasks: &[usize], backend: &str, extra: &str) -> PathBuf {
    let dir = tempdir(tag);
    let data = repo_root().join("data/fewshot");
    let text = format!(
        "suite = \"cheetah-vel\"\ntasks = {tasks:?}\nepisodes = 1\nseed = 3\ntimeout_s = 300\n{extra}\n\
         [policy]\nbackend = \"{backend}\"\nseed = 5\n\n[prompt]\nquality = \"expert\"\ndata = \"{}\"\n",
        data.display()
    );
    let path = dir.join(format!("{tag}.toml"));
    std::fs::write(&path, text).unwrap();
    path
}

/// Rewrites the launch file `file` with its first `from` replaced by `to`
/// (a field added to a section: `"[policy]\n"` → `"[policy]\nrestart = \"never\"\n"`).
fn edit(file: &Path, from: &str, to: &str) {
    let text = std::fs::read_to_string(file).unwrap();
    assert!(text.contains(from), "{from:?} not in {text}");
    std::fs::write(file, text.replacen(from, to, 1)).unwrap();
}

/// A `pd launch FILE --json` in the background, its stderr read line by
/// line as it comes, each line with the time it arrived.
struct Launch {
    child: Child,
    lines: mpsc::Receiver<(Instant, String)>,
    seen: Vec<(Instant, String)>,
}

impl Launch {
    fn start(file: &Path) -> Launch {
        let mut child = Command::new(binary("pd"))
            .args(["launch", file.to_str().unwrap(), "--json"])
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("starting pd launch");
        let stderr = child.stderr.take().unwrap();
        let (tx, lines) = mpsc::channel();
        thread::spawn(move || {
            for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                let _ = tx.send((Instant::now(), line));
            }
        });
        Launch {
            child,
            lines,
            seen: Vec::new(),
        }
    }

    /// Waits (at most `timeout`) for a stderr line containing `needle`; returns it and when it came.
    fn wait_for(&mut self, needle: &str, timeout: Duration) -> (Instant, String) {
        if let Some(found) = self.seen.iter().find(|(_, l)| l.contains(needle)) {
            return found.clone();
        }
        let deadline = Instant::now() + timeout;
        while let Ok(line) = self
            .lines
            .recv_timeout(deadline.saturating_duration_since(Instant::now()))
        {
            self.seen.push(line.clone());
            if line.1.contains(needle) {
                return line;
            }
        }
        panic!(
            "no line with {needle:?} within {timeout:?}; stderr so far:\n{}",
            self.stderr()
        );
    }

    fn stderr(&mut self) -> String {
        while let Ok(line) = self.lines.try_recv() {
            self.seen.push(line);
        }
        self.seen
            .iter()
            .map(|(_, l)| l.as_str())
            .collect::<Vec<_>>()
            .join("\n")
    }

    /// The pid a process was started as ("started NAME as pid N").
    fn pid_of(&mut self, process: &str) -> i32 {
        let (_, line) = self.wait_for(
            &format!("started {process} as pid"),
            Duration::from_secs(30),
        );
        line.rsplit(' ').next().unwrap().parse().unwrap()
    }

    /// Waits for the launcher to exit; its exit status and JSON report.
    fn finish(mut self) -> (std::process::ExitStatus, Value, String) {
        let mut stdout = String::new();
        std::io::Read::read_to_string(self.child.stdout.as_mut().unwrap(), &mut stdout).unwrap();
        let status = self.child.wait().unwrap();
        let stderr = self.stderr();
        let report = serde_json::from_str(&stdout).unwrap_or(Value::Null);
        (status, report, stderr)
    }
}

/// (env, episode, task, return bits, length) of each result, sorted.
fn keys_of_json(report: &Value) -> Vec<(u64, u64, u64, u64, u64)> {
    let mut keys: Vec<_> = report["report"]["results"]
        .as_array()
        .expect("results in the report")
        .iter()
        .map(|r| {
            let f = |k: &str| r[k].as_u64().unwrap();
            (
                f("env"),
                f("episode"),
                f("task"),
                f("return_bits"),
                f("length"),
            )
        })
        .collect();
    keys.sort_unstable();
    keys
}

fn keys_of(results: &[EpisodeResult]) -> Vec<(u64, u64, u64, u64, u64)> {
    let mut keys: Vec<_> = results
        .iter()
        .map(|r| {
            (
                r.env.into(),
                r.episode.into(),
                r.task.into(),
                r.episode_return.to_bits().into(),
                r.length.into(),
            )
        })
        .collect();
    keys.sort_unstable();
    keys
}

fn in_process(file: &Path) -> Vec<(u64, u64, u64, u64, u64)> {
    keys_of(&pd_launch::run_in_process(&LaunchPlan::load(file).unwrap()).unwrap())
}

/// Files of run `run_id` left in /dev/shm or iceoryx2's folder.
fn leftovers(report: &Value) -> Vec<PathBuf> {
    let run = pd_protocol::RunId::new(report["report"]["run_id"].as_str().unwrap()).unwrap();
    pd_protocol::cleanup::run_files(&run)
}

fn alive(pid: i32) -> bool {
    // SAFETY: signal 0 only checks that the process exists.
    unsafe { libc::kill(pid, 0) == 0 }
}

#[test]
fn multi_process_returns_equal_the_in_process_run_bit_for_bit() {
    let file = launch_file("determinism", &[2, 23], "expert", "");
    let (status, report, stderr) = Launch::start(&file).finish();
    assert!(status.success(), "pd launch failed:\n{stderr}");
    let multi = keys_of_json(&report);
    assert_eq!(multi.len(), 2, "{report}");
    assert!(
        multi.iter().all(|k| k.4 == 200),
        "cheetah episodes are 200 steps: {multi:?}"
    );
    assert_eq!(multi, in_process(&file));
    assert!(leftovers(&report).is_empty(), "{:?}", leftovers(&report));
}

/// kill -9 of `process` mid-episode: seen within a second, restarted, the
/// episode rerun, and the returns still those of the uninterrupted in-process run.
fn kill_and_recover(process: &str) {
    let file = launch_file(&format!("kill-{process}"), &[7], "expert", "");
    let reference = in_process(&file);
    let mut launch = Launch::start(&file);
    let pid = launch.pid_of(process);
    // The env has begun stepping once the policy is up; the expert takes ~10 ms a step.
    launch.pid_of("env");
    thread::sleep(Duration::from_millis(600));
    // SAFETY: SIGKILL to the service the launcher started.
    assert_eq!(unsafe { libc::kill(pid, libc::SIGKILL) }, 0);
    let killed = Instant::now();
    let (seen, line) = launch.wait_for(
        &format!("{process} (pid {pid}) was killed by signal 9"),
        Duration::from_secs(5),
    );
    assert!(
        seen.duration_since(killed) < Duration::from_secs(1),
        "detected after {:?}: {line}",
        seen.duration_since(killed)
    );
    launch.wait_for(
        &format!("restarted {process} (restart"),
        Duration::from_secs(10),
    );
    let (status, report, stderr) = launch.finish();
    assert!(
        status.success(),
        "pd launch failed after the restart:\n{stderr}"
    );
    assert_eq!(
        report["report"]["deaths"].as_array().unwrap().len(),
        1,
        "{report}"
    );
    // The env's and the policy's deaths interrupt episode 0 of env 0, which is rerun, not counted.
    let rerun = if process == "prompt" {
        serde_json::json!([])
    } else {
        serde_json::json!([[0, 0]])
    };
    assert_eq!(report["report"]["rerun"], rerun, "{report}");
    assert_eq!(
        keys_of_json(&report),
        reference,
        "returns after a restart differ from the uninterrupted run's\n{stderr}"
    );
    assert!(leftovers(&report).is_empty(), "{:?}", leftovers(&report));
}

#[test]
fn kill_9_of_the_env_is_detected_and_it_is_restarted() {
    kill_and_recover("env");
}

#[test]
fn kill_9_of_the_policy_is_detected_and_it_is_restarted() {
    kill_and_recover("policy");
}

#[test]
fn kill_9_of_the_prompt_service_is_detected_and_it_is_restarted() {
    kill_and_recover("prompt");
}

#[test]
fn a_dead_process_with_restart_never_fails_the_run() {
    let file = launch_file("never", &[2], "expert", "");
    edit(&file, "[policy]\n", "[policy]\nrestart = \"never\"\n");
    let mut launch = Launch::start(&file);
    let pid = launch.pid_of("policy");
    launch.pid_of("env");
    thread::sleep(Duration::from_millis(300));
    // SAFETY: SIGKILL to the policy the launcher started.
    unsafe { libc::kill(pid, libc::SIGKILL) };
    let (status, report, stderr) = launch.finish();
    assert!(
        !status.success(),
        "a run whose policy died unrestarted must fail:\n{stderr}"
    );
    assert!(stderr.contains("its restart policy is never"), "{stderr}");
    assert!(leftovers(&report).is_empty());
}

#[test]
fn ctrl_c_stops_every_process_and_leaves_no_shared_memory() {
    let file = launch_file("ctrl-c", &[2], "expert", "");
    let mut launch = Launch::start(&file);
    let pids: Vec<i32> = ["prompt", "policy", "env"]
        .iter()
        .map(|p| launch.pid_of(p))
        .collect();
    thread::sleep(Duration::from_millis(500));
    // SAFETY: SIGINT to the launcher, as Ctrl-C sends it.
    unsafe { libc::kill(launch.child.id() as i32, libc::SIGINT) };
    let sent = Instant::now();
    let (status, report, stderr) = launch.finish();
    assert!(
        sent.elapsed() < Duration::from_secs(3),
        "the launcher took {:?} to stop",
        sent.elapsed()
    );
    // One SIGTERM from the launcher is enough: no child waits for a second one until it is killed.
    assert!(
        !stderr.contains("did not stop within"),
        "a child had to be killed:\n{stderr}"
    );
    assert!(
        !status.success(),
        "an interrupted run exits non-zero:\n{stderr}"
    );
    assert_eq!(
        report["report"]["outcome"]["outcome"], "interrupted",
        "{report}"
    );
    for pid in pids {
        assert!(
            !alive(pid),
            "child {pid} is still there after the launcher exited"
        );
    }
    assert!(leftovers(&report).is_empty(), "{:?}", leftovers(&report));
}

#[test]
fn malformed_launch_files_are_refused_naming_the_field() {
    let cases = [
        ("episodes = 1", "episodes = \"two\"", "episodes"),
        (
            "backend = \"random\"",
            "backend = \"oracle\"",
            "policy.backend",
        ),
        ("seed = 3", "seed = 3\nspeed = 2", "unknown field `speed`"),
        ("tasks = [2]", "tasks = [2, 99]", "tasks"),
        (
            "quality = \"expert\"",
            "quality = \"superb\"",
            "prompt.quality",
        ),
        (
            "quality = \"expert\"",
            "quality = \"expert\"\ntemperature = 0.0",
            "prompt.backend",
        ),
        (
            "[policy]\n",
            "[env]\ncpus = [4096]\n\n[policy]\n",
            "env.cpus",
        ),
        ("[policy]\n", "[policy]\ncpus = []\n", "policy.cpus"),
    ];
    let good = launch_file("malformed", &[2], "random", "");
    let out = common::pd(&["launch", "--check", good.to_str().unwrap()]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    for (from, to, named) in cases {
        let text = std::fs::read_to_string(&good).unwrap();
        assert!(text.contains(from), "{from} not in {text}");
        let bad = good.with_file_name(format!("bad-{}.toml", named.len()));
        std::fs::write(&bad, text.replacen(from, to, 1)).unwrap();
        let out = common::pd(&["launch", "--check", bad.to_str().unwrap()]);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{to}: accepted");
        assert!(
            stderr.contains(named) && stderr.contains(bad.to_str().unwrap()),
            "{to}: the error does not name {named} and the file:\n{stderr}"
        );
        assert!(!stderr.contains("panicked"), "{stderr}");
    }
}

#[test]
fn two_runs_at_once_do_not_interfere() {
    let file = launch_file("concurrent", &[2, 15], "random", "");
    let reference = in_process(&file);
    let (a, b) = (Launch::start(&file), Launch::start(&file));
    for (status, report, stderr) in [a.finish(), b.finish()] {
        assert!(status.success(), "{stderr}");
        assert_eq!(keys_of_json(&report), reference);
        assert!(leftovers(&report).is_empty());
    }
}

/// The CPUs `pid` may run on, as /proc lists them ("0", "0-1").
fn allowed_cpus(pid: i32) -> String {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    status
        .lines()
        .find_map(|l| l.strip_prefix("Cpus_allowed_list:"))
        .unwrap()
        .trim()
        .to_string()
}

#[test]
fn env_and_policy_pinned_to_one_cpu_hand_it_over_and_give_the_same_returns() {
    let file = launch_file("one-cpu", &[7], "expert", "wait = \"yield\"");
    edit(
        &file,
        "[policy]\n",
        "[env]\ncpus = [0]\n\n[policy]\ncpus = [0]\n",
    );
    let mut launch = Launch::start(&file);
    let (prompt, policy, env) = (
        launch.pid_of("prompt"),
        launch.pid_of("policy"),
        launch.pid_of("env"),
    );
    // The expert takes ~10 ms a step over 200 steps: every process is still there.
    assert_eq!(
        (allowed_cpus(policy), allowed_cpus(env)),
        ("0".to_string(), "0".to_string())
    );
    assert_eq!(
        allowed_cpus(prompt),
        allowed_cpus(std::process::id() as i32),
        "a process with no cpus field runs where its launcher may"
    );
    let (status, report, stderr) = launch.finish();
    assert!(status.success(), "pd launch failed:\n{stderr}");
    assert_eq!(keys_of_json(&report), in_process(&file));
    assert!(leftovers(&report).is_empty(), "{:?}", leftovers(&report));
}

/// The `pd profile` commands of docs/runtime.md, both committed profile files: a
/// summary per wait strategy with every hop of every step sampled and
/// ordered percentiles (timing itself is for a quiet machine to read, not
/// for a test to assert).
#[test]
fn the_committed_profiles_sample_every_hop_of_every_step() {
    for (file, waits) in [
        ("launch/profile.toml", ["spin-then-block:3000", "block"]),
        ("launch/profile-one-core.toml", ["yield", "block"]),
    ] {
        let out = common::pd(&[
            "profile",
            repo_root().join(file).to_str().unwrap(),
            "--no-viewer",
            "--json",
        ]);
        assert!(
            out.status.success(),
            "{file}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        let profiles: Value =
            serde_json::from_slice(&out.stdout).unwrap_or_else(|e| panic!("{file}: {e}"));
        let profiles = profiles.as_array().unwrap();
        assert_eq!(
            profiles
                .iter()
                .map(|p| p["wait"].as_str().unwrap())
                .collect::<Vec<_>>(),
            waits,
            "{file}"
        );
        for profile in profiles {
            for hop in [
                "env→policy transport",
                "policy compute",
                "policy→env transport",
                "env step",
                "step round trip",
            ] {
                let stats = profile["hops"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .find(|h| h["hop"] == hop)
                    .unwrap_or_else(|| panic!("{file}: no {hop}"));
                assert_eq!(
                    stats["count"], 1000,
                    "{file} {}: 5 episodes of 200 steps",
                    profile["wait"]
                );
                let q: Vec<f64> = ["p50_us", "p90_us", "p99_us", "max_us"]
                    .iter()
                    .map(|k| stats[k].as_f64().unwrap())
                    .collect();
                assert!(
                    q[0] > 0.0 && q.windows(2).all(|w| w[0] <= w[1]),
                    "{file} {hop}: {q:?}"
                );
            }
        }
    }
}
