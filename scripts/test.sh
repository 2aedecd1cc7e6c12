#!/usr/bin/env bash
# The test command of the README: sets everything up (MuJoCo, models, the
# Gymnasium venv of the conformance tests), runs every test, then the
# README's demo command, so CI exercises exactly what a new user runs.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"

scripts/setup.sh --venv
# The integration tests run the real binaries: build them first.
cargo build --workspace --bins
cargo test --workspace
scripts/demo.sh
