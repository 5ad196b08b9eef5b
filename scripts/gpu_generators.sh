#!/usr/bin/env bash
# Generator runs for issue #12 on the GPU machine (run by gpu_session.sh's gen-bg stage, beside the tracker):
# GEN_SET selects the runs; each writes to $HJ/gen_<tag> and is followed by the open-loop fidelity table on
# the held-out cache: the paper's sampler (t_start 0.9, noise) and two deterministic ones (ε = 0), on the
# same starts, with the off-reference tracker states in data_cache/offref_states.npz when it was carried.
#   GEN_SET=main   small + time-to-target condition (the candidate), and its control without it
#   GEN_SET=more   gpu-size + condition (hypothesis b), the Tab. 6 ablations of the candidate
#   GEN_SET=tab6   the Tab. 6 ablations of the shipped recipe (small, 30k x 512; w/o warm start is the control
#                  run sampled without it) and their control, then the gpu-size time-conditioned one
#                  (hypothesis b; its weights are over the 12 MB return limit: fidelity table only)
#   GEN_SET=tab6ct the Tab. 6 ablations of the shipped recipe (checkpoints/generator: small, --cond-time,
#                  40k x 512, seed 0; w/o warm start is train.generator_variant of it): w/o noisy-state
#                  augmentation and w/o kinematics-aware weighting, each with the shipped sampler's fidelity
set -u
HJ=${HJ:-/tmp/hj}
M=data_cache/train_real.npz
T=data_cache/test_real.npz
S=data_cache/offref_states.npz
train() {  # tag, then train.generator arguments
  local tag=$1; shift
  echo "== gen_$tag: $*"
  python3 -m train.generator --motions "$M" --ckpt-every 0 --log-every 1000 --no-progress --out "$HJ/gen_$tag" "$@" \
    > "$HJ/gen_$tag.log" 2>&1 || { echo "gen_$tag failed"; tail -n 5 "$HJ/gen_$tag.log"; return; }
  tail -n 2 "$HJ/gen_$tag.log"
  [ "${FID:-1}" = 0 ] && return
  local g="$HJ/gen_$tag" starts=()
  [ -f "$S" ] && starts=(--starts-cache "$S")
  python3 -m eval.fidelity_table --motions "$T" "${starts[@]}" --out "$g/fidelity" --row "paper sampler=$g" \
    --row "t0.5 eps0=$g@t_start=0.5,noise_scale=0" --row "t0.3 eps0=$g@t_start=0.3,noise_scale=0" \
    > "$g/fidelity.log" 2>&1 || echo "fidelity gen_$tag: rc $?"
  cp "$g"/fidelity/*.md "$g"/fidelity/*.json "$g/" 2>/dev/null
  tail -n 6 "$g/fidelity.log"
}
case ${GEN_SET:-main} in
  main)
    train small_ct --preset small --cond-time --steps 100000 --batch-size 512
    train small_base --preset small --steps 100000 --batch-size 512 ;;
  more)
    train gpu_ct --preset gpu --cond-time --steps 50000 --batch-size 256
    train small_ct_nonoise --preset small --cond-time --steps 100000 --batch-size 512 --no-noisy-state
    train small_ct_nokin --preset small --cond-time --steps 100000 --batch-size 512 --no-kin-weighting ;;
  tab6)
    R6=(--preset small --steps 30000 --batch-size 512 --seed 0)
    FID=0 train base "${R6[@]}"
    FID=0 train nonoise "${R6[@]}" --no-noisy-state
    FID=0 train nokin "${R6[@]}" --no-kin-weighting
    train gpu_ct --preset gpu --cond-time --steps 50000 --batch-size 256 ;;
  tab6ct)
    R6=(--preset small --cond-time --steps 40000 --batch-size 512 --seed 0)
    train ct_nonoise "${R6[@]}" --no-noisy-state
    train ct_nokin "${R6[@]}" --no-kin-weighting ;;
  *) echo "unknown GEN_SET ${GEN_SET}" ;;
esac
