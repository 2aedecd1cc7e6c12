//! The viewer against real runs: `pd launch` with a `[viewer]` records the
//! run to `.rrd`, rerun's own decoder reads it back, and what it holds is
//! what the processes published; a viewer killed mid-run changes nothing
//! the run measures.

mod common;

use std::collections::BTreeMap;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use common::{binary, repo_root, tempdir};
use pd_data::Quality;
use pd_prompt::{Condition, PromptSource, PromptSpec};
use pd_protocol::{GeneratorId, Message, Prompt, PromptRequest};
use pd_sim::Suite;
use pd_viewer::Recording;
use serde_json::Value;

const TASKS: [usize; 2] = [2, 7];

/// A cheetah-vel launch file in `dir`: the committed Prompt-DT on the
/// committed tuned diffusers' prompts, tasks 2 and 7, with `extra` appended.
fn launch_file(dir: &Path, episodes: u32, extra: &str) -> PathBuf {
    let data = repo_root().join("data");
    let text = format!(
        r#"suite = "cheetah-vel"
tasks = [2, 7]
episodes = {episodes}
seed = 0
timeout_s = 300

[policy]
backend = "prompt-dt"
checkpoint = "{plm}"

[prompt]
backend = "diffuser"
checkpoint = "{diffuser}"
data = "{fewshot}"
{extra}"#,
        plm = data.join("checkpoints/cheetah-vel/prompt-dt").display(),
        diffuser = data
            .join("checkpoints/cheetah-vel/diffuser-tuned")
            .display(),
        fewshot = data.join("fewshot").display(),
    );
    let file = dir.join("viewer-run.toml");
    std::fs::write(&file, text).unwrap();
    file
}

/// `pd launch FILE --json ARGS`: the JSON it printed.
fn launch(file: &Path, args: &[&str]) -> Value {
    let out = Command::new(binary("pd"))
        .arg("launch")
        .arg(file)
        .arg("--json")
        .args(args)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "pd launch failed:\n{stderr}");
    serde_json::from_slice(&out.stdout)
        .unwrap_or_else(|e| panic!("pd launch --json printed no JSON ({e}):\n{stderr}"))
}

/// (env, episode) → (task, return bits, length) of a run's report.
fn returns(report: &Value) -> BTreeMap<(u64, u64), (u64, u32, u64)> {
    report["report"]["results"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| {
            (
                (r["env"].as_u64().unwrap(), r["episode"].as_u64().unwrap()),
                (
                    r["task"].as_u64().unwrap(),
                    r["return_bits"].as_u64().unwrap() as u32,
                    r["length"].as_u64().unwrap(),
                ),
            )
        })
        .collect()
}

/// Every frame the diffuser backend publishes for `task`'s prompt, made in
/// this process with the launch file's settings: (k, values).
fn published_frames(task: usize) -> Vec<(u32, Vec<f32>)> {
    let data = repo_root().join("data");
    let spec = PromptSpec {
        source: PromptSource::Diffuser {
            checkpoint: data.join("checkpoints/cheetah-vel/diffuser-tuned"),
            condition: Condition::FewShot,
            temperature: None,
        },
        data: data.join("fewshot"),
        quality: Quality::Expert,
        seed: 0,
    };
    let mut backend = spec.build();
    let request = PromptRequest::new(
        1,
        pd_protocol::suite_wire_id(Suite::CheetahVel.name()).unwrap(),
        task as u32,
        0.0,
        pd_data::PROMPT_LEN,
        GeneratorId::Diffuser,
    )
    .unwrap();
    let mut frames = Vec::new();
    let mut prompt = Prompt::zeroed();
    backend
        .generate(
            &request,
            &mut |frame| {
                frames.push((frame.k, frame.values().to_vec()));
                Ok(())
            },
            &mut prompt,
        )
        .unwrap();
    frames
}

