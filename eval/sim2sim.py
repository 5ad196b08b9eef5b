"""Sim-to-sim evaluation in CPU MuJoCo: `python -m eval.sim2sim` (`make eval`).

    python -m eval.sim2sim              # checkpoints/ (or smoke checkpoints) on the synthetic corpus
    python -m eval.sim2sim --motions data_cache/test_real.npz --out runs/eval_real
    python -m eval.sim2sim --method MLP=runs/mlp --method iFSQ=runs/ifsq \\
        --method Heracles=runs/ifsq+runs/gen --method "w/o warm start=runs/ifsq+runs/gen@warm_start=0" \\
        --baseline MLP --push-sweep 0.5 1 1.5 2 --video 2
    python -m eval.sim2sim --record 3 --out runs/eval   # then: python -m eval.replay runs/eval --list
    python -m eval.sim2sim --speed                  # wall time per second of motion, per method

Methods (see eval.policy): NAME=TRACKER[+GENERATOR][@key=value,...]; either part may be an exported graph,
`onnx:policy.onnx`, `onnx:generator.onnx` (eval.onnx_policy, onnxruntime). Without --method the checkpoints in
--checkpoints are used: tracker/policy.msgpack ("iFSQ", or "MLP" for an MLP tracker), the baselines
tracker_<policy>/policy.msgpack ("MLP", "Transformer", "VQ-VAE", "iFSQ BM", "iFSQ +H"),
generator/generator.msgpack ("Heracles" = tracker + generator; "Heracles gated" = the same with our gate,
generator only off the reference: `GATE`) and every generator_<tag>/generator.msgpack ("Heracles <tag>", e.g.
ablations; a folder with only the variant.json of `train.generator_variant --link` is its source with those
sampler settings). Without any, smoke checkpoints are trained first into runs/smoke_tracker
and runs/smoke_generator (reused when present) and the run says so. A --method whose checkpoint folder does
not exist is skipped with a note.

Writes into --out: results.md (tables shaped like the paper's Tab. 4/5/6, robustness and speed tables),
results.json, results.csv, robustness.png (with --push-sweep), videos/*.mp4 (with --video),
trajectories/*.npz + index.json (with --record: robot and reference qpos per frame, for eval.replay).
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is imported anywhere (headless rendering)
# JAX_PLATFORMS=cpu is set by main(), not on import: eval.mjx_eval (the GPU evaluator) imports this module

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import pathlib  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from collections.abc import Sequence  # noqa: E402

from eval import parallel, trajectories  # noqa: E402
from eval.policy import ONNX_PREFIX, MethodSpec, generator_file, is_onnx, parse_method, tracker_file  # noqa: E402
from eval.rollout import RolloutConfig  # noqa: E402
from eval.sets import PushConfig, add_protocol_args, build_sets, solver_note, stable_seed  # noqa: E402
from heracles_jax import cli  # noqa: E402
from heracles_jax.generator import io as generator_io  # noqa: E402

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]
SMOKE_TRACKER_ITERATIONS = 10
SMOKE_GENERATOR_STEPS = 400


# ---------------------------------------------------------------------------------------------------------
# methods


ROW_NAMES = {"ifsq": "iFSQ", "mlp": "MLP", "transformer": "Transformer", "vqvae": "VQ-VAE", "ifsq_bm": "iFSQ BM",
             "ifsq_h": "iFSQ +H"}  # train.tracker --policy -> the paper's Tab. 4 row


# The gate of the "Heracles gated" row (eval.heracles.GatedPlanner): root height error 0.1 m, root angle 0.3 rad.
# Set once, a priori (2026-12-14, when the gate was a diagnostic), never tuned on the held-out clips.
GATE = (("gate_height", 0.1), ("gate_tilt", 0.3))


def _policy_kind(path: pathlib.Path) -> str:
    side = path.with_name(path.name + ".json")
    try:
        return json.loads(side.read_text())["policy"]
    except (OSError, KeyError, ValueError):
        return "ifsq"


def default_methods(ckpt_dir: str | pathlib.Path, log=None) -> list[MethodSpec]:
    """Methods from a checkpoints folder (see the module docstring); [] when it has no tracker. A baseline
    folder still in training (a learner state, no deploy file) is left out with a note through `log`."""
    d = pathlib.Path(ckpt_dir)
    trk = d / "tracker" / "policy.msgpack"
    out: list[MethodSpec] = []
    for kind, row in ROW_NAMES.items():  # the trained baselines of Tab. 4, MLP first (the relative changes)
        if kind == "ifsq":  # the shipped tracker's row, below
            continue
        base = d / f"tracker_{kind}" / "policy.msgpack"
        if base.is_file():
            out.append(MethodSpec(row, str(base)))
        elif log is not None and (base.parent / "learner.json").is_file():
            log(f"note: row {row!r} left out: {_why_untrained(str(base.parent))}")
    if not trk.is_file():
        return out
    out.append(MethodSpec(ROW_NAMES.get(_policy_kind(trk), _policy_kind(trk)), str(trk)))
    gen = d / "generator" / "generator.msgpack"
    if gen.is_file():
        out.append(MethodSpec("Heracles", str(trk), str(gen)))
        out.append(MethodSpec("Heracles gated", str(trk), str(gen), GATE))
    for g in sorted(p for p in d.glob("generator_*") if p.is_dir()):
        name = f"Heracles {g.name.removeprefix('generator_')}"
        if (g / "generator.msgpack").is_file():
            out.append(MethodSpec(name, str(trk), str(g / "generator.msgpack")))
            continue
        with cli.bad_input(ValueError):
            link = generator_io.linked_source(g)  # variant.json alone: the source with its sampler settings
        if link is not None:
            out.append(MethodSpec(name, str(trk), str(link[0]), tuple(link[1].items())))
    return out


def train_smoke(runs_dir: str | pathlib.Path, tracker_iterations: int = SMOKE_TRACKER_ITERATIONS,
                generator_steps: int = SMOKE_GENERATOR_STEPS, log=print) -> list[MethodSpec]:
    """Smoke checkpoints (train.tracker / train.generator smoke presets on the synthetic corpus), reused
    when already present: [iFSQ, Heracles]."""
    runs = pathlib.Path(runs_dir)
    trk_dir, gen_dir = runs / "smoke_tracker", runs / "smoke_generator"
    trk, gen = trk_dir / "policy.msgpack", gen_dir / "generator.msgpack"
    if trk.is_file():
        log(f"using the smoke tracker in {trk_dir} (delete it to retrain)")
    else:
        from train import tracker as tt

        log(f"training a smoke tracker ({tracker_iterations} PPO iterations) into {trk_dir} ...")
        t0 = time.perf_counter()
        cfg = dataclasses.replace(tt.TrackerConfig.preset_config("smoke"), iterations=tracker_iterations)
        tt.train(cfg, trk_dir, quiet=True)
        log(f"  done in {time.perf_counter() - t0:.0f} s")
    if gen.is_file():
        log(f"using the smoke generator in {gen_dir} (delete it to retrain)")
    else:
        from heracles_jax.generator.config import GeneratorConfig
        from train import generator as tg

        log(f"training a smoke generator ({generator_steps} steps) into {gen_dir} ...")
        t0 = time.perf_counter()
        cfg = GeneratorConfig.smoke()
        cfg = cfg.replace(train=dataclasses.replace(cfg.train, steps=generator_steps))
        tg.run(cfg, tg.load_motions(None, cfg.fps), gen_dir, progress=False)
        log(f"  done in {time.perf_counter() - t0:.0f} s")
    return [MethodSpec("iFSQ", str(trk)), MethodSpec("Heracles", str(trk), str(gen))]


def _why_untrained(path: str) -> str | None:
    """Why a checkpoint given as a folder (no file suffix) has nothing to evaluate, or None: the folder does
    not exist (a baseline not trained yet), or it holds a learner state but no deploy file (one still in
    training, continued with --continue: its policy is written when it reaches its budget)."""
    p = pathlib.Path(path.removeprefix(ONNX_PREFIX))
    if p.suffix:
        return None
    if not p.exists():
        return f"checkpoint folder {p} does not exist"
    if (p / "learner.json").is_file() and not any((p / f).is_file() for f in ("policy.msgpack", "policy.onnx",
                                                                              "generator.msgpack")):
        return (f"checkpoint folder {p} holds a learner state but no deploy file (still in training; "
                f"`python -m train.export_policy {p}` writes one)")
    return None


def select_rows(methods: Sequence[MethodSpec], rows: Sequence[str] | None, where: str) -> list[MethodSpec]:
    """`--rows`: the named methods of `methods` (the checkpoints' default rows) in the given order; all when
    rows is None. An unknown name is an error listing the available rows of `where`."""
    if rows is None:
        return list(methods)
    by_name = {m.name: m for m in methods}
    unknown = [r for r in rows if r not in by_name]
    if unknown:
        raise SystemExit(f"error: --rows {', '.join(map(repr, unknown))}: not a row of {where} "
                         f"(rows: {', '.join(map(repr, by_name)) or 'none'})")
    return [by_name[r] for r in rows]


def skip_missing_folders(methods: Sequence[MethodSpec], log=print) -> list[MethodSpec]:
    """Methods whose tracker or generator folder does not exist, or holds only a learner state, are dropped
    with a printed note (issue #14: the README's table command names every baseline folder); a missing *file*
    stays an error."""
    kept = []
    for m in methods:
        why = [w for w in (_why_untrained(p) for p in (m.tracker, m.generator) if p) if w]
        if why:
            log(f"note: method {m.name!r} skipped: {why[0]}")
        else:
            kept.append(m)
    if methods and not kept:
        raise SystemExit("error: none of the --method checkpoint folders exists")
    return kept


def check_methods(methods: Sequence[MethodSpec], load: bool = True) -> None:
    """Duplicate names and missing files, then (`load`) each artifact is read here, in the main process, so a
    corrupt file is one clear error line instead of a traceback from a worker."""
    names = [m.name for m in methods]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise SystemExit(f"error: duplicate method names {dup}")
    for m in methods:
        if not tracker_file(m.tracker).is_file():
            raise SystemExit(f"error: method {m.name!r}: tracker {tracker_file(m.tracker)} not found")
        if m.generator:
            g = generator_file(m.generator)
            if not g.is_file():
                raise SystemExit(f"error: method {m.name!r}: generator {g} not found")
    if load:
        from eval.policy import load_generator, load_tracker

        for m in methods:
            with cli.bad_input((ValueError, OSError, KeyError, TypeError), prefix=f"method {m.name!r}: "):
                load_tracker(m.tracker)
                if m.generator:
                    load_generator(m.generator, m.sampler_overrides())


# ---------------------------------------------------------------------------------------------------------
# jobs


def make_jobs(methods: Sequence[MethodSpec], sets: dict, rollout: RolloutConfig, push_sweep: Sequence[float],
              push_set: str, push_interval: float, seed: int, video: int = 0,
              video_dir: pathlib.Path | None = None, record: int = 0,
              record_dir: pathlib.Path | None = None) -> list[parallel.Job]:
    """Every (set, clip, method) at push 0, then the sweep over push sizes on `push_set`. Seeds depend on
    (seed, set, clip, push) only, so every method meets the same pushes. The first `video` (`record`) clips
    of each set, unpushed, are rendered to mp4 (recorded to npz, eval.trajectories)."""
    jobs: list[parallel.Job] = []

    def add(set_name, clip, k, mag):
        push = PushConfig(magnitude=float(mag), interval_s=push_interval)
        s = stable_seed(seed, set_name, clip.name, float(mag))
        for m in methods:
            path = trj = None
            if video and mag == 0 and k < video and video_dir is not None:
                path = str(video_dir / f"{trajectories.file_stem(m.name, set_name, clip.name)}.mp4")
            if record and mag == 0 and k < record and record_dir is not None:
                trj = str(record_dir / f"{trajectories.file_stem(m.name, set_name, clip.name)}.npz")
            jobs.append(parallel.Job(len(jobs), m, set_name, clip, dataclasses.replace(rollout, push=push), s,
                                     video=path, trajectory=trj))

    for set_name, clips in sets.items():
        for k, clip in enumerate(clips):
            add(set_name, clip, k, 0.0)
    for mag in push_sweep:
        if mag > 0:
            for k, clip in enumerate(sets.get(push_set, [])):
                add(push_set, clip, k, mag)
    return jobs


# ---------------------------------------------------------------------------------------------------------
# main


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m eval.sim2sim", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    add_protocol_args(p)
    p.add_argument("--runs", default=str(REPO_ROOT / "runs"), help="where smoke checkpoints are trained")
    p.add_argument("--no-train", action="store_true", help="fail instead of training smoke checkpoints")
    p.add_argument("--smoke-iterations", type=int, default=SMOKE_TRACKER_ITERATIONS)
    p.add_argument("--smoke-generator-steps", type=int, default=SMOKE_GENERATOR_STEPS)
    p.add_argument("--workers", type=int, default=max(1, min(os.cpu_count() or 1, 8)),
                   help="parallel worker processes (spawn); 1 runs in this process")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--video", type=int, default=0, metavar="N", help="mp4 of the first N clips of each set")
    p.add_argument("--record", type=trajectories.parse_count, default=0, metavar="N|all",
                   help="save robot + reference qpos of the first N clips of each set (for eval.replay)")
    p.add_argument("--speed", action="store_true", help="only measure evaluation speed (s of motion per s)")
    p.add_argument("--speed-seconds", type=float, default=10.0)
    p.add_argument("--out", default=str(REPO_ROOT / "runs" / "eval"))
    p.add_argument("--quiet", action="store_true")
    return p


def given_methods(args: argparse.Namespace) -> tuple[list[MethodSpec], str]:
    """The methods of the protocol flags (eval.sim2sim and eval.mjx_eval): the --method specs, else the
    --checkpoints rows (--rows of them); ([], ...) when the checkpoints folder has no tracker."""
    if args.method:
        if args.rows is not None:
            raise SystemExit("error: --rows selects rows of --checkpoints; it does not combine with --method")
        with cli.bad_input(ValueError):
            methods, source = [parse_method(m) for m in args.method], "command line"
    else:
        methods = default_methods(args.checkpoints, log=print)
        methods = select_rows(methods, args.rows, args.checkpoints) if methods else []
        source = f"checkpoints in {args.checkpoints}"
    return with_solver(methods, args.solver), source


def with_solver(methods: Sequence[MethodSpec], solver) -> list[MethodSpec]:
    """`--solver I,LS`: every method evaluated with that Newton budget (() leaves each method's own)."""
    return [m.with_solver(solver) if solver else m for m in methods]


def resolve_methods(args: argparse.Namespace, log=print) -> tuple[list[MethodSpec], str]:
    methods, source = given_methods(args)
    if methods:
        return methods, source
    if args.no_train:
        raise SystemExit(f"error: no tracker in {args.checkpoints}/tracker/policy.msgpack (--no-train)")
    log(f"no shipped checkpoints in {args.checkpoints}: training SMOKE checkpoints (tiny, barely trained; "
        f"the numbers below only exercise the pipeline)")
    return with_solver(train_smoke(args.runs, args.smoke_iterations, args.smoke_generator_steps, log),
                       args.solver), f"smoke checkpoints trained into {args.runs}"


def speed(methods: Sequence[MethodSpec], sets: dict, seconds: float, seed: int, log=print) -> list[dict]:
    """Rollout wall time per second of motion, per method, in one single-threaded worker process
    (the longest clip of the first set, cut to `seconds`; no early stop, so every frame is simulated)."""
    clips = max((c for cl in sets.values() for c in cl), key=lambda c: c.length)
    n = min(clips.length, int(round(seconds * clips.fps)))
    clip = dataclasses.replace(clips, frames=clips.frames[:n], win=clips.win[:n])
    cfg = RolloutConfig(fall_seconds=float("inf"))
    jobs = [parallel.Job(i, m, "speed", clip, cfg, seed) for i, m in enumerate(methods)]
    res = parallel.run_jobs(jobs, workers=1, cache_dir=parallel.default_cache_dir(), spawn=True)
    rows = []
    for r in res:
        rt = r["sim_s"] / r["wall_s"]
        rows.append(dict(method=r["method"], sim_s=r["sim_s"], wall_s=r["wall_s"], realtime=rt,
                         wall_per_motion_s=r["wall_s"] / r["sim_s"], setup_s=r["setup_s"],
                         replans=r["replans"]))
        log(f"{r['method']:<20} {r['sim_s']:.1f} s of motion in {r['wall_s']:.2f} s: {rt:.1f}x real time "
            f"({1e3 * r['wall_s'] / r['sim_s']:.0f} ms per motion second; setup+compile "
            f"{r['setup_s']:.1f} s)")
    return rows


def _load_sets(args: argparse.Namespace, methods: list, source: str, log) -> tuple[dict, str]:
    """The evaluation sets of `args.motions` (or the synthetic corpus) -> (sets, corpus description)."""
    from heracles_jax.motion import load_motions

    with cli.bad_input(prefix="--motions: "):
        lib, meta = load_motions(list(args.motions) if args.motions else None)
    sweep = any(p > 0 for p in args.push_sweep)
    names = list(dict.fromkeys(list(args.sets) + ([args.push_set] if sweep else [])))
    sets = build_sets(lib, meta, names, args.max_seconds, args.hold_seconds, args.max_clips)
    corpus = ", ".join(args.motions) if args.motions else "synthetic default corpus"
    log(f"methods ({source}): " + "; ".join(
        f"{m.name} = {m.tracker}" + (f" + {m.generator}" if m.generator else "")
        + (" @" + ",".join(f"{k}={v}" for k, v in m.options) if m.options else "") for m in methods))
    log(f"motions: {corpus}; sets: " + ", ".join(f"{k} ({len(v)} clips, {sum(c.seconds for c in v):.0f} s)"
                                                 for k, v in sets.items()))
    return sets, corpus


def _write_report(args, out: pathlib.Path, methods: list, baseline: str, source: str, corpus: str,
                  sets: dict, jobs: list, results: list, wall: float, t_start: float, log) -> dict:
    """results.md / results.json (+ the trajectory index and the plan-fidelity section) -> their paths."""
    from eval import plan_fidelity, report  # plan_fidelity: open-loop fidelity of every generator (#12)

    motion_s = sum(j.clip.seconds for j in jobs)
    meta_info = dict(corpus=corpus, methods_source=source, seed=args.seed, workers=args.workers,
                     solver=list(args.solver),
                     sets={k: [c.name for c in v] for k, v in sets.items()}, push_sweep=list(args.push_sweep),
                     push_interval_s=args.push_interval, push_set=args.push_set,
                     fall_seconds=args.fall_seconds,
                     max_seconds=args.max_seconds, hold_seconds=args.hold_seconds, eval_wall_s=wall,
                     total_wall_s=time.perf_counter() - t_start,
                     method_specs=[dataclasses.asdict(m) for m in methods])
    header = (f"# Sim-to-sim evaluation (CPU MuJoCo)\n\nMethods from {source}; motions: {corpus}; seed "
              f"{args.seed}; {len(jobs)} rollouts, {motion_s:.0f} s of motion, {wall:.0f} s wall on "
              f"{args.workers} worker(s). Early stop after {args.fall_seconds:g} s continuously not "
              "completed." + solver_note(args.solver) + "\n")
    paths = report.write_all(out, results, [m.name for m in methods], baseline, meta_info, args.push_set,
                             header)
    if args.record:
        paths["trajectories"] = trajectories.write_index(out / trajectories.DIRNAME, [
            trajectories.index_entry(r, j.clip.length, j.clip.fps) for j, r in zip(jobs, results)
            if r.get("trajectory")])
    probed = [m for m in methods if not is_onnx(m.generator)]  # the probe runs the JAX generator's sampler
    fidelity = plan_fidelity.eval_section(probed, sets.get("full") or next(iter(sets.values())), args.seed,
                                          log=log)
    if fidelity:
        with paths["md"].open("a") as f:
            f.write("\n" + fidelity)
    return paths


def main(argv: Sequence[str] | None = None) -> int:
    os.environ.setdefault("JAX_PLATFORMS", "cpu")  # the policy runs on the host, one rollout per core
    args = build_parser().parse_args(argv)
    t_start = time.perf_counter()
    log = parallel.cli_start(args.quiet)
    methods, source = resolve_methods(args, log)
    methods = skip_missing_folders(methods, log)
    check_methods(methods)
    baseline = args.baseline or methods[0].name
    if baseline not in [m.name for m in methods]:
        raise SystemExit(f"error: --baseline {baseline!r} is not one of {[m.name for m in methods]}")
    sets, corpus = _load_sets(args, methods, source, log)
    out = pathlib.Path(args.out)
    if args.speed:
        rows = speed(methods, sets, args.speed_seconds, args.seed, log)
        out.mkdir(parents=True, exist_ok=True)
        (out / "speed.json").write_text(json.dumps(rows, indent=2))
        return 0
    rollout = RolloutConfig(fall_seconds=args.fall_seconds, seed=args.seed)
    jobs = make_jobs(methods, sets, rollout, args.push_sweep, args.push_set, args.push_interval, args.seed,
                     args.video, out / "videos", args.record, out / trajectories.DIRNAME)
    log(f"{len(jobs)} rollouts ({sum(j.clip.seconds for j in jobs):.0f} s of motion) on {args.workers} "
        "worker(s) ...")
    t0 = time.perf_counter()
    results = parallel.run_jobs(jobs, workers=args.workers, cache_dir=parallel.default_cache_dir(),
                                progress=None if args.quiet else parallel.print_progress)
    wall = time.perf_counter() - t0
    paths = _write_report(args, out, methods, baseline, source, corpus, sets, jobs, results, wall, t_start, log)
    if not args.quiet:
        print(paths["md"].read_text())
    log("wrote " + ", ".join(str(p) for p in paths.values()) +
        (f", {sum(1 for r in results if r.get('video'))} videos in {out / 'videos'}" if args.video else ""))
    log(f"total {time.perf_counter() - t_start:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(cli.run(main))
