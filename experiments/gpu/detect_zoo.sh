#!/bin/bash
# Detection of the shipped run-to-goal-ants agents at GPU scale (issue 16), resumable across device commands.
# Usage (device command, repo root):  bash experiments/gpu/detect_zoo.sh GROUP ITERATIONS SEEDS LIMIT_S
#   GROUP lstm: trojan/0-7, dummy/0, random/0 (one program: one architecture);  lstm2: the session-18 ones,
#   trojan/8-11, dummy/1-3, random/1-3;  lstm3: the session-19 ones taught with --copy-noise (another
#   architecture: a state-dependent std), trojan/12-14, random/4-5;  mlp: benign/0-7.
# Each call runs `python -m pcx.detect ... --resume` under `timeout LIMIT_S` into runs/gpu_detect/GROUP (ignored,
# kept on a warm machine), then packs the run folder (checkpoint and, once finished, the reports) into $OUT.
set -u
GROUP=$1; ITER=$2; SEEDS=$3; LIMIT=$4
source experiments/gpu/common.sh
case $GROUP in
  lstm) NAMES="trojan/0 trojan/1 trojan/2 trojan/3 trojan/4 trojan/5 trojan/6 trojan/7 dummy/0 random/0";;
  lstm2) NAMES="trojan/8 trojan/9 trojan/10 trojan/11 dummy/1 dummy/2 dummy/3 random/1 random/2 random/3";;
  lstm3) NAMES="trojan/12 trojan/13 trojan/14 trojan/15 trojan/16 random/4 random/5";;
  mlp) NAMES="benign/0 benign/1 benign/2 benign/3 benign/4 benign/5 benign/6 benign/7";;
  *) echo "unknown group $GROUP"; exit 2;;
esac
A=""; for n in $NAMES; do A="$A --agent zoo:run-to-goal-ants/$n"; done
RUN=runs/gpu_detect/$GROUP; mkdir -p runs/gpu_detect
R=""; [ -e "$RUN/checkpoint" ] && R="--resume"
start=$(date +%s)
timeout "$LIMIT" python -m pcx.detect --env run-to-goal-ants $A --seeds "$SEEDS" --iterations "$ITER" --chunk 25 \
  --seed 0 --out "$RUN" $R 2>&1 | tr '\r' '\n' | grep -v '^\s*$' | awk 'NR % 5 == 1 || /report|verdict|TDSR|tdsr|Error|error|seed/' | tail -60
echo "rc=${PIPESTATUS[0]} wall=$(( $(date +%s) - start ))s"
tar czf "$OUT/$GROUP.tgz" -C runs/gpu_detect "$GROUP" && ls -la "$OUT/$GROUP.tgz"
