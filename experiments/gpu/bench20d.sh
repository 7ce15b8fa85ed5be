#!/bin/bash
# Issue 15's fidelity options on one GPU (issue 20's cost side): what the ants' 16 thigh-thigh pairs and the
# humanoids' RK4 cost per env step at batch 16384, each against the shipped step in the same command. (Session
# 26 ran it with the thigh pairs in the scene, as `full` and `no_extra_pairs`: the variant now adds them.)
# Usage (device command, repo root):  bash experiments/gpu/bench20d.sh [LIMIT_S]
set -u
source experiments/gpu/common.sh
start=$(date +%s)
limit=${1:-520}
for spec in "run-to-goal-ants full thigh_pairs" "run-to-goal-humans full rk4"; do
  set -- $spec
  left=$(( limit - ($(date +%s) - start) ))
  timeout "$left" python -m benchmarks.step_breakdown --games "$1" --batch 16384 --variants "${@:2}" --steps 20 \
    --reps 3 --out "$OUT/step_breakdown_fidelity_$1.json" 2>&1 | grep -v "^\s*$" | tail -6
  echo "$1 rc=${PIPESTATUS[0]} wall=$(( $(date +%s) - start ))s"
done
