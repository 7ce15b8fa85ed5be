#!/bin/bash
# Issue 20 on one GPU (PLAN.md d3 and the batch-64 latency item): each mode under 560 s, every point written as
# it is measured.
# Usage (device command, repo root):  bash experiments/gpu/bench20c.sh latency | humanoid [LIMIT_S [SEEDS ...]]
#   latency:  the ants' env step at batch 64 (looped and unrolled physics steps) under three XLA command-buffer
#             settings, before and after on the same card: XLA's default, command buffers off, and command
#             buffers over loops and conditionals too (CUDA graphs of the whole scan body).
#   humanoid: detection throughput on you-shall-not-pass-humans (a uniform-random stand-in target: no agent of
#             ours plays a humanoid game, and the imported ones are not ours to carry), 64 and 1024 seeds.
set -u
source experiments/gpu/common.sh
start=$(date +%s)
case "$1" in
  latency)
    i=0
    for flags in "" "--xla_gpu_enable_command_buffer=" \
        "--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,CONDITIONAL,WHILE --xla_gpu_graph_min_graph_size=1"; do
      echo "XLA_FLAGS='$flags'" | tee "$OUT/latency_flags_$i.txt"
      XLA_FLAGS="$flags" timeout 110 python -m benchmarks.step_breakdown --games run-to-goal-ants --batch 64 \
        --variants full unroll5 --steps 50 --reps 3 --out "$OUT/latency_$i.json" 2>&1 | grep -v "^\s*$" | tail -4
      echo "setting $i rc=${PIPESTATUS[0]} wall=$(( $(date +%s) - start ))s"
      i=$((i + 1))
    done ;;
  humanoid)
    limit=${2:-420}; shift $(( $# > 1 ? 2 : 1 )); seeds=${*:-64 1024}
    timeout "$limit" python -m benchmarks.detect_throughput --env you-shall-not-pass-humans --agent random \
      --seeds $seeds --iterations 5 --no-raw --out "$OUT/detect_throughput_humanoid_gpu.json" 2>&1 \
      | grep -v "^\s*$" | tail -20
    echo "detect_throughput rc=${PIPESTATUS[0]} wall=$(( $(date +%s) - start ))s" ;;
esac
