//! `pd env replay` against Gymnasium's HalfCheetah-v5 and Ant-v5 on the same
//! XML, the same state and the same actions: qpos and qvel after every step
//! within 1e-6, and every reward term against the same term computed from
//! Gymnasium's state. Needs the venv of `scripts/setup.sh --venv`.

mod common;

use std::io::Write;
use std::process::{Command, Stdio};

use common::{binary, repo_root, tempdir, venv_python};

use pd_sim::{Env, Suite, TaskParams};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::{Value, json};

const TOLERANCE: f64 = 1e-6;
const STEPS: usize = 120;

fn json_lines(bytes: &[u8]) -> Vec<Value> {
    String::from_utf8_lossy(bytes)
        .lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| serde_json::from_str(l).expect("one JSON object per line"))
        .collect()
}

fn floats(value: &Value) -> Vec<f64> {
    value
        .as_array()
        .expect("a JSON array")
        .iter()
        .map(|v| v.as_f64().expect("a number"))
        .collect()
}

fn assert_close(what: &str, step: usize, ours: &[f64], theirs: &[f64]) {
    assert_eq!(
        ours.len(),
        theirs.len(),
        "{what} at step {step}: lengths differ"
    );
    for (i, (a, b)) in ours.iter().zip(theirs).enumerate() {
        assert!(
            (a - b).abs() <= TOLERANCE,
            "{what}[{i}] at step {step}: ours {a}, gymnasium {b} (|diff| {:e} > {TOLERANCE:e})",
            (a - b).abs()
        );
    }
}

struct Case {
    suite: Suite,
    task: usize,
    env_id: &'static str,
    xml: &'static str,
    seed: u64,
    /// Scale of the random actions: the ant flips within a few dozen steps
    /// under full-range random actions, which would end the comparison early.
    action_scale: f64,
}

/// Runs both sides and returns (ours, gymnasium's) step lines.
fn run_both(case: &Case) -> (Vec<Value>, Vec<Value>) {
    let info = case.suite.info();
    let mut env = Env::new(case.suite, case.task).expect("environment");
    env.reset(case.seed);
    let state = env.state();
    let mut rng = ChaCha8Rng::seed_from_u64(case.seed);
    let actions: Vec<Vec<f64>> = (0..STEPS)
        .map(|_| {
            (0..info.act_dim)
                .map(|_| case.action_scale * rng.random_range(-1.0..1.0))
                .collect()
        })
        .collect();

    let dir = tempdir("conformance");
    let state_file = dir.join("state.json");
    let actions_file = dir.join("actions.json");
    std::fs::write(&state_file, serde_json::to_string(&state).unwrap()).unwrap();
    std::fs::write(&actions_file, serde_json::to_string(&actions).unwrap()).unwrap();
    let ours = Command::new(binary("pd"))
        .args([
            "env",
            "replay",
            "--suite",
            info.name,
            "--task",
            &case.task.to_string(),
        ])
        .arg("--state")
        .arg(&state_file)
        .arg("--actions")
        .arg(&actions_file)
        .output()
        .expect("running pd env replay");
    assert!(
        ours.status.success(),
        "pd env replay failed: {}",
        String::from_utf8_lossy(&ours.stderr)
    );

    let theta = match env.spec().params {
        TaskParams::Angle { theta } => theta,
        _ => 0.0,
    };
    let request = json!({
        "env_id": case.env_id,
        "xml_file": repo_root().join(".cache/assets/gymnasium").join(case.xml),
        "qpos": state.qpos,
        "qvel": state.qvel,
        "actions": actions,
        "theta": theta,
    });
    let mut child = Command::new(venv_python())
        .arg(repo_root().join("tests/gym_reference.py"))
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("running the gymnasium reference");
    child
        .stdin
        .take()
        .unwrap()
        .write_all(request.to_string().as_bytes())
        .unwrap();
    let theirs = child.wait_with_output().unwrap();
    assert!(
        theirs.status.success(),
        "gymnasium reference failed: {}",
        String::from_utf8_lossy(&theirs.stderr)
    );
    std::fs::remove_dir_all(&dir).ok();
    (json_lines(&ours.stdout), json_lines(&theirs.stdout))
}

fn number(v: &Value, key: &str) -> f64 {
    v[key]
        .as_f64()
        .unwrap_or_else(|| panic!("field {key} in {v}"))
}

