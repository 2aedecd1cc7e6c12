#!/usr/bin/env bash
# ‖g_DT‖ of the guided update under the cosine and the linear noise schedule,
# on training tasks only: for each suite and schedule, a fresh diffuser gets
# PRE steps of L_DM, then GUIDED steps of projected guidance; prints the
# median and largest ‖g_DT‖ and ‖g_DM‖, their mean cosine and the share of
# projected steps. Needs the suites' expert data (pd collect) in datasets/.
#
#   scripts/guidance-gradients.sh [PRE] [GUIDED] [SUITE...]   (5000 100 ant-dir cheetah-vel)
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
pre=${1:-5000}
guided=${2:-100}
shift $(( $# > 2 ? 2 : $# ))
suites=("$@")
[ ${#suites[@]} -gt 0 ] || suites=(ant-dir cheetah-vel)
pd=target/release/pd
out=runs/guidance-gradients
mkdir -p "$out"
export RAYON_NUM_THREADS=1 CANDLE_NUM_THREADS=1
for suite in "${suites[@]}"; do
  for schedule in cosine linear; do
    run="$out/$suite-$schedule-$pre-$guided"
    "$pd" train diffuser --suite "$suite" --plm "data/checkpoints/$suite/prompt-dt" --data datasets \
      --steps "$pre" --schedule "$schedule" --out "$run-pre" > "$run-pre.log"
    "$pd" train diffuser --suite "$suite" --plm "data/checkpoints/$suite/prompt-dt" --data datasets \
      --from "$run-pre" --guidance projected --steps "$guided" --out "$run-guided" > "$run-guided.log"
    python3 - "$suite" "$schedule" "$run-guided.log" <<'PY'
import re, statistics as st, sys
suite, schedule, log = sys.argv[1:]
rows = [l for l in open(log) if l.startswith("step ")]
num = lambda pat: [float(re.search(pat, l).group(1)) for l in rows]
dt, dm = num(r"\|g_DT\| ([\d.e+-]+)"), num(r"\|g_DM\| ([\d.e+-]+)")
cos, proj = num(r"cos ([+-][\d.]+)"), num(r"projected (\d+)%")
print(f"{suite:12} {schedule:7} |g_DT| median {st.median(dt):.3g} max {max(dt):.3g}, "
      f"|g_DM| median {st.median(dm):.3g}, cos mean {st.mean(cos):+.3f}, projected {st.mean(proj):.0f}% "
      f"({len(rows)} reports)")
PY
  done
done
