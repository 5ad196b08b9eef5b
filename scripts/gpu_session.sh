#!/usr/bin/env bash
# One device call (see README "GPU"): runs the STAGES in order within BUDGET seconds and returns ONE file,
# $OUT/results.tar.gz. Long-lived runs live in $HJ (/tmp/hj) so that the next call on the same warm machine
# resumes them (`--resume`); a fresh machine starts them over.
#   STAGES  any of: bench-warp bench-jax tracker generator          (default: bench-warp tracker)
#   ENVS    benchmark batch sizes (default "4096 16384");  IMPL  tracker impl (default warp)
#   ITERS   tracker iterations target (default 3000);  GEN_STEPS / GEN_BATCH  generator schedule
set -u
T0=$(date +%s); BUDGET=${BUDGET:-560}; HJ=${HJ:-/tmp/hj}
left() { echo $(( BUDGET - ($(date +%s) - T0) )); }
mkdir -p "$HJ" "$OUT/res"
R="$OUT/res"
source scripts/device_setup.sh > "$R/setup.log" 2>&1 || { cat "$R/setup.log"; exit 1; }
cat "$R/setup.log"
pack() {
  for run in tracker generator; do
    [ -d "$HJ/$run" ] || continue
    mkdir -p "$R/$run"
    (cd "$HJ/$run" && cp -r $(ls | grep -v '^ckpt$\|^checkpoints$') "$R/$run/")
    du -sh "$HJ/$run"/ckpt* "$HJ/$run"/checkpoints* 2>/dev/null > "$R/$run/checkpoint_sizes.txt"
    ls "$HJ/$run"/ckpt "$HJ/$run"/checkpoints 2>/dev/null >> "$R/$run/checkpoint_sizes.txt"
  done
  nvidia-smi > "$R/nvidia-smi.txt" 2>&1
  tar czf "$OUT/results.tar.gz" -C "$R" . && rm -rf "$R"
}
trap pack EXIT
for stage in ${STAGES:-bench-warp tracker}; do
  echo "== $stage ($(left) s left)"
  case $stage in
    bench-warp|bench-jax)
      impl=${stage#bench-}
      timeout $(( $(left) - 30 )) python3 -m heracles_jax.bench --envs ${ENVS:-4096 16384} --impl "$impl" \
        --what raw env --steps 20 > "$R/bench-$impl.log" 2>&1
      grep '^{' "$R/bench-$impl.log" | tee -a "$R/bench.jsonl" ;;
    tracker)
      if [ -f "$HJ/tracker/config.json" ]; then args=(--resume "$HJ/tracker")
      else args=(--preset gpu --motions data_cache/train_real.npz --iterations "${ITERS:-3000}" \
                 --impl "${IMPL:-warp}" --out "$HJ/tracker"); fi
      tl=$(( $(left) - ${RESERVE:-45} ))
      timeout $(( tl + 40 )) python3 -m train.tracker "${args[@]}" --time-limit "$tl" >> "$R/train.log" 2>&1
      echo "tracker rc=$?"; grep -v '^\s*$' "$R/train.log" | tail -4 ;;
    generator)
      timeout 150 python3 -m heracles_jax.generator.bench --presets small paper --batch-size 16384 \
        --train-preset small > "$R/generator_bench.json" 2> "$R/generator_bench.err"
      tail -c 600 "$R/generator_bench.json"
      if [ -f "$HJ/generator/config.json" ]; then gargs=(--resume "$HJ/generator")
      else gargs=(--preset small --motions data_cache/train_real.npz --steps "${GEN_STEPS:-20000}" \
                  --batch-size "${GEN_BATCH:-512}" --ckpt-every 5000 --log-every 500 --out "$HJ/generator"); fi
      timeout $(( $(left) - 20 )) python3 -m train.generator "${gargs[@]}" --no-progress > "$R/generator.log" 2>&1
      echo "generator rc=$?"; tail -3 "$R/generator.log" ;;
    *) echo "unknown stage $stage" ;;
  esac
done
