#!/usr/bin/env bash
# Renders a recording in the web viewer of the pinned rerun-sdk (0.36.3):
# `rerun --serve-web` on 127.0.0.1, headless Chromium through Playwright,
# one PNG per tab of the default layout once the viewer has loaded, as it
# opens the recording (the README's and docs/viewer.md's screenshots).
#   scripts/screenshot.sh [FILE.rrd] [PREFIX] [frames]
# writes PREFIX-rollouts.png, PREFIX-denoising.png, PREFIX-latency.png
# (defaults: recordings/demo.rrd, viewer/screenshot); with `frames`, also
# PREFIX-<tab>-first.png and -middle.png at the tab's first and middle step.
#   scripts/screenshot.sh --all
# remakes every committed screenshot: the demo's (with frames), ant-dir's
# and reach's, from recordings/{demo,ant-dir,reach}.rrd (run their launch
# files first: scripts/demo.sh, pd launch launch/ant-dir.toml, launch/reach.toml).
# Needs Debian's chromium (apt-get install chromium) and npm; installs
# rerun-sdk into .cache/rerun-venv and playwright-core into .cache/screenshot.
# Not part of CI (Chromium and a software rasterizer: ~1 min a recording).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
if [ "${1:-}" = "--all" ]; then
    "$0" recordings/demo.rrd viewer/screenshot frames
    "$0" recordings/ant-dir.rrd viewer/screenshot-ant-dir
    "$0" recordings/reach.rrd viewer/screenshot-reach
    exit 0
fi
rrd="${1:-recordings/demo.rrd}"
prefix="${2:-viewer/screenshot}"
[ -f "$rrd" ] || { echo "error: no recording at $rrd: make it with scripts/demo.sh (or pd launch launch/<suite>.toml)" >&2; exit 1; }
[ -x target/release/pd-viewer ] || { echo "error: no target/release/pd-viewer: build first (scripts/demo.sh does)" >&2; exit 1; }
command -v chromium >/dev/null || { echo "error: chromium is missing: apt-get install chromium" >&2; exit 1; }
command -v npm >/dev/null || { echo "error: npm is missing: apt-get install npm" >&2; exit 1; }
venv=.cache/rerun-venv
if ! "$venv/bin/rerun" --version 2>/dev/null | grep -q "0.36.3"; then
    python3 -m venv "$venv"
    "$venv/bin/pip" install --quiet rerun-sdk==0.36.3
fi
if [ ! -d .cache/screenshot/node_modules/playwright-core ]; then
    npm install --silent --prefix .cache/screenshot playwright-core@1
fi
grpc_port=19876
web_port=19090
# In a process group of its own: the `rerun` entry point starts the viewer
# binary as a child, and both must go at the end.
setsid "$venv/bin/rerun" --serve-web --bind 127.0.0.1 --port "$grpc_port" --web-viewer-port "$web_port" "$rrd" >/dev/null 2>&1 &
server=$!
trap 'kill -- "-$server" 2>/dev/null || true' EXIT
range="$(target/release/pd-viewer inspect "$rrd" --range step)"
logged="$(target/release/pd-viewer inspect "$rrd" --range log_time)"
url="http://127.0.0.1:${web_port}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A${grpc_port}%2Fproxy"
NODE_PATH=.cache/screenshot/node_modules node scripts/screenshot.mjs "$url" "$prefix" "$range" "$logged" "${3:-}"
