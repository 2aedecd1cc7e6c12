//! The `pd` commands as a user runs them: output of `env list`, `demo` and
//! `env bench`, and clear errors (file, field, value, what to do) for bad input.

mod common;

use common::{pd, tempdir};
use serde_json::Value;

fn stdout(out: &std::process::Output) -> String {
    String::from_utf8_lossy(&out.stdout).into_owned()
}

fn stderr(out: &std::process::Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

#[test]
fn env_list_shows_every_suite_with_its_split() {
    let out = pd(&["env", "list"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let text = stdout(&out);
    for line in [
        "cheetah-vel    20    6      200     40",
        "ant-dir-ood    27    8      200     50  [8,13,16,20,22,26,32,37]",
        "reach          39    4      500     50  [1-5,7,8,10-14,17-19]",
    ] {
        assert!(text.contains(line), "missing {line:?} in:\n{text}");
    }
    let out = pd(&["env", "list", "--json"]);
    let suites: Value = serde_json::from_slice(&out.stdout).expect("env list --json prints JSON");
    let ant = suites
        .as_array()
        .unwrap()
        .iter()
        .find(|s| s["info"]["name"] == "ant-dir")
        .expect("ant-dir listed");
    assert_eq!(ant["test"], serde_json::json!([6, 17, 23, 30, 41]));
    assert_eq!(ant["train"].as_array().unwrap().len(), 45);
}

/// `pd env list | head -0`: the reader gone before the first line, pd ends
/// quietly with the status a shell gives a tool SIGPIPE ended (141),
/// without a panic (SIGPIPE itself stays ignored: dying of it mid-run left
/// a run's files behind, tests/launcher_death.rs).
#[test]
fn a_closed_pipe_ends_pd_quietly() {
    let (reader, writer) = std::io::pipe().unwrap();
    drop(reader);
    let out = std::process::Command::new(common::binary("pd"))
        .args(["env", "list"])
        .stdout(writer)
        .stderr(std::process::Stdio::piped())
        .output()
        .unwrap();
    assert_eq!(
        out.status.code(),
        Some(128 + libc::SIGPIPE),
        "{}",
        stderr(&out)
    );
    assert!(!stderr(&out).contains("panicked"), "{}", stderr(&out));
}

#[test]
fn demo_runs_every_suite_and_the_reach_expert_reaches_every_goal() {
    let out = pd(&["demo"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let text = stdout(&out);
    for suite in [
        "cheetah-dir",
        "cheetah-vel",
        "ant-dir",
        "ant-dir-ood",
        "reach",
    ] {
        assert!(
            text.lines().any(|l| l.starts_with(&format!("{suite} ("))),
            "no summary line for {suite} in:\n{text}"
        );
    }
    let reach: Vec<&str> = text
        .lines()
        .skip_while(|l| !l.starts_with("reach ("))
        .skip(1)
        .collect();
    assert_eq!(reach.len(), 5, "one line per reach test task:\n{text}");
    assert!(
        reach.iter().all(|l| l.contains("reached the goal at step")),
        "{text}"
    );
}

#[test]
fn env_bench_reports_every_measurement() {
    let out = pd(&[
        "env",
        "bench",
        "--suite",
        "cheetah-vel",
        "--suite",
        "reach",
        "--steps",
        "10",
        "--repeats",
        "1",
        "--batch",
        "2",
        "--json",
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let results: Value = serde_json::from_slice(&out.stdout).expect("env bench --json prints JSON");
    let results = results.as_array().unwrap();
    assert_eq!(results.len(), 2);
    for r in results {
        for key in [
            "bare_us",
            "single_us",
            "batch_one_thread_us",
            "batched_us",
            "overhead_ratio",
            "batch_speedup",
        ] {
            assert!(r[key].as_f64().unwrap() > 0.0, "{key} in {r}");
        }
    }
    let out = pd(&["env", "bench", "--steps", "0"]);
    assert!(!out.status.success());
    assert!(
        stderr(&out).contains("--steps must be at least 1"),
        "{}",
        stderr(&out)
    );
}

/// Writes state and actions files and runs `pd env replay` on them.
fn replay(suite: &str, task: &str, state: &str, actions: &str) -> std::process::Output {
    let dir = tempdir("replay");
    std::fs::write(dir.join("state.json"), state).unwrap();
    std::fs::write(dir.join("actions.json"), actions).unwrap();
    let out = pd(&[
        "env",
        "replay",
        "--suite",
        suite,
        "--task",
        task,
        "--state",
        dir.join("state.json").to_str().unwrap(),
        "--actions",
        dir.join("actions.json").to_str().unwrap(),
    ]);
    std::fs::remove_dir_all(&dir).ok();
    out
}

const CHEETAH_STATE: &str =
    r#"{"qpos": [0, 0, 0, 0, 0, 0, 0, 0, 0], "qvel": [0, 0, 0, 0, 0, 0, 0, 0, 0]}"#;

#[test]
fn env_replay_prints_one_json_line_per_step() {
    let out = replay(
        "cheetah-vel",
        "3",
        CHEETAH_STATE,
        "[[0.1, 0.2, 0.3, 0.4, 0.5, 0.6], [1, 1, 1, 1, 1, 1], [0, 0, 0, 0, 0, 0]]",
    );
    assert!(out.status.success(), "{}", stderr(&out));
    let lines: Vec<Value> = stdout(&out)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 3);
    for (i, line) in lines.iter().enumerate() {
        assert_eq!(line["step"], i);
        assert_eq!(line["obs"].as_array().unwrap().len(), 20);
        assert_eq!(line["terminated"], false);
        assert_eq!(line["truncated"], false);
        // cheetah-vel task 3: goal 0.3; reward = -|v - 0.3| - 0.05 Σa².
        let v = line["terms"]["forward_vel"].as_f64().unwrap();
        let ctrl = line["terms"]["ctrl_cost"].as_f64().unwrap();
        assert!((line["reward"].as_f64().unwrap() - (-(v - 0.3).abs() - ctrl)).abs() < 1e-12);
    }
    assert!((lines[0]["terms"]["ctrl_cost"].as_f64().unwrap() - 0.05 * 0.91).abs() < 1e-12);
}

#[test]
fn env_replay_errors_name_the_problem() {
    let cases: [(&str, &str, &str, &str, &[&str]); 8] = [
        (
            "cheetah-run",
            "0",
            CHEETAH_STATE,
            "[]",
            &["unknown suite 'cheetah-run'", "cheetah-vel"],
        ),
        (
            "cheetah-vel",
            "40",
            CHEETAH_STATE,
            "[]",
            &["cheetah-vel has no task 40", "0 to 39"],
        ),
        (
            "cheetah-vel",
            "0",
            r#"{"qpos": [0, 0], "qvel": [0, 0, 0, 0, 0, 0, 0, 0, 0]}"#,
            "[]",
            &["qpos has length 2, expected 9"],
        ),
        (
            "cheetah-vel",
            "0",
            r#"{"qvel": []}"#,
            "[]",
            &[
                "state.json is not valid physics state JSON",
                "missing field `qpos`",
            ],
        ),
        (
            "cheetah-vel",
            "0",
            CHEETAH_STATE,
            "[[0, 0, 0]]",
            &["action has length 3, expected 6"],
        ),
        // JSON has no inf or NaN; an overflowing number is refused by position.
        (
            "cheetah-vel",
            "0",
            CHEETAH_STATE,
            "[[0, 0, 0, 0, 0, 1e999]]",
            &[
                "actions.json is not valid",
                "number out of range at line 1 column 22",
            ],
        ),
        (
            "ant-dir",
            "0",
            CHEETAH_STATE,
            "[]",
            &["ant-dir: qpos has length 9, expected 15"],
        ),
        (
            "cheetah-vel",
            "0",
            CHEETAH_STATE,
            "[[0, 0, 0, 0, 0, 0]",
            &["actions.json is not valid action list JSON", "line 1"],
        ),
    ];
    for (suite, task, state, actions, expected) in cases {
        let out = replay(suite, task, state, actions);
        assert!(
            !out.status.success(),
            "{suite} {task} {state} {actions} should fail"
        );
        let err = stderr(&out);
        assert!(err.starts_with("error: "), "{err}");
        for needle in expected {
            assert!(err.contains(needle), "expected {needle:?} in {err:?}");
        }
        assert!(
            stdout(&out).is_empty(),
            "nothing is printed on stdout when the input is bad"
        );
    }
    let out = pd(&[
        "env",
        "replay",
        "--suite",
        "reach",
        "--task",
        "0",
        "--state",
        "/nonexistent/state.json",
        "--actions",
        "/nonexistent/a.json",
    ]);
    assert!(
        stderr(&out).contains("cannot read /nonexistent/state.json"),
        "{}",
        stderr(&out)
    );
}

#[test]
fn tiny_collect_then_data_info() {
    let dir = tempdir("collect");
    let out = dir.to_str().unwrap();
    // Medium alone: it is placed between the task's expert and random files, so they come with it.
    let collect = |extra: &[&str]| {
        pd(&[
            &[
                "collect",
                "--suite",
                "reach",
                "--tasks",
                "6",
                "--episodes",
                "2",
                "--quality",
                "medium",
                "--out",
                out,
            ][..],
            extra,
        ]
        .concat())
    };
    let first = collect(&[]);
    assert!(first.status.success(), "{}", stderr(&first));
    for quality in ["expert", "medium", "random"] {
        assert!(
            stdout(&first).contains(&format!("wrote   reach task 6 ({quality}): mean return")),
            "{}",
            stdout(&first)
        );
    }
    let second = collect(&[]);
    assert!(
        stdout(&second).contains("kept    reach task 6 (expert) (already complete)"),
        "{}",
        stdout(&second)
    );

    let info = pd(&["data", "info", out]);
    assert!(info.status.success(), "{}", stderr(&info));
    let text = stdout(&info);
    assert!(
        text.lines()
            .any(|l| l.starts_with("reach           6 expert         2    1000")),
        "{text}"
    );
    assert!(text.contains("medium's share of the way from random to expert (the band is 30–70 %):\nreach        1 tasks, "), "{text}");
    assert!(text.trim_end().ends_with("all within the band"), "{text}");
    let file = dir.join("reach/task006-expert.safetensors");
    let meta: Value = serde_json::from_slice(&pd(&["data", "info", file.to_str().unwrap()]).stdout)
        .expect("one file's metadata is JSON");
    assert_eq!(meta["quality"], "expert");
    assert_eq!(meta["episodes"], 2);

    for (args, needle) in [
        (
            vec!["collect", "--suite", "reach", "--tasks", "77", "--out", out],
            "reach has no task 77",
        ),
        (
            vec![
                "collect", "--suite", "reach", "--tasks", "six", "--out", out,
            ],
            "--tasks: 'six' is not a task index",
        ),
        (
            vec![
                "collect",
                "--suite",
                "reach",
                "--quality",
                "superb",
                "--out",
                out,
            ],
            "unknown dataset quality 'superb'",
        ),
        (
            vec!["data", "info", "/nonexistent-data"],
            "/nonexistent-data",
        ),
        (
            vec![
                "collect",
                "--suite",
                "reach",
                "--mppi-noise-correlation",
                "0.5",
                "--out",
                out,
            ],
            "they go with --expert mppi",
        ),
        (
            vec![
                "collect", "--suite", "reach", "--expert", "mppi", "--out", out,
            ],
            "reach's is fixed",
        ),
        (
            vec![
                "collect",
                "--suite",
                "cheetah-vel",
                "--expert",
                "mppi",
                "--mppi-noise-correlation",
                "1",
                "--out",
                out,
            ],
            "--mppi-noise-correlation 1: invalid MPPI noise_correlation: 1; expected a correlation in [0, 1)",
        ),
        (
            vec![
                "collect",
                "--suite",
                "cheetah-dir",
                "--expert",
                "mppi",
                "--mppi-samples",
                "0",
                "--out",
                out,
            ],
            "--mppi-samples 0 and --mppi-noise-correlation 0: invalid MPPI samples: 0; expected at least 1",
        ),
        (
            vec![
                "collect", "--suite", "ant-dir", "--expert", "sac", "--out", out,
            ],
            "--expert chooses the cheetah's expert",
        ),
        (
            vec![
                "collect",
                "--suite",
                "cheetah-dir",
                "--expert",
                "sac",
                "--mppi-samples",
                "64",
                "--out",
                out,
            ],
            "they go with --expert mppi",
        ),
        (
            vec![
                "collect",
                "--suite",
                "cheetah-dir",
                "--expert",
                "planner",
                "--out",
                out,
            ],
            "--expert planner: expected sac or mppi",
        ),
    ] {
        let out = pd(&args);
        assert!(!out.status.success(), "{args:?} should fail");
        assert!(
            stderr(&out).contains(needle),
            "expected {needle:?} in {}",
            stderr(&out)
        );
    }
    let no_experts = common::tempdir("no-experts");
    let ant = std::process::Command::new(common::binary("pd"))
        .args([
            "collect",
            "--suite",
            "ant-dir",
            "--tasks",
            "6",
            "--quality",
            "expert",
            "--out",
            out,
        ])
        .env("PD_EXPERTS_DIR", &no_experts)
        .output()
        .unwrap();
    assert!(
        !ant.status.success() && stderr(&ant).contains("pd expert train --suite ant-dir --install"),
        "{}",
        stderr(&ant)
    );
    let cheetah = std::process::Command::new(common::binary("pd"))
        .args([
            "collect",
            "--suite",
            "cheetah-dir",
            "--tasks",
            "0",
            "--quality",
            "expert",
            "--out",
            out,
        ])
        .env("PD_EXPERTS_DIR", &no_experts)
        .output()
        .unwrap();
    assert!(
        !cheetah.status.success() && stderr(&cheetah).contains("cheetah-dir.safetensors"),
        "{}",
        stderr(&cheetah)
    );
    let empty = tempdir("empty-data");
    assert!(
        stderr(&pd(&["data", "info", empty.to_str().unwrap()])).contains("no dataset files under")
    );
    std::fs::remove_dir_all(&dir).ok();
    std::fs::remove_dir_all(&empty).ok();
    std::fs::remove_dir_all(&no_experts).ok();
}

/// Every file under `dir`, recursively.
fn files_under(dir: &std::path::Path) -> Vec<std::path::PathBuf> {
    let mut found = Vec::new();
    for entry in std::fs::read_dir(dir).into_iter().flatten().flatten() {
        let path = entry.path();
        if path.is_dir() {
            found.extend(files_under(&path))
        } else {
            found.push(path)
        }
    }
    found.sort();
    found
}

#[test]
fn killed_collect_leaves_no_partial_file_and_resumes() {
    use std::io::{BufRead, BufReader};
    use std::process::{Command, Stdio};
    let dir = tempdir("killed-collect");
    let args = [
        "collect",
        "--suite",
        "cheetah-dir",
        "--tasks",
        "0,1",
        "--quality",
        "random,expert",
        "--episodes",
        "1",
        "--threads",
        "2",
        "--out",
        dir.to_str().unwrap(),
    ];
    let mut child = Command::new(common::binary("pd"))
        .args(args)
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    // Random files are done at once; the MPPI expert takes seconds. Kill it
    // once the first file is written.
    let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
    let first = lines.next().expect("a line").unwrap();
    assert!(first.starts_with("wrote   cheetah-dir task"), "{first}");
    let killed = child.id();
    child.kill().unwrap();
    child.wait().unwrap();
    let name_of = |file: &std::path::Path| file.file_name().unwrap().to_string_lossy().into_owned();
    for file in files_under(&dir) {
        let name = name_of(&file);
        if name.starts_with('.') {
            // Killed mid-write (the other thread's file being synced): the
            // dead writer's temporary file, never a data file's name.
            assert!(
                name.contains(&format!(".safetensors.tmp-{killed}-")),
                "only complete files and the killed writer's temporary ones are left: {}",
                file.display()
            );
            continue;
        }
        assert!(
            name.ends_with(".safetensors"),
            "only complete files are left: {}",
            file.display()
        );
        let info = pd(&["data", "info", file.to_str().unwrap()]);
        assert!(
            info.status.success(),
            "{} is valid: {}",
            file.display(),
            stderr(&info)
        );
    }
    let rerun = pd(&args);
    assert!(rerun.status.success(), "{}", stderr(&rerun));
    assert!(
        stdout(&rerun).contains("kept    cheetah-dir task"),
        "{}",
        stdout(&rerun)
    );
    let left = files_under(&dir);
    assert!(
        left.iter().all(|f| !name_of(f).starts_with('.')),
        "the rerun removes the killed run's temporary files: {left:?}"
    );
    assert_eq!(
        left.iter()
            .filter(|f| f.extension().is_some_and(|e| e == "safetensors"))
            .count(),
        4
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// `pd launch FILE --json` completes, its multi-process returns equal its
/// in-process run's, and each task's first return equals `pd eval`'s
/// (`tasks`: the eval report's tasks), bit for bit.
fn assert_launch_equals_eval(launch_file: &std::path::Path, tasks: &[Value]) {
    let launched = pd(&["launch", launch_file.to_str().unwrap(), "--json"]);
    assert!(launched.status.success(), "{}", stderr(&launched));
    let launched: Value = serde_json::from_slice(&launched.stdout).unwrap();
    assert_eq!(launched["in_process_identical"], true);
    let bits = |task: u64| {
        launched["report"]["results"]
            .as_array()
            .unwrap()
            .iter()
            .find(|r| r["task"] == task)
            .unwrap()["episode_return"]
            .as_f64()
            .unwrap()
    };
    for t in tasks {
        // Both are f32 returns: pd launch prints them as f32, pd eval as f64.
        assert_eq!(
            bits(t["task"].as_u64().unwrap()) as f32,
            t["returns"][0].as_f64().unwrap() as f32,
            "task {}",
            t["task"]
        );
    }
}

/// The training commands of docs/prompt-dt.md, at the smallest sizes: `pd train dt` at
/// smoke scale on the committed few-shot data, and `pd expert train` then
/// `pd expert eval` on a few steps.
#[test]
fn training_commands_write_checkpoints_that_load() {
    let dir = tempdir("train");
    let (dt, fewshot) = (dir.join("dt"), common::repo_root().join("data/fewshot"));
    let out = pd(&[
        "train",
        "dt",
        "--suite",
        "cheetah-vel",
        "--scale",
        "smoke",
        "--data",
        fewshot.to_str().unwrap(),
        "--tasks",
        "test",
        "--out",
        dt.to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let config: Value =
        serde_json::from_slice(&std::fs::read(dt.join("config.json")).unwrap()).unwrap();
    assert_eq!(config["suite"], "cheetah-vel");
    assert_eq!(config["tasks"], serde_json::json!([2, 7, 15, 23, 26]));
    let bad = pd(&[
        "train",
        "dt",
        "--suite",
        "cheetah-vel",
        "--scale",
        "huge",
        "--out",
        dt.to_str().unwrap(),
    ]);
    assert!(
        stderr(&bad).contains("unknown scale 'huge': expected smoke, cpu or paper"),
        "{}",
        stderr(&bad)
    );

    // pd eval: every test task, its expert and random dataset returns, the normalised score.
    let eval = pd(&[
        "eval",
        "--suite",
        "cheetah-vel",
        "--checkpoint",
        dt.to_str().unwrap(),
        "--episodes",
        "1",
        "--data",
        fewshot.to_str().unwrap(),
        "--json",
    ]);
    assert!(eval.status.success(), "{}", stderr(&eval));
    let report: Value = serde_json::from_slice(&eval.stdout).unwrap();
    let tasks = report["tasks"].as_array().unwrap();
    assert_eq!(
        tasks
            .iter()
            .map(|t| t["task"].as_u64().unwrap())
            .collect::<Vec<_>>(),
        vec![2, 7, 15, 23, 26]
    );
    for t in tasks {
        let (r, e, n) = (
            t["mean"].as_f64().unwrap(),
            t["expert_return"].as_f64().unwrap(),
            t["normalised"].as_f64().unwrap(),
        );
        let random = t["random_return"].as_f64().unwrap();
        assert!(
            (n - 100.0 * (r - random) / (e - random)).abs() < 1e-9,
            "{t}"
        );
    }
    let wrong = pd(&[
        "eval",
        "--suite",
        "cheetah-vel",
        "--checkpoint",
        dt.to_str().unwrap(),
        "--method",
        "mt-orl",
        "--data",
        fewshot.to_str().unwrap(),
    ]);
    assert!(
        stderr(&wrong).contains("trained with prompts (Prompt-DT)")
            && stderr(&wrong).contains("--method mt-orl"),
        "{}",
        stderr(&wrong)
    );

    // The same checkpoint as the policy service of a launched run: the
    // multi-process returns equal the in-process run's (pd launch checks
    // that) and pd eval's, bit for bit.
    let launch_file = dir.join("prompt-dt.toml");
    let toml = format!(
        "suite = \"cheetah-vel\"\ncheck_in_process = true\n[policy]\nbackend = \"prompt-dt\"\ncheckpoint = {:?}\n[prompt]\ndata = {:?}\n",
        dt.display().to_string(),
        fewshot.display().to_string()
    );
    std::fs::write(&launch_file, toml).unwrap();
    assert_launch_equals_eval(&launch_file, tasks);
    std::fs::write(
        &launch_file,
        "suite = \"cheetah-vel\"\n[policy]\nbackend = \"prompt-dt\"\n",
    )
    .unwrap();
    let refused = pd(&["launch", launch_file.to_str().unwrap(), "--check"]);
    assert!(
        stderr(&refused).contains("policy.checkpoint") && stderr(&refused).contains("pd train dt"),
        "{}",
        stderr(&refused)
    );

    let (run, policy) = (dir.join("sac"), dir.join("ant.safetensors"));
    let out = pd(&[
        "expert",
        "train",
        "--suite",
        "ant-dir",
        "--steps",
        "300",
        "--out",
        run.to_str().unwrap(),
        "--install",
        policy.to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let eval = pd(&[
        "expert",
        "eval",
        "--suite",
        "ant-dir",
        "--policy",
        policy.to_str().unwrap(),
        "--episodes",
        "1",
    ]);
    assert!(eval.status.success(), "{}", stderr(&eval));
    assert!(
        String::from_utf8_lossy(&eval.stdout).contains("ant-dir: mean over test tasks"),
        "{}",
        String::from_utf8_lossy(&eval.stdout)
    );

    // A cheetah SAC expert, installed where PD_EXPERTS_DIR points, makes
    // `pd collect`'s data (SAC is the cheetah's default), whose metadata
    // names it.
    let experts = dir.join("experts");
    let out = pd(&[
        "expert",
        "train",
        "--suite",
        "cheetah-dir",
        "--steps",
        "300",
        "--out",
        dir.join("sac-cheetah").to_str().unwrap(),
        "--install",
        experts.join("cheetah-dir.safetensors").to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let data = dir.join("sac-data");
    let collect = std::process::Command::new(common::binary("pd"))
        .args([
            "collect",
            "--suite",
            "cheetah-dir",
            "--tasks",
            "1",
            "--quality",
            "expert",
            "--episodes",
            "1",
            "--out",
            data.to_str().unwrap(),
        ])
        .env("PD_EXPERTS_DIR", &experts)
        .output()
        .unwrap();
    assert!(collect.status.success(), "{}", stderr(&collect));
    let meta: Value = serde_json::from_slice(
        &pd(&[
            "data",
            "info",
            data.join("cheetah-dir/task001-expert.safetensors")
                .to_str()
                .unwrap(),
        ])
        .stdout,
    )
    .expect("one file's metadata is JSON");
    assert_eq!(
        (
            meta["generator"]["name"].as_str(),
            meta["generator"]["settings"]["expert"]["sac"]["training_steps"].as_u64()
        ),
        (Some("sac"), Some(300))
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// The diffuser commands of docs/prompt-diffuser.md at smoke scale on the committed
/// Prompt-DT and few-shot data: `pd train diffuser`, `pd tune diffuser` for
/// two tasks into a folder of per-task checkpoints, `pd eval --method
/// prompt-diffuser` on them, and a launched run with the diffuser backend
/// whose multi-process returns equal pd eval's bit for bit.
#[test]
fn diffuser_commands_train_tune_and_serve_prompts() {
    let dir = tempdir("diffuser");
    let root = common::repo_root();
    let (plm, fewshot) = (
        root.join("data/checkpoints/cheetah-vel/prompt-dt"),
        root.join("data/fewshot"),
    );
    let (pre, tuned) = (dir.join("diffuser"), dir.join("tuned"));
    let s = |p: &std::path::Path| p.to_str().unwrap().to_string();
    let out = pd(&[
        "train",
        "diffuser",
        "--suite",
        "cheetah-vel",
        "--plm",
        &s(&plm),
        "--scale",
        "smoke",
        "--data",
        &s(&fewshot),
        "--tasks",
        "test",
        "--out",
        &s(&pre),
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let config: Value =
        serde_json::from_slice(&std::fs::read(pre.join("config.json")).unwrap()).unwrap();
    assert_eq!(
        (
            config["suite"].as_str(),
            config["training"]["guidance"].as_str(),
            config["model"]["steps"].as_u64(),
            &config["start"]
        ),
        (Some("cheetah-vel"), Some("dm"), Some(100), &Value::Null)
    );
    // Going on from a checkpoint keeps its prompt scaling (a fresh run fits it to these data), adds the PLM's guidance, and records where it started.
    let guided = dir.join("guided");
    let out = pd(&[
        "train",
        "diffuser",
        "--suite",
        "cheetah-vel",
        "--plm",
        &s(&plm),
        "--from",
        &s(&pre),
        "--guidance",
        "projected",
        "--scale",
        "smoke",
        "--data",
        &s(&fewshot),
        "--tasks",
        "2",
        "--out",
        &s(&guided),
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let went_on: Value =
        serde_json::from_slice(&std::fs::read(guided.join("config.json")).unwrap()).unwrap();
    assert_eq!(
        (
            went_on["training"]["guidance"].as_str(),
            &went_on["scaling"],
            went_on["start"].as_str()
        ),
        (
            Some("projected"),
            &config["scaling"],
            Some(s(&pre).as_str())
        )
    );
    assert!(went_on["final_dt_loss"].as_f64().is_some(), "{went_on}");
    let bad = pd(&[
        "train",
        "diffuser",
        "--suite",
        "cheetah-vel",
        "--plm",
        &s(&plm),
        "--from",
        &s(&dir.join("missing")),
        "--data",
        &s(&fewshot),
        "--tasks",
        "2",
        "--out",
        &s(&dir.join("x")),
    ]);
    assert!(
        stderr(&bad).contains("missing/config.json"),
        "{}",
        stderr(&bad)
    );
    // Task 7 is tuned as Table 2's random initialisation: x⁰ and y from its
    // random episodes, L_DT on its expert ones.
    for (task, init) in [("2", "expert"), ("7", "random")] {
        let out = pd(&[
            "tune",
            "diffuser",
            "--suite",
            "cheetah-vel",
            "--plm",
            &s(&plm),
            "--diffuser",
            &s(&pre),
            "--task",
            task,
            "--shots",
            "2",
            "--scale",
            "smoke",
            "--data",
            &s(&fewshot),
            "--init-quality",
            init,
            "--out",
            &s(&tuned.join(format!("task{task:0>3}"))),
        ]);
        assert!(out.status.success(), "{}", stderr(&out));
        assert!(
            stdout(&out).contains("projected guidance")
                && stdout(&out).contains(&format!("on tasks [{task}]")),
            "{}",
            stdout(&out)
        );
    }
    let tuned_config: Value =
        serde_json::from_slice(&std::fs::read(tuned.join("task007/config.json")).unwrap()).unwrap();
    assert_eq!(
        tuned_config["start"].as_str(),
        Some(s(&pre).as_str()),
        "a tuned checkpoint names the diffuser it was tuned from"
    );
    let every = serde_json::json!(["expert", "medium", "random"]);
    assert_eq!(
        (
            &config["scaling_qualities"],
            &tuned_config["prompt_qualities"],
            &tuned_config["scaling_qualities"]
        ),
        (&every, &serde_json::json!(["random"]), &every),
        "the scaler is fitted on every quality and kept in tuning; the prompts are the initialisation's"
    );
    let bad = pd(&[
        "tune",
        "diffuser",
        "--suite",
        "cheetah-vel",
        "--plm",
        &s(&plm),
        "--diffuser",
        &s(&pre),
        "--task",
        "2",
        "--guidance",
        "sideways",
        "--out",
        &s(&dir.join("x")),
    ]);
    assert!(
        stderr(&bad).contains("unknown guidance 'sideways': expected dm, dt, sum or projected"),
        "{}",
        stderr(&bad)
    );
    let bad = pd(&[
        "tune",
        "diffuser",
        "--suite",
        "cheetah-vel",
        "--plm",
        &s(&plm),
        "--diffuser",
        &s(&dir.join("missing")),
        "--task",
        "2",
        "--data",
        &s(&fewshot),
        "--out",
        &s(&dir.join("x")),
    ]);
    assert!(
        stderr(&bad).contains("missing/config.json") && stderr(&bad).contains("pd train diffuser"),
        "{}",
        stderr(&bad)
    );
    assert!(!dir.join("x").exists(), "a refused run writes nothing");

    let eval_at = |flags: &[&str]| -> Value {
        let eval = pd(&[
            &[
                "eval",
                "--suite",
                "cheetah-vel",
                "--checkpoint",
                &s(&plm),
                "--method",
                "prompt-diffuser",
                "--diffuser",
                &s(&tuned),
                "--tasks",
                "2,7",
                "--episodes",
                "1",
                "--data",
                &s(&fewshot),
                "--json",
            ],
            flags,
        ]
        .concat());
        assert!(eval.status.success(), "{}", stderr(&eval));
        serde_json::from_slice(&eval.stdout).unwrap()
    };
    let own = eval_at(&[]);
    assert!(
        own["prompts"].as_str().unwrap().starts_with("diffuser"),
        "{own}"
    );
    // The launch below samples at β = 0 (the tuned checkpoints' own is 0.5): the override reaches the service.
    let report = eval_at(&["--temperature", "0"]);
    assert!(
        report["prompts"]
            .as_str()
            .unwrap()
            .ends_with("temperature 0)"),
        "{report}"
    );
    assert_ne!(
        report["tasks"], own["tasks"],
        "β = 0 gives other prompts, so other returns"
    );
    // Table 2's random initialisation: the condition from a random episode.
    let random_init = eval_at(&["--init-quality", "random"]);
    assert_ne!(
        random_init["tasks"], own["tasks"],
        "a random episode's y gives other prompts, so other returns"
    );
    for (flags, expected) in [
        (["--temperature", "1.5"], "expected 0 ≤ β ≤ 1"),
        (["--temperature", "cold"], "'cold' is not a number"),
    ] {
        let bad = pd(&[
            &[
                "eval",
                "--suite",
                "cheetah-vel",
                "--checkpoint",
                &s(&plm),
                "--method",
                "prompt-diffuser",
                "--diffuser",
                &s(&tuned),
            ],
            &flags[..],
        ]
        .concat());
        assert!(
            !bad.status.success() && stderr(&bad).contains(expected),
            "{flags:?}: {}",
            stderr(&bad)
        );
    }
    for (flag, value) in [("--temperature", "0"), ("--init-quality", "random")] {
        let bad = pd(&[
            "eval",
            "--suite",
            "cheetah-vel",
            "--checkpoint",
            &s(&plm),
            flag,
            value,
        ]);
        assert!(
            stderr(&bad).contains(&format!("{flag} is for --method prompt-diffuser")),
            "{}",
            stderr(&bad)
        );
    }
    let untuned = pd(&[
        "eval",
        "--suite",
        "cheetah-vel",
        "--checkpoint",
        &s(&plm),
        "--method",
        "prompt-diffuser",
        "--diffuser",
        &s(&tuned),
        "--tasks",
        "15",
        "--episodes",
        "1",
        "--data",
        &s(&fewshot),
    ]);
    assert!(
        stderr(&untuned).contains("task015")
            && stderr(&untuned).contains("pd tune diffuser --task 15"),
        "{}",
        stderr(&untuned)
    );

    let launch_file = dir.join("diffuser.toml");
    let toml = format!(
        "suite = \"cheetah-vel\"\ntasks = [2, 7]\ncheck_in_process = true\n[policy]\nbackend = \"prompt-dt\"\ncheckpoint = {:?}\n[prompt]\nbackend = \"diffuser\"\ncheckpoint = {:?}\ndata = {:?}\ntemperature = 0.0\n",
        s(&plm),
        s(&tuned),
        s(&fewshot)
    );
    std::fs::write(&launch_file, toml).unwrap();
    assert_launch_equals_eval(&launch_file, report["tasks"].as_array().unwrap());
    let too_hot = launch_file.with_file_name("too-hot.toml");
    std::fs::write(
        &too_hot,
        std::fs::read_to_string(&launch_file)
            .unwrap()
            .replace("temperature = 0.0", "temperature = 2.0"),
    )
    .unwrap();
    let refused = pd(&["launch", too_hot.to_str().unwrap(), "--check"]);
    assert!(
        stderr(&refused).contains("prompt.temperature")
            && stderr(&refused).contains("expected 0 ≤ β ≤ 1"),
        "{}",
        stderr(&refused)
    );
    std::fs::write(&launch_file, format!("suite = \"cheetah-vel\"\ntasks = [15]\n[prompt]\nbackend = \"diffuser\"\ncheckpoint = {:?}\ndata = {:?}\n", s(&tuned), s(&fewshot))).unwrap();
    let refused = pd(&["launch", launch_file.to_str().unwrap(), "--check"]);
    assert!(
        stderr(&refused).contains("prompt.checkpoint") && stderr(&refused).contains("task 15"),
        "{}",
        stderr(&refused)
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// `pd probe` on the committed Prompt-DT: a loss for every (history task,
/// prompt task) pair and one with returns-to-go zeroed; bad input refused.
#[test]
fn probe_reports_a_loss_per_history_and_prompt_task() {
    let root = common::repo_root();
    let plm = root.join("data/checkpoints/cheetah-vel/prompt-dt");
    let fewshot = root.join("data/fewshot");
    let out = pd(&[
        "probe",
        "--suite",
        "cheetah-vel",
        "--checkpoint",
        plm.to_str().unwrap(),
        "--data",
        fewshot.to_str().unwrap(),
        "--segments",
        "8",
        "--json",
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let probe: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(probe["tasks"], serde_json::json!([2, 7, 15, 23, 26]));
    let rows = probe["loss"].as_array().unwrap();
    assert!(
        rows.len() == 5
            && rows.iter().all(|r| r
                .as_array()
                .unwrap()
                .iter()
                .all(|l| l.as_f64().unwrap() > 0.0)),
        "{probe}"
    );
    assert_eq!(probe["rtg_zeroed"].as_array().unwrap().len(), 5);
    let zero = pd(&[
        "probe",
        "--suite",
        "cheetah-vel",
        "--checkpoint",
        plm.to_str().unwrap(),
        "--segments",
        "0",
    ]);
    assert!(
        stderr(&zero).contains("--segments must be at least 1"),
        "{}",
        stderr(&zero)
    );
}

/// `scripts/diffuser-cheetah-vel.sh`, the diffuser experiment of docs/prompt-diffuser.md, at
/// smoke scale on the committed few-shot data: every report written; run
/// again with `--guided-steps`, it adds the guided stage and tunes from it.
#[test]
fn the_diffuser_experiment_script_runs_at_smoke_scale() {
    let dir = tempdir("experiment");
    let root = common::repo_root();
    let (runs, results) = (dir.join("runs"), dir.join("results"));
    let script = |extra: &[&str]| {
        let out = std::process::Command::new("bash")
            .arg(root.join("scripts/diffuser-cheetah-vel.sh"))
            .args([
                "--scale",
                "smoke",
                "--data",
                "data/fewshot",
                "--tasks",
                "test",
                "--episodes",
                "1",
                "--runs",
                runs.to_str().unwrap(),
                "--results",
                results.to_str().unwrap(),
            ])
            .args(extra)
            .env("PD", common::binary("pd"))
            .output()
            .unwrap();
        assert!(out.status.success(), "{}{}", stdout(&out), stderr(&out));
        out
    };
    let check = |out: &std::process::Output, names: &[&str]| {
        for name in names {
            let report: Value = serde_json::from_slice(
                &std::fs::read(results.join(format!("{name}.json"))).unwrap(),
            )
            .unwrap();
            assert_eq!(
                (
                    report["seeds"].as_array().unwrap().len(),
                    report["tasks"].as_array().unwrap().len()
                ),
                (3, 5),
                "{name}"
            );
            assert!(stdout(out).contains(name), "{}", stdout(out));
        }
    };
    check(
        &script(&[]),
        &[
            "prompt-dt-expert",
            "prompt-diffuser-projected-lambda1",
            "prompt-diffuser-dm-lambda1",
        ],
    );
    assert!(
        runs.join("tuned-projected-lambda1/task026/config.json")
            .is_file()
    );

    check(
        &script(&["--guided-steps", "2"]),
        &[
            "prompt-diffuser-guided2-projected-lambda1",
            "prompt-diffuser-guided2-dm-lambda1",
        ],
    );
    let start = |path: &str| -> Option<String> {
        let config: Value =
            serde_json::from_slice(&std::fs::read(runs.join(path).join("config.json")).unwrap())
                .unwrap();
        config["start"].as_str().map(str::to_string)
    };
    assert_eq!(
        start("diffuser-guided2-lambda1"),
        Some(runs.join("diffuser").to_str().unwrap().to_string())
    );
    assert_eq!(
        start("tuned-guided2-dm-lambda1/task026"),
        Some(
            runs.join("diffuser-guided2-lambda1")
                .to_str()
                .unwrap()
                .to_string()
        )
    );
    std::fs::remove_dir_all(&dir).ok();
}
