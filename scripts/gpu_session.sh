#!/usr/bin/env bash
# One device session: benchmarks (warp, jax) and a tracker training run on the real corpus cache.
# Each part has its own time limit so that a slow part cannot eat the rest. Outputs under $OUT.
#   WARP_ENVS / JAX_ENVS: batch sizes to benchmark; TRAIN_S / ITERS: training time limit and iterations.
set -u
source scripts/device_setup.sh > "$OUT/setup.log" 2>&1 || { cat "$OUT/setup.log"; exit 1; }
tail -1 "$OUT/setup.log"
bench() {  # impl envs...
  local impl=$1; shift
  timeout ${BENCH_S:-170} python3 -m heracles_jax.bench --envs "$@" --impl "$impl" --what raw env --steps 20 \
    2>&1 | tee -a "$OUT/bench.log" | grep '^{' >> "$OUT/bench.jsonl"
}
[ -n "${WARP_ENVS:-4096 16384}" ] && bench warp ${WARP_ENVS:-4096 16384}
[ -n "${JAX_ENVS:-4096 16384}" ] && bench jax ${JAX_ENVS:-4096 16384}
cat "$OUT/bench.jsonl"
timeout ${TRAIN_S:-230} python3 -m train.tracker --preset gpu --motions data_cache/train_real.npz \
  --iterations ${ITERS:-400} --checkpoint-every ${CKPT:-50} --impl ${IMPL:-warp} --out "$OUT/tracker" \
  > "$OUT/train.log" 2>&1
grep -v "iterations limit\|warn_overflow" "$OUT/train.log" | tail -6
ls "$OUT/tracker"