#[test]
fn a_recorded_run_holds_every_denoise_step_and_every_rollout_step_as_published() {
    let dir = tempdir("viewer-record");
    let file = launch_file(&dir, 1, "\n[viewer]\nsave = \"run.rrd\"\n");
    let report = launch(&file, &[]);
    let rrd = dir.join("run.rrd");
    assert!(
        rrd.is_file(),
        "the viewer wrote no {}; the launch's report:\n{report:#}",
        rrd.display()
    );
    assert!(
        !pd_viewer::Output::partial_path(&rrd).exists(),
        "the temporary file is left behind"
    );
    let recording = Recording::read(&rrd).unwrap();
    assert!(
        recording.has_blueprint,
        "the recording carries no default blueprint"
    );

    // Rollouts: every step of every episode, the return the launcher got.
    let entity = |name: &str| {
        recording
            .entity(name)
            .unwrap_or_else(|| panic!("no {name} in\n{}", recording.summary()))
    };
    for ((env, episode), (task, return_bits, length)) in returns(&report) {
        let path = |root: &str| format!("{root}/env{env:02}/episode{episode:03}");
        let (bodies, limbs) = (
            format!("{}/bodies", path("rollout")),
            format!("{}/limbs", path("rollout")),
        );
        for part in [
            &bodies,
            &limbs,
            &path("rollout_reward"),
            &path("rollout_return"),
            &path("rollout_action"),
        ] {
            assert_eq!(
                entity(part).rows.len() as u64,
                length,
                "{part}: one row per step"
            );
        }
        assert_eq!(
            entity(&bodies).rows[0].instances.get("Points3D:positions"),
            Some(&7),
            "the cheetah's 7 bodies"
        );
        assert_eq!(
            entity(&limbs).rows[0].instances.get("LineStrips3D:strips"),
            Some(&6),
            "its 6 limbs"
        );
        let episode_return = f64::from(f32::from_bits(return_bits));
        let returns = entity(&path("rollout_return")).scalars_on("step");
        let steps: Vec<i64> = returns.iter().map(|(t, _)| *t).collect();
        assert_eq!(
            steps,
            (1..=length as i64).collect::<Vec<_>>(),
            "{}: steps 1 to {length} on the step timeline",
            path("rollout_return")
        );
        assert_eq!(
            returns.last().unwrap().1,
            vec![episode_return],
            "the last return so far is the episode's return"
        );
        let rewards: f64 = entity(&path("rollout_reward"))
            .scalars_on("step")
            .iter()
            .map(|(_, v)| v[0])
            .sum();
        assert!(
            (rewards - episode_return).abs() < 1e-3 * episode_return.abs().max(1.0),
            "the rewards sum to {rewards}, the return is {episode_return}"
        );
        let actions = entity(&path("rollout_action")).scalars_on("step");
        assert!(
            actions
                .iter()
                .all(|(_, a)| a.len() == 6 && a.iter().all(|x| x.abs() <= 1.0)),
            "6 actions in [-1, 1] a step"
        );
        let returns_plot =
            entity(&format!("episodes/returns/task{task:03}/env{env:02}")).scalars_on("episode");
        assert_eq!(returns_plot, vec![(episode as i64, vec![episode_return])]);
    }
    assert_eq!(entity("episodes/log").rows.len(), TASKS.len());

    // Denoising: one chain of N + 1 frames per task, the values pd-prompt published.
    for task in TASKS {
        let prefix = format!("denoise_k/task{task:03}");
        let chains: Vec<&str> = recording.under(&prefix).map(|(p, _)| p).collect();
        assert_eq!(
            chains.len(),
            1,
            "task {task}: one prompt request, one chain: {chains:?}"
        );
        let chain = chains[0].trim_start_matches("denoise_k/");
        let frames = published_frames(task);
        assert_eq!(frames.len(), 101, "N = 100: N + 1 frames");
        assert_eq!(
            entity(&format!("denoise_tokens/{chain}")).rows.len(),
            frames.len(),
            "a prompt tensor per reverse step"
        );
        let ks = entity(&format!("denoise_k/{chain}")).scalars_on("denoise_step");
        assert_eq!(
            ks.iter().map(|(t, k)| (*t, k[0])).collect::<Vec<_>>(),
            (0..=100).map(|t| (t, (100 - t) as f64)).collect::<Vec<_>>()
        );
        let width = 20 + 6 + 1;
        let kind = |values: &[f32], range: std::ops::Range<usize>| -> Vec<f64> {
            values
                .chunks_exact(width)
                .flat_map(|t| t[range.clone()].iter().map(|&v| f64::from(v)))
                .collect()
        };
        for (root, range) in [
            ("denoise_state", 0..20),
            ("denoise_action", 20..26),
            ("denoise_reward", 26..27),
        ] {
            let recorded = entity(&format!("{root}/{chain}")).scalars_on("denoise_step");
            assert_eq!(recorded.len(), frames.len());
            for ((step, values), (k, published)) in recorded.iter().zip(&frames) {
                assert_eq!(*step, 100 - i64::from(*k));
                assert_eq!(
                    values,
                    &kind(published, range.clone()),
                    "{root}/{chain} at k = {k}: not what pd-prompt published"
                );
            }
        }
        let poses = entity(&format!("denoise/{chain}/poses/bodies"));
        assert_eq!(poses.rows.len(), frames.len());
        assert_eq!(
            poses
                .rows
                .last()
                .unwrap()
                .instances
                .get("Points3D:positions"),
            Some(&(5 * 7)),
            "the prompt's 5 states, 7 bodies each"
        );
    }

    // `pd-viewer inspect` reads the same file back for a user.
    let out = Command::new(binary("pd-viewer"))
        .arg("inspect")
        .arg(&rrd)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        text.contains("with a blueprint")
            && text.contains("rollout/env01/episode000/bodies: 200 rows on [step]"),
        "{text}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn killing_the_viewer_mid_run_changes_neither_the_returns_nor_the_latency_samples() {
    let dir = tempdir("viewer-kill");
    // Long enough (6 episodes a task) that the kill lands mid-run even when
    // a loaded machine lets this thread read the launcher's line late.
    let file = launch_file(
        &dir,
        6,
        "\n[telemetry]\nlatency = true\n\n[viewer]\nsave = \"run.rrd\"\n",
    );
    let without = launch(&file, &["--no-viewer"]);

    let mut child = Command::new(binary("pd"))
        .arg("launch")
        .arg(&file)
        .arg("--json")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut viewer_pid = None;
    let mut killed = false;
    let mut log = String::new();
    for line in BufReader::new(child.stderr.take().unwrap()).lines() {
        let line = line.unwrap();
        log.push_str(&line);
        log.push('\n');
        if let Some(pid) = line.strip_prefix("pd launch: started viewer as pid ") {
            viewer_pid = Some(pid.trim().parse::<i32>().unwrap());
        }
        if line.starts_with("pd launch: started env as pid ") {
            // SAFETY: kill(2) on the viewer's pid, a live child of the launcher.
            unsafe { libc::kill(viewer_pid.expect("the viewer starts first"), libc::SIGKILL) };
            killed = true;
        }
    }
    let out = child.wait_with_output().unwrap();
    assert!(
        killed,
        "the launcher's log never said it started env, so the viewer was not killed:\n{log}"
    );
    assert!(
        out.status.success(),
        "the run failed after the viewer was killed:\n{log}"
    );
    let with: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(with["report"]["outcome"]["outcome"], "completed", "{log}");
    let deaths = with["report"]["deaths"].as_array().unwrap();
    assert_eq!(deaths.len(), 1, "only the viewer died: {deaths:?}\n{log}");
    assert_eq!(deaths[0]["process"], "viewer");
    assert_eq!(deaths[0]["restarted"], false);
    assert!(log.contains("the run goes on without it"), "{log}");
    assert!(
        with["report"]["rerun"].as_array().unwrap().is_empty(),
        "no episode was rerun"
    );
    assert!(
        !dir.join("run.rrd").exists(),
        "a killed viewer's recording never gets the finished name"
    );

    assert_eq!(
        returns(&with),
        returns(&without),
        "the returns differ with the viewer killed mid-run"
    );
    let counts = |run: &Value| -> BTreeMap<String, u64> {
        run["latency"]["hops"]
            .as_array()
            .unwrap()
            .iter()
            .map(|h| {
                (
                    h["hop"].as_str().unwrap().to_string(),
                    h["count"].as_u64().unwrap(),
                )
            })
            .collect()
    };
    assert_eq!(
        counts(&with),
        counts(&without),
        "every hop has as many latency samples with the viewer killed as with none"
    );
    let p50 = |run: &Value| -> Vec<(String, f64)> {
        run["latency"]["hops"]
            .as_array()
            .unwrap()
            .iter()
            .map(|h| {
                (
                    h["hop"].as_str().unwrap().to_string(),
                    h["p50_us"].as_f64().unwrap_or(f64::NAN),
                )
            })
            .collect()
    };
    // Printed, not asserted: timing on a shared machine is `pd profile`'s to measure.
    eprintln!(
        "p50 µs without a viewer: {:?}\np50 µs with the viewer killed: {:?}",
        p50(&without),
        p50(&with)
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn training_curves_reach_the_recording_as_the_progress_lines_show_them() {
    let dir = tempdir("viewer-curves");
    let rrd = dir.join("train.rrd");
    let data = repo_root().join("data/fewshot");
    let out = Command::new(binary("pd"))
        .args([
            "train",
            "dt",
            "--suite",
            "cheetah-vel",
            "--scale",
            "smoke",
            "--tasks",
            "test",
            "--data",
        ])
        .arg(&data)
        .arg("--out")
        .arg(dir.join("dt"))
        .arg("--viewer-save")
        .arg(&rrd)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // Without a terminal the progress bar prints "step S/N: loss L, grad norm G, ..." lines.
    let printed: Vec<(i64, f64)> = String::from_utf8_lossy(&out.stdout)
        .lines()
        .filter_map(|l| {
            let (step, rest) = l.strip_prefix("step ")?.split_once('/')?;
            let loss = rest.split_once(": loss ")?.1.split_once(',')?.0;
            Some((step.parse().ok()?, loss.parse().ok()?))
        })
        .collect();
    assert!(
        !printed.is_empty(),
        "no progress lines in\n{}",
        String::from_utf8_lossy(&out.stdout)
    );
    let recording = Recording::read(&rrd).unwrap();
    let losses = recording
        .entity("train/loss")
        .unwrap_or_else(|| panic!("{}", recording.summary()))
        .scalars_on("train_step");
    assert_eq!(losses.len(), printed.len(), "one point per progress line");
    for ((step, loss), (printed_step, printed_loss)) in losses.iter().zip(&printed) {
        assert_eq!(step, printed_step);
        assert!(
            (loss[0] - printed_loss).abs() <= 5e-5,
            "step {step}: recorded loss {} printed {printed_loss}",
            loss[0]
        );
    }
    for series in ["train/grad_norm", "train/lr"] {
        assert_eq!(
            recording.entity(series).map(|e| e.rows.len()),
            Some(printed.len()),
            "{series}"
        );
    }

    // A malformed line is refused by number, and no file is left behind.
    let bad = dir.join("bad.rrd");
    let mut viewer = Command::new(binary("pd-viewer"))
        .args(["curves", "--save"])
        .arg(&bad)
        .stdin(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    use std::io::Write;
    viewer
        .stdin
        .take()
        .unwrap()
        .write_all(b"{\"step\": 1, \"values\": {\"a\": 1.0}}\n{\"step\": 2}\n")
        .unwrap();
    let out = viewer.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success()
            && stderr.contains("curves, line 2: '{\"step\": 2}': missing field `values`"),
        "{stderr}"
    );
    assert!(
        !bad.exists() && !pd_viewer::Output::partial_path(&bad).exists(),
        "a refused recording leaves no file"
    );
    std::fs::remove_dir_all(&dir).ok();
}
