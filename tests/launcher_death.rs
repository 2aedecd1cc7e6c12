//! When the launcher itself dies or loses its reader, nothing is left
//! behind: `pd profile … 2>&1 | head -N` for a sample of N covering both
//! runs, a SIGKILL of the launcher mid-run swept by the next start while a
//! live run is left alone, and a bounded soak of random SIGKILLs of the
//! launcher and its services (`PD_SOAK_KILLS`, default 6; 100 by command:
//! `PD_SOAK_KILLS=100 cargo test --release --test launcher_death soak`).

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use common::{binary, repo_root, tempdir};
use pd_protocol::RunId;
use rand::{Rng, SeedableRng};
use serde_json::Value;

/// Every file in /dev/shm or iceoryx2's folder whose run id starts with
/// `stem` (the launch file's name: run ids are `<stem>-<pid>[-<i>]`).
fn files_of_runs(stem: &str) -> Vec<PathBuf> {
    let mut found = Vec::new();
    for dir in ["/dev/shm", "/tmp/iceoryx2"] {
        let mut folders = vec![PathBuf::from(dir)];
        while let Some(folder) = folders.pop() {
            let Ok(entries) = std::fs::read_dir(&folder) else {
                continue;
            };
            for entry in entries.flatten() {
                if entry
                    .file_name()
                    .to_string_lossy()
                    .starts_with(&format!("pd_{stem}-"))
                {
                    found.push(entry.path());
                } else if entry.file_type().is_ok_and(|t| t.is_dir()) {
                    folders.push(entry.path());
                }
            }
        }
    }
    found
}

/// The pid and command line of every process whose arguments hold
/// `--run <stem>-` (the services of those runs).
fn processes_of_runs(stem: &str) -> Vec<(i32, String)> {
    let mut found = Vec::new();
    for entry in std::fs::read_dir("/proc").unwrap().flatten() {
        let Some(pid) = entry.file_name().to_str().and_then(|n| n.parse().ok()) else {
            continue;
        };
        let Ok(cmdline) = std::fs::read(entry.path().join("cmdline")) else {
            continue;
        };
        let args: Vec<String> = cmdline
            .split(|&b| b == 0)
            .map(|a| String::from_utf8_lossy(a).into_owned())
            .collect();
        if args
            .windows(2)
            .any(|w| w[0] == "--run" && w[1].starts_with(&format!("{stem}-")))
        {
            found.push((pid, args.join(" ")));
        }
    }
    found
}

/// A copy of a committed launch file under the name `stem`, its data path
/// made absolute, with `episodes` episodes.
fn launch_file_copy(committed: &str, stem: &str, episodes: u32) -> PathBuf {
    let text = std::fs::read_to_string(repo_root().join(committed)).unwrap();
    let data = repo_root().join("data/fewshot");
    let text = text.replace(
        "\"../data/fewshot\"",
        &format!("{:?}", data.to_str().unwrap()),
    );
    let text = regex_free_replace_episodes(&text, episodes);
    let path = tempdir(stem).join(format!("{stem}.toml"));
    std::fs::write(&path, text).unwrap();
    path
}

fn regex_free_replace_episodes(text: &str, episodes: u32) -> String {
    text.lines()
        .map(|l| {
            if l.starts_with("episodes = ") {
                format!("episodes = {episodes}")
            } else {
                l.to_string()
            }
        })
        .collect::<Vec<_>>()
        .join("\n")
        + "\n"
}

fn wait_until(what: &str, timeout: Duration, mut done: impl FnMut() -> bool) {
    let start = Instant::now();
    while !done() {
        assert!(start.elapsed() < timeout, "{what} within {timeout:?}");
        std::thread::sleep(Duration::from_millis(50));
    }
}

