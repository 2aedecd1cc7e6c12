#!/usr/bin/env bash
# The main job of the README: sets everything up and runs the demo.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"

scripts/setup.sh
cargo run --release --quiet -p pd -- demo "$@"
