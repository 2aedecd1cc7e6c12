//! `scripts/action_stats.py` on the committed few-shot data: the MPPI
//! cheetah experts' actions are nearly uncorrelated from one step to the
//! next while reach's scripted expert's are smooth, the figures the README
//! gives; a suite without data is named with the command that makes it.

mod common;

use std::process::Command;

use common::{repo_root, venv_python};

fn action_stats(root: &str, suite: &str) -> std::process::Output {
    Command::new(venv_python()).args(["scripts/action_stats.py", root, suite]).current_dir(repo_root()).output().expect("running scripts/action_stats.py")
}

/// The lag-1 autocorrelation the script prints for `suite`.
fn autocorrelation(suite: &str) -> f64 {
    let out = action_stats("data/fewshot", suite);
    let text = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(out.status.success(), "{text}{}", String::from_utf8_lossy(&out.stderr));
    text.trim().rsplit(' ').next().and_then(|v| v.parse().ok()).unwrap_or_else(|| panic!("no autocorrelation in {text:?}"))
}

#[test]
fn cheetah_expert_actions_are_nearly_white_and_reach_ones_are_smooth() {
    let (dir, vel, reach) = (autocorrelation("cheetah-dir"), autocorrelation("cheetah-vel"), autocorrelation("reach"));
    assert!((0.0..0.1).contains(&dir), "cheetah-dir {dir}");
    assert!((0.1..0.4).contains(&vel), "cheetah-vel {vel}");
    assert!(reach > 0.99, "reach {reach}");
}

#[test]
fn a_suite_without_data_is_named_with_the_command_that_makes_it() {
    let out = action_stats("data/fewshot", "ant-dir");
    let message = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && message.contains("no expert files under data/fewshot/ant-dir") && message.contains("pd collect --suite ant-dir --quality expert --out data/fewshot"), "{message}");
}
