#!/usr/bin/env bash
# The FARL vs Uni-O4 comparison: collect -> pretrain -> fine-tune `farl` and `uni-o4` per seed, per task,
# printing failure episodes, final normalised return and steps/s per run (JSON lines in OUT/runs.jsonl).
# usage: scripts/farl_vs_unio4.sh OUT [STEPS=200000] [SEEDS="0 1 2"] [TASKS="bounded-push fragile-push-wall"]
set -euo pipefail
out=${1:?usage: $0 OUT [STEPS] [SEEDS] [TASKS]}
steps=${2:-200000}
seeds=${3:-"0 1 2"}
tasks=${4:-"bounded-push fragile-push-wall"}
farl=${FARL:-target/release/farl}
export RAYON_NUM_THREADS=1
mkdir -p "$out"
for task in $tasks; do
  data="$out/$task/data"; pre="$out/$task/pretrained"
  mkdir -p "$data"
  [ -f "$data/task.mcap" ] || "$farl" collect --task "$task" --kind task --out "$data/task.mcap"
  [ -f "$data/recovery.mcap" ] || "$farl" collect --task "$task" --kind recovery --out "$data/recovery.mcap"
  [ -f "$pre/manifest.json" ] || "$farl" pretrain --task "$task" --data "$data" --out "$pre"
  for seed in $seeds; do
    for method in uni-o4 farl; do
      run="$out/$task/$method/seed-$seed"
      [ -f "$run/summary.json" ] || "$farl" finetune --task "$task" --method "$method" --pretrained "$pre" \
        --steps "$steps" --seed "$seed" --out "$run" --json > /dev/null
      jq -c '{task, method, seed, failure_episodes, episodes, final_normalized_return, interventions, steps_per_sec}' \
        "$run/summary.json" | tee -a "$out/runs.jsonl"
    done
  done
done
