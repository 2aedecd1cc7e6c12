//! `scripts/action_stats.py` on the committed few-shot data: the lag-1
//! autocorrelations of the experts' actions within episodes are the ones the
//! docs/prompt-dt.md gives (the SAC experts' between 0.1 and 0.5, reach's scripted
//! expert's near 1); a suite without data is named with the command that
//! makes it.

mod common;

use std::process::Command;

use common::{repo_root, venv_python};

fn action_stats(root: &str, suite: &str) -> std::process::Output {
    Command::new(venv_python())
        .args(["scripts/action_stats.py", root, suite])
        .current_dir(repo_root())
        .output()
        .expect("running scripts/action_stats.py")
}

/// The lag-1 autocorrelation the script prints for `suite`.
fn autocorrelation(suite: &str) -> f64 {
    let out = action_stats("data/fewshot", suite);
    let text = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success(),
        "{text}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    text.trim()
        .rsplit(' ')
        .next()
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no autocorrelation in {text:?}"))
}

#[test]
fn expert_action_autocorrelations_are_the_readme_ones() {
    for (suite, range) in [
        ("cheetah-dir", 0.15..0.25),
        ("cheetah-vel", 0.3..0.45),
        ("ant-dir", 0.4..0.5),
        ("reach", 0.99..1.0),
    ] {
        let lag1 = autocorrelation(suite);
        assert!(
            range.contains(&lag1),
            "{suite}: {lag1}, expected within {range:?}"
        );
    }
}

#[test]
fn a_suite_without_data_is_named_with_the_command_that_makes_it() {
    let empty = common::tempdir("action-stats");
    let root = empty.to_str().unwrap();
    let out = action_stats(root, "ant-dir");
    let message = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success()
            && message.contains(&format!("no expert files under {root}/ant-dir"))
            && message.contains(&format!(
                "pd collect --suite ant-dir --quality expert --out {root}"
            )),
        "{message}"
    );
    std::fs::remove_dir_all(&empty).ok();
}
