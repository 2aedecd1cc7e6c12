#!/usr/bin/env bash
# The test command of the README: sets everything up (MuJoCo, models, the
# Gymnasium venv of the conformance tests), runs every test, then the
# README's demo command, so CI exercises exactly what a new user runs.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"

scripts/setup.sh --venv
# Formatting first: it takes a second and needs no build.
cargo fmt --all -- --check
# The integration tests run the real binaries: build them first. Everything
# is built once, in the release profile the demo uses too, so the
# dependencies (candle, iceoryx2, MuJoCo's bindings) compile a single time.
cargo build --release --workspace --bins
# In the release profile, so clippy reuses the build scripts and proc macros just built.
cargo clippy --release --workspace --all-targets -- -D warnings
# --no-fail-fast: one run reports every failing test binary, not the first.
cargo test --release --workspace --no-fail-fast
scripts/demo.sh
