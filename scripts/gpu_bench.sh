#!/usr/bin/env bash
# The README's GPU benchmark table: raw mjx.step and the env, impl warp and jax, 4,096 and 16,384 envs.
# Run on the device after `source scripts/device_setup.sh`; writes JSON lines to ${OUT:-.}/bench.jsonl.
set -u
out=${OUT:-.}
for impl in warp jax; do
  python3 -m heracles_jax.bench --envs 4096 16384 --impl $impl --what raw env --steps 20 2>&1 \
    | tee -a "$out/bench.log" | grep '^{' >> "$out/bench.jsonl"
done
