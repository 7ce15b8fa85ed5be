#!/bin/bash
# Issue 20: MJX's Warp implementation against the JAX one the games ship, physics only, on one GPU
# (benchmarks/warp_step.py). warp-lang's wheel (149 MB) is over what a device command carries (64 MiB with the
# tree), so it travels as two xz pieces in two commands on the same warm machine:
#   part 1 (carry .whl .wa):  bash experiments/gpu/bench20e.sh jax [LIMIT_S]    JAX rows; keeps piece a in /tmp
#   part 2 (carry .wb):       bash experiments/gpu/bench20e.sh warp [LIMIT_S]   Warp rows, same card and machine
# Make the pieces here first: bash experiments/gpu/bench20e.sh pieces  (.wa/ and .wb/, git-ignored)
set -u
impl=${1:?jax, warp or pieces}
limit=${2:-520}
games="you-shall-not-pass-humans run-to-goal-ants sumo-humans run-to-goal-humans sumo-ants"
if [ "$impl" = pieces ]; then
  set -e
  for d in .wa .wb; do grep -qx "/$d/" .git/info/exclude 2>/dev/null || echo "/$d/" >> .git/info/exclude; done
  tmp=$(mktemp -d); mkdir -p .wa .wb
  python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
    --platform manylinux_2_28_x86_64 -d "$tmp" warp-lang==1.18.0
  (cd "$tmp" && unzip -q warp_lang-*.whl && rm -rf warp/examples warp/tests \
    && tar cf - --exclude=warp/bin/warp-clang.so warp warp_lang-*.dist-info | xz -T0 -9 > warp.tar.xz)
  head -c 24000000 "$tmp/warp.tar.xz" > .wa/warp.tar.xz.a
  tail -c +24000001 "$tmp/warp.tar.xz" > .wb/warp.tar.xz.b
  ls -la .wa .wb; rm -rf "$tmp"; exit 0
fi
source experiments/gpu/common.sh
start=$(date +%s)
if [ "$impl" = jax ]; then
  cp .wa/warp.tar.xz.a /tmp/ || { echo "no .wa piece: carry .wa"; exit 3; }
else
  [ -e /tmp/warp.tar.xz.a ] || { echo "piece a is not on this machine (a fresh one?): run part 1 first"; exit 3; }
  cat /tmp/warp.tar.xz.a .wb/warp.tar.xz.b | xz -d | tar xf - -C /tmp/site || { echo "warp unpack failed"; exit 3; }
fi
echo "setup $(( $(date +%s) - start ))s"
timeout "$limit" python -m benchmarks.warp_step --impls "$impl" --games $games --batches 64 16384 --steps 20 \
  --reps 2 --fidelity-batch 0 --c-states 32 --deadline-s $(( limit - 90 )) --out "$OUT/warp_step_$impl.json" 2>&1 \
  | grep -v "solver iterations limit\|To disable the print\|^Module \|^\s*$" | tail -40
echo "rc=${PIPESTATUS[0]} wall=$(( $(date +%s) - start ))s"
