#!/usr/bin/env bash
# One device call (see README "Running on a GPU machine"): runs the STAGES in order within BUDGET seconds.
# Returns $OUT/results.tar.gz (logs, bench JSON, curves, deploy files) and, beside it, the tracker's portable
# learner state (learner.json + learner.NNN.msgpack, each <= 15 MiB) so that it can be committed and
# continued anywhere with `python -m train.tracker --continue DIR`. Runs live in $HJ (/tmp/hj): the next
# call on the same warm machine resumes them exactly (`--resume`); a fresh machine continues the learner
# state in $CONTINUE (default checkpoints/tracker).
#   STAGES     any of: bench-warp bench-jax bench-train bench-policies bench-brax model-tests tracker baseline schedule
#              generator gen-bg
#              mjx-push mjx-push-bg
#              fidelity (default: tracker)
#   ENVS       benchmark batch sizes (default "4096 16384");  IMPL  tracker impl (default warp)
#   ITERS      tracker iterations target (default 100000: the time limit ends the run)
#   DTYPE      tracker matmul dtype when it starts from $CONTINUE (default: the learner state's, float32 for
#              the shipped tracker; bfloat16 is the gpu preset's for new iFSQ runs)
#   TRACKER_FLAGS  more train.tracker flags when it starts from $CONTINUE (e.g. --critic-lr-fixed)
#   FT_FLAGS   when set, the tracker stage also runs a second continuation from $CONTINUE beside the first
#              (FT2_FLAGS / FT2_MEM: a third, into $HJ/tracker_ft2, returned as ft2_learner.*),
#              into $HJ/tracker_ft with these flags (its learner state comes back as ft_learner.*);
#              give both a memory share (TRACKER_MEM, FT_MEM: 0.4 each); a warm machine resumes it exactly
#   GEN_ARGS   arguments of `train.generator` for the generator stage (an --out under $HJ)
#   BENCH_VARIANTS  0: bench-train times only float32/TF32 (no exact-encoder and bf16 lines)
#   BENCH_MAIN_DTYPES / BENCH_DTYPES / BENCH_SCHEDULES  bench-train's main lines: dtypes (default float32, plus
#              BENCH_DTYPES) × PPO schedules ("preset", "E,M": train.bench --ppo-schedule), in that order (the
#              first is profiled); BENCH_PHASES=0 times the fused iteration only
#   BENCH_POLICIES  bench-policies (issue #14): raw, env and each policy's fused training iteration alone on the
#              card, one process (default "mlp transformer"; BENCH_GRAD_CHUNKS default 4, BENCH_POLICY_DTYPES
#              default float32: one line per policy × K × dtype)
#   BRAX_STEPS env-step budget of bench-brax, brax PPO and ours each (default 100000000); BRAX_IMPL its impl, BRAX_ENVS its batch,
#              BRAX_LIMIT caps its seconds, BRAX_TRAINERS which run (default "brax ours"), BRAX_SEED_CURVE an
#              earlier curve.csv to plot beside (the other trainer's rows from another machine)
#   GEN_SET    the generator runs of the gen-bg stage (scripts/gpu_generators.sh: main | ablations)
#   GEN_LIMIT  seconds for gen-bg (runs beside the tracker on the same GPU, with its own memory share)
#   FID_ARGS   arguments of `eval.plan_fidelity` for the fidelity stage
#   MJX_CKPTS / MJX_ROWS  the checkpoints folder and its rows (';'-separated) of the mjx-push stage (default:
#              checkpoints, "iFSQ;Heracles gated;Heracles"); MJX_LIMIT caps its seconds, MJX_ENVS its batch,
#              MJX_IMPL its impl, MJX_SOLVERS its Newton budgets ("model 10,20": one run each); mjx-push-bg
#              runs it in the background beside later stages with MJX_MEM of the GPU memory (default 0.25)
#   FID        0: gen-bg runs skip their fidelity tables
#   model-tests  the model and physics tests on this machine's jax and the carried wheels (tests/test_robot.py,
#              test_env.py, test_eval_parity.py, test_warp.py; 23 tests, ~155 s on an H100 host; the mujoco 4.1
#              check of issue #13, 2026-12-22); their log comes back as model-tests.log
#   SCHEDULES  the schedule stage's from-scratch runs (name=FLAGS;...), one after the other (see the stage)
#   BASELINES  the baseline stage's policies (Tab. 4: mlp transformer vqvae ifsq_bm ifsq_h), trained from scratch
#              side by side into $HJ/tracker_<name> for BASE_ITERS iterations (default 643 = 253 M steps) or the
#              time left (BASE_MEM memory share each), or continued from checkpoints/tracker_<name>/learner.json;
#              deploy files come back in results.tar.gz and learner states as <name>_learner.*, a warm
#              machine resumes them; BASE_FRESH: names started from scratch even where checkpoints/ has a
#              learner state (a changed recipe, e.g. the l2-normalized VQ-VAE codebook); BASE_MEM_<name> a
#              memory share of its own (the gpu-preset transformer's fused iteration takes ~51 GiB at 16,384 envs,
#              ~14 GiB with BASE_ARGS_transformer="--grad-chunks 4"); BASE_ARGS_<name>: flags of its fresh or
#              continued run (a --resume takes them from its config.json); the stage is skipped unless the card
#              keeps BASE_WARP_GB (default 2) GB per run + 2 outside the shares (warp's CUDA graphs live there);
#              a variant of a policy gets a name of its own, <policy>_<tag>, with BASE_POLICY_<name>=<policy> and
#              its flags, e.g. BASELINES=vqvae_g8 BASE_POLICY_vqvae_g8=vqvae BASE_ARGS_vqvae_g8="--vq-groups 8"
#              (scripts/take_baselines.sh takes it into checkpoints/tracker_vqvae_g8/)
set -u
T0=$(date +%s); BUDGET=${BUDGET:-560}; HJ=${HJ:-/tmp/hj}
left() { echo $(( BUDGET - ($(date +%s) - T0) )); }
base_mem() { local m="BASE_MEM_$1"; echo "${!m:-${BASE_MEM:-0.4}}"; }  # a baseline's memory share
base_policy() { local p="BASE_POLICY_$1"; echo "${!p:-$1}"; }  # a baseline's --policy (a variant names its own)
mkdir -p "$HJ" "$OUT/res"
R="$OUT/res"
touch "$HJ/.call_start"  # runs not written to during this call are not packed again
source scripts/device_setup.sh > "$R/setup.log" 2>&1 || { cat "$R/setup.log"; exit 1; }
cat "$R/setup.log"
GEN_PID=""; MJX_PID=""
pack() {
  [ -n "$GEN_PID" ] && { wait "$GEN_PID"; echo "gen-bg rc=$?"; tail -n 3 "$R/gen-bg.log"; }
  [ -n "$MJX_PID" ] && { wait "$MJX_PID"; echo "mjx-push rc=$?"; tail -n 25 "$R/mjx_push.log"; }
  for run in "$HJ"/tracker "$HJ"/tracker_* "$HJ"/gen*; do
    [ -d "$run" ] && [ "$run" -nt "$HJ/.call_start" ] || continue
    name=$(basename "$run"); mkdir -p "$R/$name"
    # everything but checkpoints and the learner parts (returned beside the tarball), files under 12 MB; no
    # policy.msgpack where a learner state comes back (it holds the actor and normalizer: train.export_policy
    # writes the policy again), so that three learner states and the tarball stay under the 64 MiB of a call
    skip=(); [ -f "$run/learner.json" ] && skip=(! -name policy.msgpack)
    (cd "$run" && find . -maxdepth 1 -type f -size -12M ! -name 'learner.*' ${skip[@]+"${skip[@]}"} -exec cp {} "$R/$name/" \;)
    find "$run" -maxdepth 1 -type f -size +12M -exec ls -la {} \; > "$R/$name/not_returned.txt"
    du -sh "$run"/ckpt* "$run"/checkpoints* 2>/dev/null > "$R/$name/checkpoint_sizes.txt"
  done
  [ -f "$HJ/tracker/learner.json" ] && [ "$HJ/tracker" -nt "$HJ/.call_start" ] && cp "$HJ"/tracker/learner.* "$OUT/"
  # the other runs' learner states as <name>_learner.*: the FT sibling (ft_) and the baselines (issue #14: they
  # continue in the next session from checkpoints/tracker_<name>)
  for run in "$HJ"/tracker_*; do
    name=$(basename "$run")
    [ -f "$run/learner.json" ] && [ "$run" -nt "$HJ/.call_start" ] || continue
    for f in "$run"/learner.*; do cp "$f" "$OUT/${name#tracker_}_$(basename "$f")"; done
  done
  # with more than two learner states, their small parts (json + the last part) go into one tar: at most 8
  # files come back (the 15 MiB first parts stay single files)
  if [ "$(ls "$OUT" | grep -c 'learner.json$')" -gt 2 ]; then
    (cd "$OUT" && tar cf learner_parts.tar $(ls | grep -E 'learner\.(json|00[1-9]\.msgpack)$') \
      && rm -f $(ls | grep -E 'learner\.(json|00[1-9]\.msgpack)$'))
  fi
  # generator weights (4 MB each for `small`) travel in tars of three beside results.tar.gz (16 MiB a file)
  local gens=() n=0
  mapfile -t gens < <(cd "$R" && ls gen*/generator.msgpack 2>/dev/null)
  for ((i = 0; i < ${#gens[@]}; i += 3)); do
    n=$((n + 1)); (cd "$R" && tar cf "$OUT/gens_$n.tar" "${gens[@]:i:3}" && rm -f "${gens[@]:i:3}")
  done
  nvidia-smi > "$R/nvidia-smi.txt" 2>&1
  tar czf "$OUT/results.tar.gz" -C "$R" . && rm -rf "$R"
  # warp's kernel cache, once per machine that compiled it (not one unpacked from .warpcache/), when it fits
  # beside the rest (<= 15 MiB, total <= 63 MiB): kept in .warpcache/ and carried, it saves the first compile
  if [ -d /tmp/hj/warp-cache ] && [ ! -f /tmp/hj/.warp-cache-unpacked ] && [ ! -f /tmp/hj/.warp-cache-sent ]; then
    tar czf /tmp/hj/warp_cache.tar.gz -C /tmp/hj/warp-cache .
    local wc=$(stat -c %s /tmp/hj/warp_cache.tar.gz) used=$(du -cb "$OUT"/* | tail -n 1 | cut -f1)
    if [ "$wc" -le 15728640 ] && [ $(( wc + used )) -le 66060288 ]; then
      mv /tmp/hj/warp_cache.tar.gz "$OUT/" && touch /tmp/hj/.warp-cache-sent
    else echo "warp kernel cache: $wc bytes, not returned (too large beside the rest)"; fi
  fi
  ls -la "$OUT"
  local mib=$(( $(du -cb "$OUT"/* | tail -n 1 | cut -f1) / 1048576 ))
  [ "$mib" -gt 63 ] && echo "WARNING: $mib MiB in \$OUT, over the 64 MiB that come back: fetch in a second call"
}
mjx_push() {  # $1: seconds. Issue #16: CR vs push size (full set, PUSH_REPEATS direction draws per window and
  # size) of the MJX_ROWS of MJX_CKPTS (default: iFSQ, Heracles gated and always-on Heracles of checkpoints/),
  # plus the unpushed full and fall-and-recovery rows for the CPU-vs-MJX agreement
  # (MJX_SOLVERS: one run per entry, "model" = the model's Newton budget or I,LS = `--solver I,LS`, into
  # mjx_push/ and mjx_push_sI_LS/, the call's seconds split evenly between them)
  local ml=$1 rows=() solvers=() t0 n k=0
  [ -n "${MJX_LIMIT:-}" ] && [ "$MJX_LIMIT" -lt "$ml" ] && ml=$MJX_LIMIT
  IFS=';' read -r -a rows <<< "${MJX_ROWS:-iFSQ;Heracles gated;Heracles}"
  read -r -a solvers <<< "${MJX_SOLVERS:-model}"
  t0=$(date +%s); n=${#solvers[@]}
  for sv in "${solvers[@]}"; do
    local lim=$(( (ml - ($(date +%s) - t0)) / (n - k) )) out=mjx_push extra=()
    k=$((k + 1))
    [ "$sv" != model ] && { out="mjx_push_s${sv/,/_}"; extra=(--solver "$sv"); }
    timeout "$lim" python3 -m eval.mjx_eval --checkpoints "${MJX_CKPTS:-checkpoints}" --rows "${rows[@]}" \
      --motions data_cache/test_real.npz --impl "${MJX_IMPL:-${IMPL:-warp}}" --envs "${MJX_ENVS:-16384}" \
      --sets full fall_recovery --push-sweep 0 0.25 0.5 0.75 1 1.25 1.5 1.75 2 --push-repeats "${PUSH_REPEATS:-16}" \
      "${extra[@]+"${extra[@]}"}" --out "$R/$out" > "$R/$out.log" 2>&1
    echo "mjx-push $sv: rc=$? ($out)"; tail -n 4 "$R/$out.log"
  done
}
trap pack EXIT
for stage in ${STAGES:-tracker}; do
  echo "== $stage ($(left) s left)"
  case $stage in
    bench-warp|bench-jax)
      impl=${stage#bench-}
      # BENCH_GRAPH_MODES (warp): also the raw line under these CUDA-graph capture modes, e.g. "WARP WARP_STAGED"
      timeout $(( $(left) - 30 )) python3 -m train.bench --envs ${ENVS:-4096 16384} --impl "$impl" \
        --what raw env --steps 20 ${BENCH_GRAPH_MODES:+--graph-modes $BENCH_GRAPH_MODES} > "$R/bench-$impl.log" 2>&1
      grep '^{' "$R/bench-$impl.log" | tee -a "$R/bench.jsonl" ;;
    bench-policies)
      timeout $(( $(left) - 30 )) python3 -m train.bench --envs 16384 --impl "${IMPL:-warp}" \
        --motions data_cache/train_real.npz --what raw env train --steps 20 --no-phases \
        --policy ${BENCH_POLICIES:-mlp transformer} --grad-chunks ${BENCH_GRAD_CHUNKS:-4} \
        --dtype ${BENCH_POLICY_DTYPES:-float32} > "$R/bench-policies.log" 2>&1
      grep '^{' "$R/bench-policies.log" | tee -a "$R/bench.jsonl" ;;
    bench-train)
      # raw + env + the training phase split (float32, TF32 encoder; BENCH_DTYPES=bfloat16 adds the bf16 heads'
      # split) with a profile of the update phase ($HJ/profile, train.profile_summary), then the fused iteration
      # with an exact float32 encoder and with bf16 heads
      # from the shipped actor, so that the first-minibatch KL (rollout vs update forward pass) means something
      B=(--envs 16384 --impl "${IMPL:-warp}" --motions data_cache/train_real.npz --init-policy checkpoints/tracker)
      ph=(--profile "$HJ/profile"); [ "${BENCH_PHASES:-1}" = 0 ] && ph=(--no-phases)
      timeout "${BENCH_LIMIT:-220}" python3 -m train.bench "${B[@]}" --what raw env train --steps 20 \
        --dtype ${BENCH_MAIN_DTYPES:-float32} ${BENCH_DTYPES:-} --ppo-schedule ${BENCH_SCHEDULES:-preset} "${ph[@]}" \
        > "$R/bench-train.log" 2>&1
      # the summaries and the Chrome traces under 5 MB come back (the raw xplane files can be tens of MB)
      (cd "$HJ" && find profile \( -name profile_summary.json -o \( -name '*.trace.json.gz' -size -5M \) \) \
        -exec cp --parents {} "$R/" \;) 2>/dev/null
      if [ "${BENCH_VARIANTS:-1}" = 1 ]; then
        timeout "${EXACT_LIMIT:-90}" python3 -m train.bench "${B[@]}" --what train --no-phases --dtype float32 \
          --encoder-precision highest >> "$R/bench-train.log" 2>&1
        timeout "${BF16_LIMIT:-90}" python3 -m train.bench "${B[@]}" --what train --no-phases --dtype bfloat16 \
          >> "$R/bench-train.log" 2>&1
      fi
      grep '^{' "$R/bench-train.log" | tee -a "$R/bench.jsonl" ;;
    bench-brax)
      # brax PPO on our env (envs/brax_env.py), then our PPO at the same budget (BRAX_TRAINERS, default "brax
      # ours"; one each in two calls on a warm machine share $HJ/brax and its curve): JSON lines, curve.csv/png
      # in $R/brax with brax's final params; our run's policy and checkpoint files come back, its learner state
      # stays behind (one evaluator over both final policies: python -m train.bench_brax_eval, on the CPU)
      # BRAX_SEED_CURVE: a curve.csv of an earlier machine's run (e.g. docs/results/bench_brax_*_curve.csv) that
      # a fresh $HJ/brax starts from, so that a trainer run now is plotted beside the other's rows
      if [ -n "${BRAX_SEED_CURVE:-}" ] && [ ! -f "$HJ/brax/curve.csv" ]; then
        mkdir -p "$HJ/brax" && cp "$BRAX_SEED_CURVE" "$HJ/brax/curve.csv"; fi
      bl=$(( $(left) - 30 )); [ -n "${BRAX_LIMIT:-}" ] && [ "$BRAX_LIMIT" -lt "$bl" ] && bl=$BRAX_LIMIT
      timeout "$bl" python3 -m train.bench_brax --envs "${BRAX_ENVS:-16384}" --impl "${BRAX_IMPL:-${IMPL:-warp}}" \
        --motions data_cache/train_real.npz --steps ${BRAX_STEPS:-100000000} --trainers ${BRAX_TRAINERS:-brax ours} --out "$HJ/brax" \
        > "$R/bench-brax.log" 2>&1
      echo "bench-brax rc=$?"; mkdir -p "$R/brax/ours"
      find "$HJ/brax" -maxdepth 1 -type f -exec cp {} "$R/brax/" \;
      [ -d "$HJ/brax/ours" ] && find "$HJ/brax/ours" -maxdepth 1 -type f ! -name 'learner.*' \
        -exec cp {} "$R/brax/ours/" \;
      grep '^{' "$R/bench-brax.log" | tee -a "$R/bench.jsonl" ;;
    tracker)
      if [ -f "$HJ/tracker/config.json" ]; then args=(--resume "$HJ/tracker")
      else args=(--continue "${CONTINUE:-checkpoints/tracker}" --out "$HJ/tracker" --impl "${IMPL:-warp}"
                 ${DTYPE:+--dtype "$DTYPE"} ${TRACKER_FLAGS:-}); fi
      tl=$(( $(left) - ${RESERVE:-45} ))
      FT_PIDS=()
      for sib in ft ft2; do  # sibling runs beside it from the same start (FT_FLAGS, FT2_FLAGS: e.g. --generator ...)
        v=${sib^^}_FLAGS; flags=${!v:-}; m=${sib^^}_MEM
        [ -n "$flags" ] || continue
        if [ -f "$HJ/tracker_$sib/config.json" ]; then ft=(--resume "$HJ/tracker_$sib")
        else ft=(--continue "${CONTINUE:-checkpoints/tracker}" --out "$HJ/tracker_$sib" --impl "${IMPL:-warp}" $flags); fi
        XLA_PYTHON_CLIENT_MEM_FRACTION=${!m:-0.4} timeout $(( tl + 40 )) python3 -m train.tracker "${ft[@]}" \
          --iterations "${ITERS:-100000}" --time-limit "$tl" >> "$R/train_$sib.log" 2>&1 &
        FT_PIDS+=("$sib:$!")
      done
      XLA_PYTHON_CLIENT_MEM_FRACTION=${TRACKER_MEM:-0.75} timeout $(( tl + 40 )) python3 -m train.tracker \
        "${args[@]}" --iterations "${ITERS:-100000}" --time-limit "$tl" >> "$R/train.log" 2>&1
      echo "tracker rc=$?"; grep -v '^\s*$' "$R/train.log" | tail -n 4
      for sp in ${FT_PIDS[@]+"${FT_PIDS[@]}"}; do
        wait "${sp#*:}"; echo "tracker_${sp%%:*} rc=$?"; grep -v '^\s*$' "$R/train_${sp%%:*}.log" | tail -n 4
      done ;;
    baseline)
      # warp's CUDA graphs live outside JAX's pools: with 0.95 of an H100 in shares (4 GB left for 4 runs) two
      # of four runs failed creating theirs (2026-12-22); 7 GB left for 3 runs on an H200 worked. Refuse before
      # anything compiles unless the card keeps BASE_WARP_GB (default 2) per run + 2 GB outside the shares
      shares=0 n=0; for b in ${BASELINES:?set BASELINES}; do shares="$shares + $(base_mem "$b")"; n=$((n + 1)); done
      card_mib=$(nvidia-smi --query-gpu=memory.total --format=csv,noheader,nounits 2>/dev/null | head -n 1)
      if ! python3 -c "import sys; free = ${card_mib:-0} / 1024 * (1 - ($shares)); need = ${BASE_WARP_GB:-2} * $n + 2
print(f'baseline: {$n} runs, memory shares {($shares):.2f} leave {free:.1f} GB of the card outside them; warp needs {need:.0f} GB')
sys.exit(0 if free >= need else 1)"; then
        echo "baseline: refused (lower BASE_MEM / BASE_MEM_<name>, or set BASE_WARP_GB)"; continue
      fi
      tl=$(( $(left) - ${RESERVE:-45} )); pids=()
      for b in ${BASELINES:?set BASELINES}; do
        d="$HJ/tracker_$b"
        extra="BASE_ARGS_$b"; read -r -a extra <<< "${!extra:-}"  # e.g. BASE_ARGS_transformer="--grad-chunks 4"
        if [ -f "$d/config.json" ]; then a=(--resume "$d")  # its config.json already holds those flags
        elif [ -f "checkpoints/tracker_$b/learner.json" ] && [[ " ${BASE_FRESH:-} " != *" $b "* ]]; then
          a=(--continue "checkpoints/tracker_$b" --out "$d" ${extra[@]+"${extra[@]}"})
        else a=(--preset gpu --policy "$(base_policy "$b")" --motions data_cache/train_real.npz --impl "${IMPL:-warp}" --out "$d"
                ${extra[@]+"${extra[@]}"}); fi
        XLA_PYTHON_CLIENT_MEM_FRACTION=$(base_mem "$b") timeout $(( tl + 40 )) python3 -m train.tracker "${a[@]}" \
          --iterations "${BASE_ITERS:-643}" --time-limit "$tl" >> "$R/train_$b.log" 2>&1 &
        pids+=($!)
      done
      for pid in "${pids[@]}"; do wait "$pid"; echo "baseline rc=$?"; done
      for b in $BASELINES; do echo "$b:"; grep -v '^\s*$' "$R/train_$b.log" | tail -n 2; done ;;
    schedule)
      # issue #13 item 1: does a cheaper update learn as fast per wall-clock second? From-scratch gpu-preset runs,
      # one after the other on the whole card, each with an equal share of the time left (SCHEDULES: ';'-separated
      # name=FLAGS, e.g. "paper=;fast=--ppo-schedule 2,4 --dtype bfloat16"), into $HJ/tracker_sched_<name>,
      # same seed; a warm machine resumes them exactly (metrics.csv's wall_s goes on)
      IFS=';' read -r -a scheds <<< "${SCHEDULES:?set SCHEDULES}"; k=0
      for entry in "${scheds[@]}"; do
        name=${entry%%=*}; flags=${entry#*=}; d="$HJ/tracker_sched_$name"
        tl=$(( ($(left) - ${RESERVE:-45}) / (${#scheds[@]} - k) )); k=$((k + 1))
        if [ -f "$d/config.json" ]; then a=(--resume "$d")
        else a=(--preset gpu --motions data_cache/train_real.npz --impl "${IMPL:-warp}" --seed 0 --out "$d" $flags); fi
        timeout $(( tl + 40 )) python3 -m train.tracker "${a[@]}" --iterations 100000 --time-limit "$tl" \
          >> "$R/train_sched_$name.log" 2>&1
        echo "schedule $name rc=$?"; grep -v '^\s*$' "$R/train_sched_$name.log" | tail -n 2
      done ;;
    generator)
      timeout $(( $(left) - 20 )) python3 -m train.generator ${GEN_ARGS:?set GEN_ARGS} --no-progress \
        > "$R/generator.log" 2>&1
      echo "generator rc=$?"; tail -n 3 "$R/generator.log" ;;
    gen-bg)
      XLA_PYTHON_CLIENT_MEM_FRACTION=${GEN_MEM:-0.15} timeout "${GEN_LIMIT:-$(( $(left) - 40 ))}" \
        bash scripts/gpu_generators.sh > "$R/gen-bg.log" 2>&1 &
      GEN_PID=$!; echo "gen-bg started (pid $GEN_PID)" ;;
    mjx-push)
      mjx_push "$(( $(left) - 20 ))"; echo "mjx-push rc=$?"; tail -n 25 "$R/mjx_push.log" ;;
    model-tests)
      timeout $(( $(left) - 20 )) python3 -m pytest -q -p no:cacheprovider tests/test_robot.py tests/test_env.py \
        tests/test_eval_parity.py tests/test_warp.py > "$R/model-tests.log" 2>&1
      echo "model tests: rc=$?"; tail -n 3 "$R/model-tests.log" ;;
    mjx-push-bg)  # the same beside later stages (e.g. the tracker) on the same GPU, MJX_MEM memory share
      XLA_PYTHON_CLIENT_MEM_FRACTION=${MJX_MEM:-0.25} mjx_push "$(( $(left) - 40 ))" &
      MJX_PID=$!; echo "mjx-push started (pid $MJX_PID)" ;;
    fidelity)
      timeout $(( $(left) - 20 )) python3 -m eval.plan_fidelity ${FID_ARGS:?set FID_ARGS} > "$R/fidelity.log" 2>&1
      echo "fidelity rc=$?"; tail -n 5 "$R/fidelity.log" ;;
    *) echo "unknown stage $stage" ;;
  esac
done
