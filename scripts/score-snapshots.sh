#!/usr/bin/env bash
# Scores the snapshots of a long Prompt-DT run (`pd train dt --snapshot-every`)
# the way docs/prompt-dt.md's tables do, and prints one row per snapshot.
#   scripts/score-snapshots.sh SUITE [RUN_DIR]
# RUN_DIR defaults to data/training/SUITE-prompt-dt. For each step-NNNNNN
# there without its reports in results/ab/, runs
#   pd eval --method prompt-dt-expert and prompt-dt-random (10 episodes, seeds 0,1,2)
#   pd probe
# into results/ab/SUITE-long-step-NNNNNN-{prompt-dt-expert,prompt-dt-random,probe}.json
# (each written to a temporary name, then renamed), then prints every
# snapshot's row: the loss of its last report, the returns with expert and
# random prompts (normalised in brackets), how much other tasks' prompts
# raise the action loss over the task's own, and the same for a zeroed
# return-to-go. A run of MT-ORL (`pd train dt --method mt-orl`, e.g.
# RUN_DIR data/training/SUITE-mt-orl) is scored by `pd eval --method mt-orl`
# alone, into results/ab/SUITE-long-mt-orl-step-NNNNNN.json, and its rows
# are its loss and return. Set PD to the pd binary to use (default
# target/release/pd).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
suite="${1:?usage: scripts/score-snapshots.sh SUITE [RUN_DIR]}"
run="${2:-data/training/$suite-prompt-dt}"
pd="${PD:-target/release/pd}"
[ -x "$pd" ] || { echo "error: no $pd: build first (cargo build --release --workspace --bins)" >&2; exit 1; }
[ -d "$run" ] || { echo "error: no run folder $run: start it with pd train dt --snapshot-every N --out $run" >&2; exit 1; }
shopt -s nullglob
snapshots=("$run"/step-*/)
[ ${#snapshots[@]} -gt 0 ] || { echo "error: $run has no step-NNNNNN snapshot yet" >&2; exit 1; }
mkdir -p results/ab
prompted() {
    python3 -c "import json, sys; sys.exit(0 if json.load(open(sys.argv[1]))['training']['prompted'] else 1)" "$1/config.json"
}
if ! prompted "${snapshots[0]%/}"; then
    echo "| step | loss (last report) | MT-ORL |"
    echo "|---|---|---|"
    for dir in "${snapshots[@]}"; do
        dir="${dir%/}"
        step="${dir##*/step-}"
        out="results/ab/$suite-long-mt-orl-step-$step.json"
        if [ ! -f "$out" ]; then
            RAYON_NUM_THREADS=1 CANDLE_NUM_THREADS=1 "$pd" eval --suite "$suite" --checkpoint "$dir" \
                --method mt-orl --episodes 10 --seeds 0,1,2 --json > "$out.tmp"
            mv "$out.tmp" "$out"
        fi
        python3 - "$out" "$dir/config.json" "$step" <<'PY'
import json, sys
r, c, step = json.load(open(sys.argv[1])), json.load(open(sys.argv[2])), sys.argv[3]
loss = f"{c['final_loss']:.4f}" if c.get("final_loss") else "-"
print(f"| {int(step)} | {loss} | {r['mean']:.1f} ± {r['std']:.1f} ({r['normalised']:.1f}) |")
PY
    done
    exit 0
fi
for dir in "${snapshots[@]}"; do
    dir="${dir%/}"
    step="${dir##*/step-}"
    base="results/ab/$suite-long-step-$step"
    for method in prompt-dt-expert prompt-dt-random; do
        if [ ! -f "$base-$method.json" ]; then
            RAYON_NUM_THREADS=1 CANDLE_NUM_THREADS=1 "$pd" eval --suite "$suite" --checkpoint "$dir" \
                --method "$method" --episodes 10 --seeds 0,1,2 --json > "$base-$method.json.tmp"
            mv "$base-$method.json.tmp" "$base-$method.json"
        fi
    done
    if [ ! -f "$base-probe.json" ]; then
        RAYON_NUM_THREADS=1 CANDLE_NUM_THREADS=1 "$pd" probe --suite "$suite" --checkpoint "$dir" --json > "$base-probe.json.tmp"
        mv "$base-probe.json.tmp" "$base-probe.json"
    fi
done
python3 - "$suite" "$run" <<'EOF'
import glob, json, os, sys
suite, run = sys.argv[1], sys.argv[2]
print("| step | loss (last report) | expert prompts | random prompts | other prompts | returns-to-go zeroed |")
print("|---|---|---|---|---|---|")
for probe in sorted(glob.glob(f"results/ab/{suite}-long-step-*-probe.json")):
    base = probe[: -len("-probe.json")]
    step = base.rsplit("-", 1)[1]
    expert = json.load(open(base + "-prompt-dt-expert.json"))
    random = json.load(open(base + "-prompt-dt-random.json"))
    loss = json.load(open(probe))["loss"]
    zeroed = json.load(open(probe))["rtg_zeroed"]
    n = len(loss)
    own = sum(loss[i][i] for i in range(n)) / n
    other = sum(loss[i][j] for i in range(n) for j in range(n) if i != j) / (n * n - n)
    config = os.path.join(run, f"step-{step}", "config.json")
    final = json.load(open(config)).get("final_loss") if os.path.exists(config) else None
    # Snapshots written before they kept the last report's loss say 0.
    final = f"{final:.4f}" if final else "-"
    cell = lambda r: f"{r['mean']:.1f} ± {r['std']:.1f} ({r['normalised']:.1f})"
    print(f"| {int(step)} | {final} | {cell(expert)} | {cell(random)} | "
          f"{100 * (other / own - 1):+.1f} % | {100 * (sum(zeroed) / n / own - 1):+.1f} % |")
EOF
