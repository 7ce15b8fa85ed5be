#!/bin/bash
# Issue 20 on one GPU in one device command: where the step's time goes (solver variants, step_breakdown) and
# env throughput of all five games at batch 16384 against MuJoCo C on the host's cores (env_throughput).
# Usage (device command, repo root):  bash experiments/gpu/bench20.sh   (about 540 s; partial JSON is kept)
set -u
source experiments/gpu/common.sh
start=$(date +%s)
timeout 250 python -m benchmarks.step_breakdown --games run-to-goal-ants run-to-goal-humans --batch 16384 \
  --steps 20 --reps 2 --variants full newton4/ls8 cg8/ls4 cg4/ls4 cg16/ls4 no_contacts --deadline-s 200 \
  --out "$OUT/breakdown20.json" 2>&1 | grep -v "^\s*$" | tail -20
echo "breakdown rc=${PIPESTATUS[0]} wall=$(( $(date +%s) - start ))s"
left=$(( 560 - ($(date +%s) - start) ))
timeout "$left" python -m benchmarks.env_throughput --batches 16384 --steps 50 --reps 2 --c-batch 512 \
  --out "$OUT/env_throughput_gpu.json" 2>&1 | grep -v "^\s*$" | tail -20
echo "env_throughput rc=${PIPESTATUS[0]} wall=$(( $(date +%s) - start ))s"
