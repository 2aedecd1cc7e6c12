//! scripts/setup.sh stops with a clear message (what is missing, the command
//! that fixes it) when python3 is absent or a download fails. The script is
//! run from a copy in a scratch repository root, so the real cache is untouched.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use common::{repo_root, tempdir};

/// A scratch root holding only scripts/setup.sh.
fn scratch_root() -> PathBuf {
    let root = tempdir("setup");
    std::fs::create_dir_all(root.join("scripts")).unwrap();
    std::fs::copy(
        repo_root().join("scripts/setup.sh"),
        root.join("scripts/setup.sh"),
    )
    .unwrap();
    root
}

fn run_setup(root: &Path, path: &str, envs: &[(&str, &str)]) -> Output {
    Command::new("/bin/bash")
        .arg(root.join("scripts/setup.sh"))
        .env_clear()
        .env("PATH", path)
        .env("HOME", root)
        .envs(envs.iter().copied())
        .output()
        .expect("running setup.sh")
}

#[test]
fn missing_python_is_named_with_the_fix() {
    let root = scratch_root();
    // A PATH with the one tool the script needs before it looks for python3, and no python.
    let bin = root.join("bin");
    std::fs::create_dir_all(&bin).unwrap();
    std::os::unix::fs::symlink("/usr/bin/dirname", bin.join("dirname")).unwrap();
    let out = run_setup(&root, bin.to_str().unwrap(), &[]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(
        err.contains("python3 is not installed")
            && err.contains("apt-get install")
            && err.contains("scripts/setup.sh"),
        "{err}"
    );
    assert!(
        !root.join(".cache/mujoco").exists(),
        "nothing half-made is left behind"
    );
    std::fs::remove_dir_all(&root).ok();
}

#[test]
fn failed_download_is_named_with_the_fix() {
    let root = scratch_root();
    let path = std::env::var("PATH").unwrap_or_default();
    // A package index on a closed loopback port: pip fails at once.
    let out = run_setup(
        &root,
        &path,
        &[
            ("PIP_INDEX_URL", "http://127.0.0.1:9/simple"),
            ("PIP_RETRIES", "0"),
            ("PIP_TIMEOUT", "2"),
            ("PIP_NO_CACHE_DIR", "1"),
            ("PIP_CONFIG_FILE", "/dev/null"),
        ],
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(
        err.contains("could not download mujoco==3.17.0")
            && err.contains("run scripts/setup.sh again"),
        "{err}"
    );
    assert!(
        !root.join(".cache/mujoco").exists(),
        "nothing half-made is left behind"
    );
    std::fs::remove_dir_all(&root).ok();
}

#[test]
fn second_run_is_a_no_op() {
    let root = repo_root();
    let lib = root.join(".cache/mujoco/lib/libmujoco.so");
    assert!(
        lib.exists(),
        "run scripts/setup.sh first (scripts/test.sh does)"
    );
    let before = std::fs::symlink_metadata(&lib).unwrap().modified().unwrap();
    let out = Command::new("/bin/bash")
        .arg(root.join("scripts/setup.sh"))
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        out.stdout.is_empty() && out.stderr.is_empty(),
        "a second run prints nothing: {}",
        String::from_utf8_lossy(&out.stdout)
    );
    assert_eq!(
        std::fs::symlink_metadata(&lib).unwrap().modified().unwrap(),
        before,
        "and changes nothing"
    );
}
