//! The viewer against real runs: `pd launch` with a `[viewer]` records the
//! run to `.rrd`, rerun's own decoder reads it back, and what it holds is
//! what the processes published; the recordings of the demo and of the
//! ant-dir and reach launch files open on a layout whose every view has
//! data on its timeline, the robots and prompt poses in frame; a viewer
//! killed mid-run changes nothing the run measures.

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
/// this process with the launch file's settings: (k, x^k, x̂⁰ where it has one).
fn published_frames(task: usize) -> Vec<(u32, Vec<f32>, Option<Vec<f32>>)> {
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
                frames.push((
                    frame.k,
                    frame.values().to_vec(),
                    frame.estimate().map(<[f32]>::to_vec),
                ));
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
        // One environment a task: the task's bar at the episode's end is its return.
        let bar = entity(&pd_viewer::record::return_bar_path(task as usize));
        let last = bar.latest_at("step", length as i64).unwrap();
        assert_eq!(
            last.instances.get("BarChart:values"),
            Some(&1),
            "one bar per task"
        );
        assert_eq!(bar.rows_on("step").len() as u64, length, "a bar per step");
    }
    assert_eq!(entity("episodes/log").rows.len(), TASKS.len());

    // Denoising: one chain of N + 1 frames per task, the values pd-prompt
    // published, x^k's and x̂⁰'s, on denoise_step (N − k) and on step (−k).
    for task in TASKS {
        let prefix = format!("denoise_k/task{task:03}");
        let chains: Vec<&str> = recording.under(&prefix).map(|(p, _)| p).collect();
        assert_eq!(
            chains,
            vec![format!("denoise_k/task{task:03}/prompt0").as_str()],
            "task {task}: one prompt request, one chain, named by the task"
        );
        let chain = format!("task{task:03}/prompt0");
        let frames = published_frames(task);
        assert_eq!(frames.len(), 101, "N = 100: N + 1 frames");
        assert!(
            frames.iter().all(|(k, _, e)| e.is_some() == (*k > 0)),
            "x̂⁰ beside every x^k but the last"
        );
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
        let on_step = entity(&format!("denoise_k/{chain}")).scalars_on("step");
        assert_eq!(
            on_step.iter().map(|(t, k)| (*t, k[0])).collect::<Vec<_>>(),
            (0..=100).rev().map(|k| (-k, k as f64)).collect::<Vec<_>>(),
            "on step, x^k is at −k"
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
            for ((step, values), (k, published, _)) in recorded.iter().zip(&frames) {
                assert_eq!(*step, 100 - i64::from(*k));
                assert_eq!(
                    values,
                    &kind(published, range.clone()),
                    "{root}/{chain} at k = {k}: not what pd-prompt published"
                );
            }
        }
        let estimates = entity(&format!("denoise_reward/{chain}/x0")).scalars_on("denoise_step");
        assert_eq!(estimates.len(), frames.len());
        for ((_, values), (k, published, estimate)) in estimates.iter().zip(&frames) {
            assert_eq!(
                values,
                &kind(estimate.as_ref().unwrap_or(published), 26..27),
                "x̂⁰'s rewards at k = {k} (at k = 0, the prompt's)"
            );
        }
        for column in ["xk", "x0"] {
            let poses = entity(&format!("denoise/{chain}/{column}/bodies"));
            assert_eq!(poses.rows.len(), frames.len());
            assert_eq!(
                poses
                    .rows
                    .last()
                    .unwrap()
                    .instances
                    .get("Points3D:positions"),
                Some(&(5 * 7)),
                "{column}: the prompt's 5 states, 7 bodies each"
            );
        }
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

/// Runs the repository's launch file `name` recording to `dir/NAME.rrd`:
/// its report and the recording.
fn record_launch_file(dir: &Path, name: &str) -> (Value, Recording) {
    let rrd = dir.join(format!("{name}.rrd"));
    let file = repo_root().join("launch").join(format!("{name}.toml"));
    let report = launch(&file, &["--viewer-save", rrd.to_str().unwrap()]);
    (report, Recording::read(&rrd).unwrap())
}

/// The steps a tab is looked at on: its first, middle and last.
fn first_middle_last(first: i64, last: i64) -> [i64; 3] {
    [first, first + (last - first) / 2, last]
}

/// What a person sees when the viewer opens `recording` on its default
/// layout, checked from the recording alone: the time panel's timeline is
/// `step`; every view has entities under its origin with data on `step`
/// (or, for a note, static text), shown at the step the viewer opens on
/// (the last); the Rollouts tab has a view per environment, following
/// the robot where it travels, and the robot is within its ring at the
/// first, middle and last step; a run with denoise frames has a pose view
/// per task whose eye is the layout's and every pose of every step inside
/// the box that eye frames; every hop the run reports has its series and
/// its histogram, with as many samples as the report counts.
fn check_layout(name: &str, recording: &Recording, report: &Value, denoising: bool) {
    use pd_viewer::record::{PoseLayout, follow_path};
    let summary = || recording.summary();
    assert_eq!(
        recording.blueprint_timeline().as_deref(),
        Some(pd_viewer::blueprint::TIMELINE),
        "{name}: the time panel opens on step"
    );
    let (first, last) = recording.range("step").unwrap();
    let views = recording.blueprint_views();
    assert!(!views.is_empty(), "{name}: no views in the blueprint");
    for view in &views {
        let origin = view.origin.trim_start_matches('/');
        let under: Vec<(&str, &pd_viewer::recording::Entity)> = recording
            .entities
            .iter()
            .filter(|(p, _)| *p == origin || p.starts_with(&format!("{origin}/")))
            .map(|(p, e)| (p.as_str(), e))
            .collect();
        assert!(
            !under.is_empty(),
            "{name}: view '{}' ({}) shows nothing: no entity under {origin}\n{}",
            view.name,
            view.class,
            summary()
        );
        if view.class == "TextDocument" {
            assert!(
                under.iter().any(|(_, e)| e
                    .static_row
                    .as_ref()
                    .is_some_and(|r| r.strings.values().any(|t| !t[0].is_empty()))),
                "{name}: note '{}' has no text",
                view.name
            );
            continue;
        }
        assert!(
            under
                .iter()
                .any(|(_, e)| e.rows_on("step").iter().any(|(t, _)| *t <= last)),
            "{name}: view '{}' has no data on step under {origin}",
            view.name
        );
    }
    let named = |prefix: &str| -> Vec<&pd_viewer::recording::BlueprintView> {
        views
            .iter()
            .filter(|v| v.name.starts_with(prefix))
            .collect()
    };

    // Rollouts: each environment's view, following a travelling robot.
    let results = report["report"]["results"].as_array().unwrap();
    let envs: Vec<(u64, u64, u64)> = results
        .iter()
        .map(|r| {
            (
                r["env"].as_u64().unwrap(),
                r["task"].as_u64().unwrap(),
                r["length"].as_u64().unwrap(),
            )
        })
        .collect();
    for &(env, task, length) in &envs {
        let label = pd_viewer::blueprint::env_label(env as usize, task as usize);
        let view = named(&label)
            .into_iter()
            .find(|v| v.class == "3D")
            .unwrap_or_else(|| panic!("{name}: no 3D view '{label}'"));
        assert_eq!(view.origin, format!("/rollout/env{env:02}"));
        let bodies = recording
            .entity(&format!("rollout/env{env:02}/episode000/bodies"))
            .unwrap();
        let Some(tracking) = &view.tracking else {
            // A robot that stays where it is (reach): the view frames the scene.
            continue;
        };
        assert_eq!(tracking, &format!("/{}", follow_path(env as u32)));
        let ring = recording.entity(tracking.trim_start_matches('/')).unwrap();
        assert_eq!(ring.rows_on("step").len() as u64, length, "a ring a step");
        for step in first_middle_last(1, length as i64) {
            let points = &bodies.latest_at("step", step).unwrap().positions["Points3D:positions"];
            let row = ring.latest_at("step", step).unwrap();
            let strip = &row.instances["LineStrips3D:strips"];
            assert_eq!(*strip, 1, "one ring");
            let torso = points[0];
            for p in points {
                let d = ((p[0] - torso[0]).powi(2) + (p[1] - torso[1]).powi(2)).sqrt();
                assert!(
                    d < 1.2,
                    "{name}: env {env} at step {step}: a body {d:.2} m from the torso the view follows"
                );
            }
        }
    }

    // Denoising: a pose view per task, every pose in the box its eye frames.
    let tasks = pd_viewer::record::distinct_tasks(
        &envs.iter().map(|&(_, t, _)| t as usize).collect::<Vec<_>>(),
    );
    let pose_views: Vec<_> = views
        .iter()
        .filter(|v| v.class == "3D" && v.origin.starts_with("/denoise/"))
        .collect();
    if !denoising {
        assert!(pose_views.is_empty(), "{name}: pose views without a chain");
        assert!(
            views.iter().any(|v| v.origin == "/notes/denoising"),
            "{name}: the Denoising tab says there is no chain"
        );
    } else {
        assert_eq!(
            pose_views.len(),
            tasks.len(),
            "{name}: a pose view per task"
        );
        let layout = PoseLayout::for_suite(name_suite(name));
        let [lo, hi] = layout.frame();
        for view in pose_views {
            assert_eq!(
                view.eye,
                Some(layout.eye()),
                "{}: the layout's eye",
                view.name
            );
            let origin = view.origin.trim_start_matches('/');
            for column in ["xk", "x0"] {
                let bodies = recording
                    .entity(&format!("{origin}/prompt0/{column}/bodies"))
                    .unwrap_or_else(|| panic!("{name}: no {origin}/prompt0/{column}/bodies"));
                assert_eq!(bodies.rows_on("step").len(), 101, "a pose a step");
                for step in first_middle_last(first, 0) {
                    let points =
                        &bodies.latest_at("step", step).unwrap().positions["Points3D:positions"];
                    assert!(!points.is_empty());
                    for p in points {
                        assert!(
                            (0..3).all(|i| p[i] >= lo[i] && p[i] <= hi[i]),
                            "{name}: {origin} {column} at step {step}: {p:?} outside the framed box {lo:?} … {hi:?}"
                        );
                    }
                }
            }
        }
    }

    // Latency: every hop the run reports, its series and its histogram.
    let hops = report["latency"]["hops"].as_array().unwrap();
    assert_eq!(
        hops.len(),
        pd_protocol::Hop::ALL.len(),
        "{name}: every hop measured"
    );
    for hop in pd_protocol::Hop::ALL {
        let reported = hops
            .iter()
            .find(|h| h["hop"] == hop.name())
            .unwrap_or_else(|| panic!("{name}: the report has no {}", hop.name()));
        let slug = pd_viewer::record::hop_slug(hop);
        let series = recording
            .entity(&format!("latency/{slug}"))
            .unwrap_or_else(|| panic!("{name}: no latency/{slug}"));
        assert_eq!(
            series.rows_on("step").len() as u64,
            reported["count"].as_u64().unwrap(),
            "{name}: every {} sample the run reports is recorded",
            hop.name()
        );
        assert!(
            recording
                .entity(&format!("latency_histogram/{slug}"))
                .and_then(|h| h.latest_at("step", last))
                .is_some(),
            "{name}: the {} histogram at the last step",
            hop.name()
        );
    }
}

fn name_suite(name: &str) -> pd_sim::Suite {
    match name {
        "demo" => pd_sim::Suite::CheetahVel,
        other => other.parse().unwrap(),
    }
}

#[test]
fn the_demo_and_the_suite_launch_files_open_with_data_in_every_tab() {
    let dir = tempdir("viewer-layout");
    for (name, denoising) in [("demo", true), ("ant-dir", false), ("reach", true)] {
        let (report, recording) = record_launch_file(&dir, name);
        check_layout(name, &recording, &report, denoising);
    }
    std::fs::remove_dir_all(&dir).ok();
}
