#!/usr/bin/env bash
# The main job of the README: sets everything up and runs the multi-process
# demo (launch/demo.toml): pd-env, pd-policy and pd-prompt over iceoryx2
# shared memory, then the same plan in one process, returns compared.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"

scripts/setup.sh
# pd launch starts the services from beside the pd binary: build them all.
cargo build --release --quiet --workspace --bins
target/release/pd launch launch/demo.toml "$@"
