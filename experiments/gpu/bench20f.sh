#!/bin/bash
# Issue 20, PLAN.md item w2: the GPU cost of sumo humans' 305 contact pairs (session 27; 80 before), in two
# commands on one warm machine (warp-lang travels as two xz pieces, see bench20e.sh):
#   part 1 (carry .whl .wa):  bash experiments/gpu/bench20f.sh env [LIMIT_S]
#       our whole env step (physics, observation, reward; JAX) with and without the cross pairs, batch 64 and
#       16384 (experiments/parity_knobs.py --mjx-cost); keeps piece a in /tmp
#   part 2 (carry .wb):       bash experiments/gpu/bench20f.sh physics [LIMIT_S]
#       physics only, JAX against Warp on the 305-pair scene, batch 64 and 16384, with the fidelity check
set -u
part=${1:?env or physics}
limit=${2:-520}
source experiments/gpu/common.sh
start=$(date +%s)
if [ "$part" = env ]; then
  cp .wa/warp.tar.xz.a /tmp/ || echo "no .wa piece (part 2 will need it)"
  for b in 64 16384; do
    timeout $(( limit / 2 - 10 )) python -m experiments.parity_knobs --env sumo-humans --agent still \
      --mjx-cost Euler:0.003:5 Euler:0.003:5:nocross --batch $b --steps 20 --out "$OUT/b$b" 2>&1 | tail -4
  done
else
  [ -e /tmp/warp.tar.xz.a ] || { echo "piece a is not on this machine (a fresh one?): run part 1 first"; exit 3; }
  cat /tmp/warp.tar.xz.a .wb/warp.tar.xz.b | xz -d | tar xf - -C /tmp/site || { echo "warp unpack failed"; exit 3; }
  timeout "$limit" python -m benchmarks.warp_step --impls jax warp --games sumo-humans --batches 64 16384 --steps 20 \
    --reps 2 --fidelity-batch 64 --deadline-s $(( limit - 90 )) --out "$OUT/warp_step_sumo305.json" 2>&1 \
    | grep -v "solver iterations limit\|To disable the print\|^Module \|^\s*$" | tail -30
fi
echo "rc=${PIPESTATUS[0]} wall=$(( $(date +%s) - start ))s"
