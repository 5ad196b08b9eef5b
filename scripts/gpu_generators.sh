#!/usr/bin/env bash
# Generator runs for issue #12 on the GPU machine (run by gpu_session.sh's gen-bg stage, beside the tracker):
# GEN_SET selects the runs; each writes to $HJ/gen_<tag> and is followed by the open-loop fidelity probe
# on the held-out cache (on-reference measures only: no tracker rollouts on this machine).
#   GEN_SET=main       small + time-to-target condition (the candidate to ship), gpu-size + condition
#   GEN_SET=ablations  the Tab. 6 ablations of the candidate: w/o noisy-state, w/o kinematics weighting
set -u
HJ=${HJ:-/tmp/hj}
M=data_cache/train_real.npz
T=data_cache/test_real.npz
train() {  # tag, then train.generator arguments
  local tag=$1; shift
  echo "== gen_$tag: $*"
  python3 -m train.generator --motions "$M" --ckpt-every 0 --log-every 1000 --no-progress --out "$HJ/gen_$tag" "$@" \
    || { echo "gen_$tag failed"; return; }
  python3 -m eval.plan_fidelity --generator "$HJ/gen_$tag" --motions "$T" --out "$HJ/gen_$tag/fidelity" \
    > "$HJ/gen_$tag/fidelity.log" 2>&1 || echo "fidelity gen_$tag: rc $? (1 = thresholds not met)"
  cp "$HJ/gen_$tag"/fidelity/results.* "$HJ/gen_$tag/" 2>/dev/null
  tail -n 2 "$HJ/gen_$tag/fidelity.log"
}
case ${GEN_SET:-main} in
  main)
    train small_ct --preset small --cond-time --steps 30000 --batch-size 512
    train gpu_ct --preset gpu --cond-time --steps 20000 --batch-size 256 ;;
  ablations)
    train small_ct_nonoise --preset small --cond-time --steps 30000 --batch-size 512 --no-noisy-state
    train small_ct_nokin --preset small --cond-time --steps 30000 --batch-size 512 --no-kin-weighting ;;
  *) echo "unknown GEN_SET ${GEN_SET}" ;;
esac
