//! What the integration tests share: where the repository and the built
//! binaries are.

// Each test binary uses its own subset of these helpers.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

pub fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// The Python of the set-up's venv (Gymnasium, safetensors).
pub fn venv_python() -> PathBuf {
    let python = repo_root().join(".cache/venv/bin/python");
    assert!(
        python.is_file(),
        "{} is missing: run scripts/setup.sh --venv (scripts/test.sh does)",
        python.display()
    );
    python
}

/// A binary of the same build as this test (target/<profile>/NAME).
pub fn binary(name: &str) -> PathBuf {
    let exe = std::env::current_exe().expect("test binary path");
    let path = exe
        .parent()
        .and_then(Path::parent)
        .expect("target/<profile>/deps/<test>")
        .join(name);
    assert!(
        path.is_file(),
        "{} is missing: build the binaries first with `cargo build --release --workspace --bins` before `cargo test --release` (scripts/test.sh does both)",
        path.display()
    );
    path
}

/// Runs `pd` with `args`.
pub fn pd(args: &[&str]) -> Output {
    Command::new(binary("pd"))
        .args(args)
        .output()
        .expect("running pd")
}

/// A fresh, empty temporary folder, unique to this call.
pub fn tempdir(tag: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!(
        "pd-test-{tag}-{}-{}",
        std::process::id(),
        rand::random::<u64>()
    ));
    std::fs::create_dir_all(&dir).expect("creating a temp dir");
    dir
}
