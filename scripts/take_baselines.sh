#!/usr/bin/env bash
# Puts what a `STAGES=baseline` call of scripts/gpu_session.sh returned (issue #14) into
# checkpoints/tracker_<name>/, and writes the deploy file of every run that reached its iteration target.
# Run from the project root:  scripts/take_baselines.sh FILES_AT [--commit]   (the call's files:
# <name>_learner.*, learner_parts.tar when more than two learners came back, results.tar.gz with
# metrics.csv/config/curves). Run it the moment a call returns: files_at lies outside the checkout and does not
# outlive this machine (a restart on 2026-12-22 lost two calls' returns). --commit then commits exactly the
# taken folders (git add -A on each, so a parked file elsewhere is never staged as deleted).
# Each learner state replaces the folder's old one whole (no stale part is left beside a new one); a stale
# deploy file goes, and `train.export_policy` writes it again once the run is done (iteration = its target).
set -euo pipefail
src=${1:?usage: $0 FILES_AT [--commit]}
commit=0
case "${2:-}" in --commit) commit=1 ;; "") ;; *) echo "error: unknown option ${2} (usage: $0 FILES_AT [--commit])" >&2; exit 2 ;; esac
PY=${PY:-.venv/bin/python}
tmp=$(mktemp -d); trap 'rm -rf "$tmp"' EXIT
compgen -G "$src/*" > /dev/null || { echo "error: $src holds no files (give a baseline call's files_at)" >&2; exit 1; }
cp "$src"/* "$tmp"/
[ -f "$tmp/learner_parts.tar" ] && tar xf "$tmp/learner_parts.tar" -C "$tmp"
mkdir -p "$tmp/res"; [ -f "$tmp/results.tar.gz" ] && tar xzf "$tmp/results.tar.gz" -C "$tmp/res"
shopt -s nullglob
# the baselines: every tracker policy but the shipped iFSQ (train/tracker_policies.py, one list)
baselines=" $("$PY" -c "from train.tracker_policies import POLICIES; print(' '.join(p for p in POLICIES if p != 'ifsq'))") "
is_baseline() {  # a baseline policy, or a variant of one named <policy>_<tag> (gpu_session.sh's BASE_POLICY_<name>)
  local p; for p in $baselines; do [[ "$1" == "$p" || "$1" == "${p}_"* ]] && return 0; done; return 1
}
taken=0 summary=()
for js in "$tmp"/*_learner.json; do
  name=$(basename "$js" _learner.json)
  is_baseline "$name" || { echo "skip $name (not a baseline)"; continue; }
  d=checkpoints/tracker_$name res=$tmp/res/tracker_$name
  for f in metrics.csv config.json; do
    [ -f "$res/$f" ] || { echo "error: $src holds ${name}_learner.json but no tracker_$name/$f in results.tar.gz" >&2; exit 1; }
  done
  mkdir -p "$d"; rm -f "$d"/learner.* "$d"/policy.msgpack "$d"/policy.msgpack.json
  for f in "$tmp/${name}"_learner.*; do cp "$f" "$d/learner.${f##*_learner.}"; done
  cp "$res/metrics.csv" "$res/config.json" "$d/"; [ -f "$res/curves.png" ] && cp "$res/curves.png" "$d/"
  chmod 644 "$d"/*
  # the learner state's own iteration, not metrics.csv's last row: a call cut off while the run wrote its
  # final state returns the previous learner beside fresh rows (2026-12-22: rows to 643, learner at 625).
  # Rows past it go (a --continue would drop them too) and the curves are drawn again from the rest
  it=$("$PY" -m train.learner_sync "$d")
  target=$("$PY" -c "import json, sys; print(json.load(open(sys.argv[1]))['iterations'])" "$d/config.json")
  echo "$name: iteration $it of $target"; summary+=("$name $it/$target")
  if [ "$it" -ge "$target" ]; then "$PY" -m train.export_policy "$d"; fi
  taken=$((taken + 1))
done
[ "$taken" -gt 0 ] || { echo "error: no <name>_learner.json in $src" >&2; exit 1; }
if [ "$commit" = 1 ]; then
  for s in "${summary[@]}"; do git add -A -- "checkpoints/tracker_${s%% *}"; done
  git commit -q -m "baselines from a GPU call: $(IFS=,; echo "${summary[*]}" | sed 's/,/, /g') (scripts/take_baselines.sh)"
  git log --oneline -1
fi
