"""Evaluation in MJX: `python -m eval.mjx_eval`, the CPU evaluator's protocol (`eval.sim2sim`) with many
rollouts at once as envs of `envs.tracking.TrackingEnv` (the batched loop: `eval.mjx_rollout`).

    python -m eval.mjx_eval --method iFSQ=checkpoints/tracker/policy.msgpack --envs 64
    python -m eval.mjx_eval --method iFSQ=checkpoints/tracker/policy.msgpack \\
        --method Heracles=checkpoints/tracker/policy.msgpack+checkpoints/generator \\
        --motions data_cache/test_real.npz --impl warp --envs 16384 --sets full \\
        --push-sweep 0 0.25 0.5 0.75 1 1.25 1.5 1.75 2 --push-repeats 16 --out runs/mjx_push

Same as the CPU evaluator: the sets (`eval.sets.build_sets`: full / discretized / fall_recovery windows),
the metrics (`heracles_jax.metrics`: CR with root height error < 0.3 m and orientation error < 1.2 rad,
E_joint, E_height, E_ori, E_linvel), the early stop (2 s continuously failed; the rest count as failed),
the push protocol and seeds (`PushConfig.kicks` with `stable_seed(seed, set, clip, push)`: a random
horizontal direction per push, every `--push-interval` s), methods (`NAME=TRACKER[+GEN][@k=v]`), and the
tables / JSON / CSV / robustness PNG (`eval.report.write_all`). Domain randomization and observation noise
are off, as in the CPU evaluator. `--push-repeats R` rolls every window of the push set out R times per
push size (repeat 0 uses the CPU evaluator's seed, repeat r > 0 seed `stable_seed(..., r)`), so a
magnitude gets R × (pushes per window) × windows random pushes. Wall time per rollout in the tables is
the batch's wall time divided by its rollouts (throughput, compile excluded); results.json's
`meta.throughput` gives env steps/s per method.
"""

from __future__ import annotations

# No JAX_PLATFORMS default here (unlike the CPU evaluator's modules): this evaluator is the GPU one, and JAX's
# own choice (the GPU where there is one) is what it needs. Until 2026-12-19 it forced the CPU, so on the GPU
# machine `mjx-push` ran MJX-warp on the host and timed out.
import argparse
import dataclasses
import pathlib
import sys
import time
from collections.abc import Sequence
from typing import Any, NamedTuple

from eval.policy import MethodSpec
from eval.sets import ClipRef, PushConfig, add_protocol_args, solver_note, stable_seed
from heracles_jax import cli, metrics

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]
SPEED = ("Evaluation speed (MJX batch throughput: batch wall time shared by its rollouts, compile excluded)",
         "× real time (whole batch)")


@dataclasses.dataclass(frozen=True)
class MJXEvalConfig:
    impl: str = "jax"  # MJX backend: "jax" | "warp"
    num_envs: int = 64  # rollouts per batch
    chunk_steps: int = 50  # control steps per jitted call (the host checks for early stops between calls)
    fall_seconds: float = 2.0
    seed: int = 0
    push_sweep: tuple[float, ...] = ()
    push_set: str = "full"
    push_interval: float = 2.0
    push_repeats: int = 1


@dataclasses.dataclass(frozen=True)
class Job:
    set_name: str
    clip: ClipRef
    clip_index: int  # into the evaluation library (every set's clips, in order)
    push: float
    repeat: int
    seed: int


def all_clips(sets: dict[str, list[ClipRef]]) -> tuple[list[ClipRef], dict[str, int]]:
    """Every set's clips in one list (one library: one compile) and each set's offset into it."""
    clips, offsets = [], {}
    for name, cl in sets.items():
        offsets[name] = len(clips)
        clips.extend(cl)
    return clips, offsets