#[test]
fn half_cheetah_matches_gymnasium() {
    for (suite, task, seed) in [(Suite::CheetahVel, 7, 1), (Suite::CheetahDir, 1, 2)] {
        let case = Case {
            suite,
            task,
            env_id: "HalfCheetah-v5",
            xml: "half_cheetah.xml",
            seed,
            action_scale: 1.0,
        };
        let (ours, theirs) = run_both(&case);
        assert_eq!(ours.len(), STEPS, "the cheetah never terminates");
        assert_eq!(ours.len(), theirs.len());
        for (step, (o, g)) in ours.iter().zip(&theirs).enumerate() {
            assert_close("qpos", step, &floats(&o["qpos"]), &floats(&g["qpos"]));
            assert_close("qvel", step, &floats(&o["qvel"]), &floats(&g["qvel"]));
            let obs = floats(&o["obs"]);
            assert_close(
                "obs[..17] vs gymnasium's observation",
                step,
                &obs[..17],
                &floats(&g["obs"]),
            );
            assert_close(
                "obs[17..] vs gymnasium's torso xpos",
                step,
                &obs[17..],
                &floats(&g["torso_xpos"]),
            );
            let terms = &o["terms"];
            assert_close(
                "forward_vel vs info.x_velocity",
                step,
                &[number(terms, "forward_vel")],
                &[number(&g["info"], "x_velocity")],
            );
            // Gymnasium weighs Σa² by 0.1, the cheetah tasks by 0.05: compare
            // the sum of squares itself.
            assert_close(
                "ctrl_cost / 0.05 vs -info.reward_ctrl / 0.1",
                step,
                &[number(terms, "ctrl_cost") / 0.05],
                &[-number(&g["info"], "reward_ctrl") / 0.1],
            );
        }
    }
}

#[test]
fn ant_matches_gymnasium() {
    // Small actions keep the ant up for the whole sequence; full-range ones
    // flip it, so the termination step is compared too.
    for (suite, task, seed, action_scale, min_steps) in [
        (Suite::AntDir, 6, 3, 0.3, STEPS),
        (Suite::AntDirOod, 41, 4, 0.3, STEPS),
        (Suite::AntDir, 23, 5, 1.0, 5),
    ] {
        let case = Case {
            suite,
            task,
            env_id: "Ant-v5",
            xml: "ant.xml",
            seed,
            action_scale,
        };
        let (ours, theirs) = run_both(&case);
        assert!(
            ours.len() >= min_steps,
            "only {} steps compared",
            ours.len()
        );
        if action_scale == 1.0 {
            assert_eq!(
                ours.last().unwrap()["terminated"],
                true,
                "full-range random actions flip the ant within {STEPS} steps"
            );
        }
        assert_eq!(
            ours.len(),
            theirs.len(),
            "both sides end the episode at the same step"
        );
        for (step, (o, g)) in ours.iter().zip(&theirs).enumerate() {
            assert_close("qpos", step, &floats(&o["qpos"]), &floats(&g["qpos"]));
            assert_close("qvel", step, &floats(&o["qvel"]), &floats(&g["qvel"]));
            assert_close(
                "obs vs gymnasium's observation",
                step,
                &floats(&o["obs"]),
                &floats(&g["obs"]),
            );
            let terms = &o["terms"];
            assert_close(
                "forward_reward",
                step,
                &[number(terms, "forward_reward")],
                &[number(g, "forward_reward")],
            );
            assert_close(
                "ctrl_cost vs -info.reward_ctrl",
                step,
                &[number(terms, "ctrl_cost")],
                &[-number(&g["info"], "reward_ctrl")],
            );
            assert_close(
                "contact_cost vs -info.reward_contact",
                step,
                &[number(terms, "contact_cost")],
                &[-number(&g["info"], "reward_contact")],
            );
            assert_close(
                "contact_cost vs cfrc_ext",
                step,
                &[number(terms, "contact_cost")],
                &[number(g, "contact_cost")],
            );
            assert_close(
                "healthy_reward vs info.reward_survive",
                step,
                &[number(terms, "healthy_reward")],
                &[number(&g["info"], "reward_survive")],
            );
            assert_eq!(
                o["terminated"], g["terminated"],
                "terminated at step {step}"
            );
        }
    }
}
