#!/usr/bin/env bash
# Park tracked files outside the checkout so that one device call's upload stays under 64 MiB (README
# "Running on a GPU machine"), and put them back before committing. Run from the project root.
#   scripts/gpu_park.sh selfcontained   the learner state, the 253 M policy, checkpoints/tab6_cpu's weights,
#                                       docs/results and the wheels a GPU call does not need (pyopengl, glfw,
#                                       flask, in a .whl/ of the shared 3.17 recipe): 11.9 MB tracked, so that
#                                       .whl/ (18 MB from scripts/make_wheels.sh) and both data caches (17 MB)
#                                       can travel
#   scripts/gpu_park.sh campaign        what `baseline` parks but checkpoints/tracker's learner state (its deploy
#                                       file goes too: the tracker stage writes a new one): 29.7 MB tracked, 20 MB
#                                       of it that state, so that .whl/ and data_cache/train_real_floor.npz can
#                                       travel in the same call
#   scripts/gpu_park.sh baseline [NAME...]  selfcontained, and also the learner states and deploy files of the
#                                       baselines (checkpoints/tracker_<x>/, issue #14) except those of the NAMEs,
#                                       whose learner states a `STAGES=baseline` call continues (--continue)
#   scripts/gpu_park.sh restore         everything back (git status is then clean again)
# trimesh (mujoco-mjx imports it), tensorboardX and the brax wheels stay in .whl/: a call without them fails.
set -euo pipefail
P=${PARK_DIR:-/tmp/heracles-park}
big="checkpoints/tracker_ifsq_253M/policy.msgpack checkpoints/tab6_cpu/generator/generator.msgpack
  checkpoints/tab6_cpu/generator_nokin/generator.msgpack checkpoints/tab6_cpu/generator_nonoise/generator.msgpack
  $(ls docs/results/*.json.gz 2>/dev/null || true)"
learner="checkpoints/tracker/learner.000.msgpack checkpoints/tracker/learner.001.msgpack"
park() { for f in "$@"; do [ -f "$f" ] || continue; mkdir -p "$P/$(dirname "$f")"; mv "$f" "$P/$f"; done; }
spare_wheels() { park $(ls .whl/*.whl | grep -E '/(pyopengl|glfw|flask)' || true); }  # no GPU call needs them
selfcontained() { park $big $learner; spare_wheels; }
baselines_but() {  # the baselines' learner states and deploy files, except those of the names given
  for d in checkpoints/tracker_*/; do
    name=$(basename "$d"); name=${name#tracker_}
    [[ " $* " == *" $name "* ]] || park "$d"learner.* "$d"policy.msgpack
  done
}
case "${1:-}" in
  selfcontained) selfcontained ;;
  campaign) park $big checkpoints/tracker/policy.msgpack; spare_wheels; baselines_but ;;
  baseline) shift; selfcontained; baselines_but "$@" ;;
  restore) [ -d "$P" ] && (cd "$P" && find . -type f) | while read -r f; do mkdir -p "$(dirname "$f")"; mv "$P/$f" "$f"; done ;;
  *) echo "usage: $0 selfcontained|campaign|baseline [NAME...]|restore" >&2; exit 2 ;;
esac
echo "tracked: $(git ls-files | xargs du -cb 2>/dev/null | tail -n 1 | cut -f1) bytes; .whl: $(du -sb .whl 2>/dev/null | cut -f1) bytes"
git status --short | head -n 12