def make_jobs(sets: dict[str, list[ClipRef]], cfg: MJXEvalConfig) -> list[Job]:
    """Every (set, clip) at push 0, then the sweep on `push_set` (`push_repeats` seeds per clip and size);
    seeds as eval.sim2sim.make_jobs."""
    _, off = all_clips(sets)
    jobs = []
    for name, clips in sets.items():
        for k, c in enumerate(clips):
            jobs.append(Job(name, c, off[name] + k, 0.0, 0, stable_seed(cfg.seed, name, c.name, 0.0)))
    for mag in cfg.push_sweep:
        if mag <= 0:
            continue
        for k, c in enumerate(sets.get(cfg.push_set, [])):
            for r in range(cfg.push_repeats):
                parts = (cfg.seed, cfg.push_set, c.name, float(mag)) + ((r,) if r else ())
                jobs.append(Job(cfg.push_set, c, off[cfg.push_set] + k, float(mag), r, stable_seed(*parts)))
    return jobs


def _runner(method: MethodSpec, cfg: MJXEvalConfig, trackers: dict[str, Any]):
    from eval import mjx_rollout, policy

    key = policy.tracker_key(method)
    if key not in trackers:
        trackers[key] = policy.load_tracker(method.tracker, method.solver())
    gen = policy.load_generator(method.generator, method.sampler_overrides()) if method.generator else None
    return mjx_rollout.BatchRunner(trackers[key], cfg.num_envs, cfg.impl, gen,
                                   replan_every=int(method.option("replan_every", 2)),
                                   lookahead=method.option("lookahead"), chunk_steps=cfg.chunk_steps,
                                   gate=method.gate())


def _result(job: Job, err, sim: int, stopped: bool, unstable: bool, kicks: dict, runner, wall: float,
            keep_arrays: bool) -> dict[str, Any]:
    n = int(sim)
    e = {k: err[:n, i].astype(float) for i, k in enumerate(metrics.ERROR_KEYS)}
    e["completed"] = err[:n, 4] > 0.5
    n_exec = runner.replan_every
    res = dict(metrics.summarize(e, job.clip.length), clip=job.clip.name, category=job.clip.category,
               simulated=n, stopped=bool(stopped), unstable=bool(unstable),
               pushes=sum(1 for s in kicks if s < n),
               replans=-(-n // n_exec) if runner.generator is not None else 0, wall_s=wall,
               sim_s=n / job.clip.fps, set=job.set_name, push=job.push, repeat=job.repeat, seed=job.seed)
    if keep_arrays:
        res["errors"] = err[:n].astype("float32")
    return res


def evaluate_method(method: MethodSpec, sets: dict[str, list[ClipRef]], jobs: Sequence[Job],
                    cfg: MJXEvalConfig, trackers: dict[str, Any] | None = None, runner=None,
                    keep_arrays: bool = False, log=print) -> tuple[list[dict], dict]:
    """All jobs of one method in batches of cfg.num_envs: (clip results, throughput info)."""
    from eval import mjx_rollout

    t0 = time.perf_counter()
    runner = runner or _runner(method, cfg, {} if trackers is None else trackers)
    clips, _ = all_clips(sets)
    params = runner.env.make_params(mjx_rollout.library_from_refs(clips))
    fall = mjx_rollout.fall_frames(cfg.fall_seconds, clips[0].fps)
    push = {m: PushConfig(magnitude=m, interval_s=cfg.push_interval) for m in {j.push for j in jobs}}
    out, wall_run, steps, compile_s = [], 0.0, 0, 0.0
    N = runner.num_envs
    order = sorted(range(len(jobs)), key=lambda i: -jobs[i].clip.length)  # similar lengths share a batch
    for b0 in range(0, len(jobs), N):
        chunk = [jobs[i] for i in order[b0: b0 + N]]
        kicks = [push[j.push].kicks(j.clip.length, runner.control_dt, j.seed) for j in chunk]
        env_jobs = [mjx_rollout.EnvJob(j.clip_index, j.seed, k) for j, k in zip(chunk, kicks)]
        batch = runner.make_batch(params.lib, env_jobs)
        if b0 == 0:  # compile (reset + chunk) outside the timed runs
            compile_s = runner.warmup(params, batch)
            log(f"  {method.name}: compiled in {compile_s:.0f} s")
        tb = time.perf_counter()
        err, sim, stopped, unstable = runner.run(params, batch, fall, log=log)
        dt = time.perf_counter() - tb
        wall_run += dt
        steps += N * (err.shape[0] - 1)
        for i, j in enumerate(chunk):
            out.append(_result(j, err[:, i], sim[i], stopped[i], unstable[i], kicks[i], runner,
                               dt / len(chunk), keep_arrays))
        log(f"  {method.name}: {min(b0 + N, len(jobs))}/{len(jobs)} rollouts ({dt:.1f} s, "
            f"{N * (err.shape[0] - 1) / dt:.0f} env steps/s)")
    out = [r for _, r in sorted(zip(order, out), key=lambda x: x[0])]  # back in job order
    for r in out:
        r["method"] = method.name
        r["setup_s"] = compile_s
    useful = sum(r["simulated"] for r in out)
    info = dict(env_steps=steps, useful_steps=useful, run_wall_s=wall_run, compile_s=compile_s,
                env_steps_per_s=steps / wall_run if wall_run else float("nan"),
                useful_steps_per_s=useful / wall_run if wall_run else float("nan"),
                total_s=time.perf_counter() - t0, num_envs=N, impl=cfg.impl)
    return out, info



# ---------------------------------------------------------------------------------------------------------
# CLI


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m eval.mjx_eval", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    add_protocol_args(p, sweep_help="push sizes (m/s) for the CR-vs-push curve")
    p.add_argument("--push-repeats", type=int, default=1,
                   help="rollouts per push-set window and push size (each with its own push directions)")
    p.add_argument("--envs", type=int, default=64, help="rollouts per batch (MJX envs)")
    p.add_argument("--impl", default="jax", choices=("jax", "warp"), help="MJX backend")
    p.add_argument("--chunk-steps", type=int, default=50, help="control steps per jitted call")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=str(REPO_ROOT / "runs" / "mjx_eval"))
    p.add_argument("--quiet", action="store_true")
    return p


