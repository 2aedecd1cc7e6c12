#!/usr/bin/env bash
# Prompt Diffuser on cheetah-vel, end to end from the committed Prompt-DT:
# pre-train the diffuser on the training tasks' prompts, tune it on each
# test task's few-shot data with projected guidance and with the diffusion
# loss alone (dm), and evaluate both beside Prompt-DT with expert prompts
# (10 episodes per task, seeds 0, 1, 2). With --guided-steps N the
# pre-training goes on for N steps with projected guidance (pd train
# diffuser --from) and the tuning starts from there (names with
# "guided<N>-"). Writes the checkpoints under runs/cheetah-vel/ and the
# evaluation reports as JSON under results/cheetah-vel/ (names ending in
# -paper at paper scale). Needs the training tasks' expert data:
#   pd collect --suite cheetah-vel --tasks train --quality expert
# Usage: scripts/diffuser-cheetah-vel.sh [--scale cpu|paper|smoke]
#   [--lambda L] [--guided-steps N] [--data DIR] [--tasks LIST]
#   [--episodes N] [--runs DIR] [--results DIR]
# (--data and --tasks: the pre-training data, default datasets and the
# training tasks; the tests run it at smoke scale on data/fewshot.) The
# committed tuned copies were made with the settings of --scale paper
# --lambda 5 --guided-steps 2000 (docs/prompt-diffuser.md: "The committed diffuser").
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
scale=cpu lambda=1 guided_steps=0 data=datasets tasks=train episodes=10
runs="runs/cheetah-vel" results="results/cheetah-vel"
while [ $# -gt 0 ]; do
  case "$1" in
    --scale) scale="$2"; shift 2 ;;
    --lambda) lambda="$2"; shift 2 ;;
    --guided-steps) guided_steps="$2"; shift 2 ;;
    --data) data="$2"; shift 2 ;;
    --tasks) tasks="$2"; shift 2 ;;
    --episodes) episodes="$2"; shift 2 ;;
    --runs) runs="$2"; shift 2 ;;
    --results) results="$2"; shift 2 ;;
    *) echo "unknown argument $1 (expected --scale, --lambda, --guided-steps, --data, --tasks, --episodes, --runs or --results)" >&2; exit 2 ;;
  esac
done
# Small products are fastest on one thread here (docs/design.md).
export RAYON_NUM_THREADS=1 CANDLE_NUM_THREADS=1
# $PD: a pd binary to use instead of building one (the tests set it).
pd="${PD:-}"
if [ -z "$pd" ]; then
  cargo build --release --quiet -p pd
  pd=target/release/pd
fi
plm=data/checkpoints/cheetah-vel/prompt-dt
mkdir -p "$runs" "$results"
[ -f "$runs/diffuser/config.json" ] || $pd train diffuser --suite cheetah-vel --plm $plm --scale "$scale" --data "$data" --tasks "$tasks" --out "$runs/diffuser"
# tag: what the tuning starts from ("" the L_DM pre-training); suffix: the scale.
start=diffuser tag="" suffix=""
if [ "$guided_steps" -gt 0 ]; then
  tag="guided$guided_steps-"
  start="diffuser-${tag}lambda$lambda"
  [ -f "$runs/$start/config.json" ] || $pd train diffuser --suite cheetah-vel --plm $plm --from "$runs/diffuser" --guidance projected --lambda "$lambda" --steps "$guided_steps" --scale "$scale" --data "$data" --tasks "$tasks" --out "$runs/$start"
fi
if [ "$scale" = paper ]; then suffix=-paper; fi
evaluate() { # name, then pd eval's method arguments
  local name="$1"; shift
  $pd eval --suite cheetah-vel --checkpoint $plm --episodes "$episodes" --seeds 0,1,2 --json "$@" > "$results/$name.json.tmp"
  mv "$results/$name.json.tmp" "$results/$name.json"
  python3 -c 'import json,sys; r=json.load(open(sys.argv[1])); print("%34s: return %.1f ± %.1f, normalised %.1f" % (sys.argv[2], r["mean"], r["std"], r["normalised"]))' "$results/$name.json" "$name"
}
[ -f "$results/prompt-dt-expert.json" ] || evaluate prompt-dt-expert --method prompt-dt-expert
for guidance in projected dm; do
  tuned="$runs/tuned-$tag$guidance-lambda$lambda$suffix"
  for task in 2 7 15 23 26; do
    out="$tuned/$(printf 'task%03d' $task)"
    [ -f "$out/config.json" ] || $pd tune diffuser --suite cheetah-vel --plm $plm --diffuser "$runs/$start" --task $task --guidance $guidance --lambda "$lambda" --scale "$scale" --out "$out"
  done
  evaluate "prompt-diffuser-$tag$guidance-lambda$lambda$suffix" --method prompt-diffuser --diffuser "$tuned"
done