#[test]
fn a_closed_pipe_stops_the_profile_and_leaves_nothing() {
    let stem = "headprofile";
    let file = launch_file_copy("launch/profile.toml", stem, 2);
    let pd = binary("pd");
    // The whole output's length first, then a sample of N through both runs.
    let full = Command::new(&pd)
        .args(["profile", file.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(
        full.status.success(),
        "{}",
        String::from_utf8_lossy(&full.stderr)
    );
    let lines = String::from_utf8_lossy(&full.stdout).lines().count()
        + String::from_utf8_lossy(&full.stderr).lines().count();
    assert!(lines > 20, "{lines} lines");
    let mut sample: Vec<usize> = vec![
        1,
        2,
        3,
        5,
        8,
        12,
        19,
        20,
        21,
        22,
        lines / 2,
        lines - 1,
        lines + 5,
    ];
    sample.dedup();
    for n in sample {
        let shell = format!(
            "{:?} profile {:?} 2>&1 | head -{n} > /dev/null",
            pd.to_str().unwrap(),
            file.to_str().unwrap()
        );
        let status = Command::new("bash")
            .args(["-c", &shell])
            .stdin(Stdio::null())
            .status()
            .unwrap();
        assert!(status.success(), "head -{n}: {status}");
        wait_until(
            &format!("head -{n}: every process of the runs gone"),
            Duration::from_secs(20),
            || processes_of_runs(stem).is_empty(),
        );
        assert_eq!(
            files_of_runs(stem),
            Vec::<PathBuf>::new(),
            "head -{n} left files"
        );
    }
}

/// `pd launch FILE --json` in the background, its stderr collected.
fn start_launch(file: &Path) -> std::process::Child {
    Command::new(binary("pd"))
        .args(["launch", file.to_str().unwrap(), "--json", "--no-viewer"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

fn claim_of(run: &str) -> PathBuf {
    PathBuf::from(format!("/dev/shm/pd_{run}_launcher"))
}

#[test]
fn a_killed_launchers_files_are_swept_by_the_next_start_and_a_live_run_is_left_alone() {
    let live_file = launch_file_copy("launch/profile.toml", "liverun", 40);
    let dead_file = launch_file_copy("launch/profile.toml", "deadrun", 40);
    let next_file = launch_file_copy("launch/profile.toml", "nextrun", 1);
    let mut live = start_launch(&live_file);
    let live_run = format!("liverun-{}", live.id());
    wait_until(
        "the live run claims its run",
        Duration::from_secs(30),
        || claim_of(&live_run).exists(),
    );
    let mut dead = start_launch(&dead_file);
    let dead_run = format!("deadrun-{}", dead.id());
    wait_until(
        "the doomed run's services start",
        Duration::from_secs(30),
        || processes_of_runs("deadrun").len() >= 3,
    );
    std::thread::sleep(Duration::from_millis(500));
    dead.kill().unwrap();
    dead.wait().unwrap();
    // Its services get SIGTERM from their parent's death; the launcher's own files stay.
    wait_until(
        "the dead run's services exit",
        Duration::from_secs(20),
        || processes_of_runs("deadrun").is_empty(),
    );
    let left = pd_protocol::cleanup::run_files(&RunId::new(&dead_run).unwrap());
    assert!(
        left.contains(&claim_of(&dead_run)),
        "the dead launcher's claim stays until a sweep: {left:?}"
    );

    let next = start_launch(&next_file).wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&next.stderr);
    assert!(next.status.success(), "{stderr}");
    assert!(
        stderr.contains(&format!(
            "of run {dead_run}: its launcher is dead (pid {})",
            dead.id()
        )),
        "{stderr}"
    );
    assert_eq!(
        pd_protocol::cleanup::run_files(&RunId::new(&dead_run).unwrap()),
        Vec::<PathBuf>::new()
    );
    // The live run kept its files and goes on to the end.
    assert!(
        claim_of(&live_run).exists(),
        "the live run's claim was touched"
    );
    live.kill().unwrap();
    live.wait().unwrap();
    let clean = Command::new(binary("pd")).arg("clean").output().unwrap();
    assert!(
        String::from_utf8_lossy(&clean.stdout)
            .contains(&format!("run {live_run}: its launcher is dead")),
        "{}",
        String::from_utf8_lossy(&clean.stdout)
    );
    assert_eq!(files_of_runs("liverun"), Vec::<PathBuf>::new());
}

/// (env, episode, return bits) of a JSON report's results, sorted.
fn returns(report: &Value) -> Vec<(u64, u64, u64)> {
    let mut keys: Vec<_> = report["report"]["results"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| {
            (
                r["env"].as_u64().unwrap(),
                r["episode"].as_u64().unwrap(),
                r["return_bits"].as_u64().unwrap(),
            )
        })
        .collect();
    keys.sort_unstable();
    keys
}

#[test]
fn soak_random_kills_of_the_launcher_and_its_services_leave_nothing_and_change_no_return() {
    let kills: usize = std::env::var("PD_SOAK_KILLS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(6);
    let dir = tempdir("soak");
    let file = dir.join("soakrun.toml");
    let data = repo_root().join("data/fewshot");
    std::fs::write(
        &file,
        format!("suite = \"cheetah-vel\"\ntasks = [2, 7]\nepisodes = 2\nseed = 3\ntimeout_s = 300\n[policy]\nbackend = \"random\"\nseed = 5\nrestart = \"on-failure\"\nmax_restarts = 100\n[env]\nrestart = \"on-failure\"\nmax_restarts = 100\n[prompt]\nquality = \"expert\"\ndata = {:?}\nrestart = \"on-failure\"\nmax_restarts = 100\n", data.to_str().unwrap()),
    )
    .unwrap();
    let clean = start_launch(&file).wait_with_output().unwrap();
    assert!(
        clean.status.success(),
        "{}",
        String::from_utf8_lossy(&clean.stderr)
    );
    let reference = returns(&serde_json::from_slice(&clean.stdout).unwrap());
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let (mut completed, mut launcher_kills) = (0, 0);
    for _ in 0..kills {
        let mut run = start_launch(&file);
        std::thread::sleep(Duration::from_millis(rng.random_range(0..1500)));
        let services = processes_of_runs("soakrun");
        let victim = rng.random_range(0..=services.len());
        if victim == services.len() || services.is_empty() {
            run.kill().unwrap();
            run.wait().unwrap();
            launcher_kills += 1;
            continue;
        }
        // SAFETY: kill only sends a signal.
        unsafe { libc::kill(services[victim].0, libc::SIGKILL) };
        let out = run.wait_with_output().unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        assert_eq!(
            returns(&serde_json::from_slice(&out.stdout).unwrap()),
            reference,
            "a run with a killed service gave other returns"
        );
        completed += 1;
    }
    let swept = Command::new(binary("pd")).arg("clean").output().unwrap();
    assert!(swept.status.success());
    wait_until("every soak process gone", Duration::from_secs(20), || {
        processes_of_runs("soakrun").is_empty()
    });
    assert_eq!(
        files_of_runs("soakrun"),
        Vec::<PathBuf>::new(),
        "after {completed} completed runs and {launcher_kills} launcher kills"
    );
}