def _methods(args: argparse.Namespace) -> tuple[list[MethodSpec], str]:
    from eval import sim2sim

    methods, source = sim2sim.given_methods(args)
    if not methods:
        raise SystemExit(f"error: no tracker in {args.checkpoints}/tracker/policy.msgpack (use --method)")
    methods = sim2sim.skip_missing_folders(methods)
    sim2sim.check_methods(methods)
    return methods, source


class RunInfo(NamedTuple):
    """What the report needs besides the results: the parsed CLI and the run's layout."""
    args: argparse.Namespace
    jobs: list
    sets: dict
    source: str
    corpus: str
    methods: list
    t_start: float
    sweep: tuple


def _write(run: RunInfo, results: list[dict], names: list[str], baseline: str, throughput: dict,
           wall: float) -> dict:
    """The report of the methods evaluated so far (`names`), as `eval.report.write_all` writes it."""
    from eval import report

    args, jobs, sets, source, corpus, methods, t_start, sweep = run

    pushes = {str(p): sum(r["pushes"] for r in results if r["push"] == p and r["method"] == names[0])
              for p in sorted({j.push for j in jobs})}
    meta_info = dict(evaluator="mjx", impl=args.impl, num_envs=args.envs, corpus=corpus, methods_source=source,
                     solver=list(args.solver),
                     seed=args.seed, sets={k: [c.name for c in v] for k, v in sets.items()},
                     push_sweep=list(sweep), push_repeats=args.push_repeats, push_interval_s=args.push_interval,
                     push_set=args.push_set, pushes_per_magnitude=pushes, fall_seconds=args.fall_seconds,
                     max_seconds=args.max_seconds, hold_seconds=args.hold_seconds, eval_wall_s=wall,
                     total_wall_s=time.perf_counter() - t_start, throughput=throughput,
                     methods_done=list(names), method_specs=[dataclasses.asdict(m) for m in methods])
    partial = "" if len(names) == len(methods) else (
        f" **Partial: {len(names)} of {len(methods)} methods** ({', '.join(names)}).")
    header = (f"# Evaluation in MJX (impl {args.impl}, {args.envs} envs per batch)\n\nMethods from {source}; "
              f"motions: {corpus}; seed {args.seed}; {len(jobs)} rollouts per method, {wall:.0f} s wall "
              f"(compile included). Early stop after {args.fall_seconds:g} s continuously not completed. "
              f"Pushes per magnitude ({names[0]}): "
              + ", ".join(f"{p} m/s: {n}" for p, n in pushes.items()) + "." + solver_note(args.solver)
              + partial + "\n")
    return report.write_all(args.out, results, list(names), baseline, meta_info, push_set=args.push_set,
                            header=header, speed=SPEED)


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    t_start = time.perf_counter()
    from eval import parallel
    from eval.sets import build_sets
    from heracles_jax.motion import load_motions

    log = parallel.cli_start(args.quiet)
    if args.envs < 1 or args.push_repeats < 1 or args.chunk_steps < 1:
        raise SystemExit("error: --envs, --push-repeats and --chunk-steps must be >= 1")
    methods, source = _methods(args)
    baseline = args.baseline or methods[0].name
    if baseline not in [m.name for m in methods]:
        raise SystemExit(f"error: --baseline {baseline!r} is not one of {[m.name for m in methods]}")
    with cli.bad_input(prefix="--motions: "):
        lib, meta = load_motions(list(args.motions) if args.motions else None)
    sweep = tuple(float(p) for p in args.push_sweep)
    names = list(dict.fromkeys(list(args.sets) + ([args.push_set] if any(p > 0 for p in sweep) else [])))
    sets = {k: v for k, v in build_sets(lib, meta, names, args.max_seconds, args.hold_seconds,
                                        args.max_clips).items() if v}
    cfg = MJXEvalConfig(impl=args.impl, num_envs=args.envs, chunk_steps=args.chunk_steps,
                        fall_seconds=args.fall_seconds, seed=args.seed, push_sweep=sweep, push_set=args.push_set,
                        push_interval=args.push_interval, push_repeats=args.push_repeats)
    jobs = make_jobs(sets, cfg)
    corpus = ", ".join(args.motions) if args.motions else "synthetic default corpus"
    log(f"methods ({source}): " + "; ".join(
        f"{m.name} = {m.tracker}" + (f" + {m.generator}" if m.generator else "") for m in methods))
    log(f"motions: {corpus}; sets: " + ", ".join(f"{k} ({len(v)} clips, {sum(c.seconds for c in v):.0f} s)"
                                                 for k, v in sets.items()))
    log(f"{len(jobs)} rollouts per method in batches of {args.envs} (MJX impl {args.impl}) ...")
    run = RunInfo(args, jobs, sets, source, corpus, methods, t_start, sweep)
    results, throughput, trackers = [], {}, {}
    t0 = time.perf_counter()
    for k, m in enumerate(methods):
        res, info = evaluate_method(m, sets, jobs, cfg, trackers, log=log)
        results.extend(res)
        throughput[m.name] = info
        done = [x.name for x in methods[: k + 1]]
        # written after every method: a run cut short (a GPU call's time limit) keeps the methods it finished
        paths = _write(run, results, done, baseline if baseline in done else done[0], throughput,
                       time.perf_counter() - t0)
        if k + 1 < len(methods):
            log(f"wrote {paths['md']} ({len(done)}/{len(methods)} methods)")
    if not args.quiet:
        print(paths["md"].read_text())
    log("wrote " + ", ".join(str(p) for p in paths.values()))
    return 0


if __name__ == "__main__":
    sys.exit(cli.run(main))
