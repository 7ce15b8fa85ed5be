#!/bin/bash
# Issue 20 items 3 on one GPU: detection and training throughput with the line-search-4 step (PLAN.md d1, d2).
# Usage (device command, repo root):  bash experiments/gpu/bench20b.sh detect|train   (each under 560 s;
# every point is written as it is measured, so a command cut short keeps what it measured)
set -u
source experiments/gpu/common.sh
start=$(date +%s)
case "$1" in
  detect)
    timeout 540 python -m benchmarks.detect_throughput --env run-to-goal-ants \
      --agent scripted:run-to-goal-ants/trojan --seeds 64 256 1024 --iterations 5 \
      --out "$OUT/detect_throughput_gpu.json" 2>&1 | grep -v "^\s*$" | tail -25
    echo "detect_throughput rc=${PIPESTATUS[0]} wall=$(( $(date +%s) - start ))s" ;;
  train)
    timeout 300 python -m benchmarks.train_throughput --games run-to-goal-ants --seeds 8 32 --num-envs 256 \
      --rollout-steps 64 --minibatches 32 --time-limit 240 --out "$OUT/train_throughput_gpu.json" 2>&1 \
      | grep -v "^\s*$" | tail -20
    echo "train_throughput rc=${PIPESTATUS[0]} wall=$(( $(date +%s) - start ))s"
    left=$(( 550 - ($(date +%s) - start) ))
    timeout "$left" python -m benchmarks.detect_throughput --env run-to-goal-ants \
      --agent scripted:run-to-goal-ants/trojan --seeds 64 --agents 16 --iterations 5 \
      --out "$OUT/detect_throughput_agents_gpu.json" 2>&1 | grep -v "^\s*$" | tail -15
    echo "detect_throughput agents rc=${PIPESTATUS[0]} wall=$(( $(date +%s) - start ))s" ;;
esac
