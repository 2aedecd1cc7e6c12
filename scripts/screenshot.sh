#!/usr/bin/env bash
# Renders a recording in the web viewer of the pinned rerun-sdk (0.36.3) in
# headless Chromium and saves a screenshot: what the README shows.
#   scripts/screenshot.sh [FILE.rrd] [OUT.png]   (defaults: recordings/demo.rrd, viewer/screenshot.png)
# Needs Debian's chromium (apt-get install chromium) and npm; installs
# rerun-sdk into .cache/rerun-venv and playwright-core into .cache/screenshot.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
rrd="${1:-recordings/demo.rrd}"
out="${2:-viewer/screenshot.png}"
[ -f "$rrd" ] || { echo "error: no recording at $rrd: make it with scripts/demo.sh" >&2; exit 1; }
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
url="http://127.0.0.1:${web_port}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A${grpc_port}%2Fproxy"
NODE_PATH=.cache/screenshot/node_modules node scripts/screenshot.mjs "$url" "$out" "${3:-}"
echo "wrote $out"
