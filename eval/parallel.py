"""Evaluation jobs (one clip × method × set × push) and their execution, in-process or in spawned worker
processes (`multiprocessing` with spawn; each worker loads a method once and reuses its compiled
functions for all its clips). Every job carries its own seed, so results do not depend on which worker
ran it or in which order: a run is deterministic for a seed.
"""

from __future__ import annotations

import dataclasses
import multiprocessing as mp
import os
import pathlib
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any

from eval.policy import MethodSpec
from eval.rollout import RolloutConfig
from eval.sets import ClipRef

ARRAY_KEYS = ("errors", "qpos", "windows")
REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]


@dataclasses.dataclass(frozen=True)
class Job:
    index: int
    method: MethodSpec
    set_name: str
    clip: ClipRef
    rollout: RolloutConfig
    seed: int
    video: str | None = None  # mp4 path to render this rollout to
    trajectory: str | None = None  # npz path to record this rollout to (eval.trajectories)
    keep_arrays: bool = False  # return the per-frame arrays (tests)


class Session:
    """Loaded methods of one process: MethodSpec -> Runner (built on first use; methods with the same
    tracker and solver budget share its compiled step functions)."""

    def __init__(self) -> None:
        self.runners: dict[MethodSpec, Any] = {}
        self.trackers: dict[str, Any] = {}  # tracker path -> its plain Runner
        self.setup_s: dict[str, float] = {}

    def runner(self, spec: MethodSpec, clip: ClipRef):
        if spec not in self.runners:
            from eval import heracles as hz
            from eval import policy
            from eval.rollout import Runner

            t0 = time.perf_counter()
            key = policy.tracker_key(spec)
            if key not in self.trackers:
                self.trackers[key] = Runner(policy.load_tracker(spec.tracker, spec.solver()))
            base = self.trackers[key]
            if spec.generator:
                gen = policy.load_generator(spec.generator, spec.sampler_overrides())
                planner = hz.Planner(gen, base.observer, lookahead=spec.option("lookahead"))
                if spec.gate() is not None:
                    planner = hz.GatedPlanner(planner, base.observer, *spec.gate())
                r = Runner(base.tracker, planner, share=base)
            else:
                r = base
            r.warmup(clip)
            self.runners[spec] = r
            self.setup_s[spec.name] = time.perf_counter() - t0
        return self.runners[spec]

    def run(self, job: Job) -> dict[str, Any]:
        r = self.runner(job.method, job.clip)
        cfg = job.rollout
        if job.method.option("replan_every") is not None:
            cfg = dataclasses.replace(cfg, replan_every=int(job.method.option("replan_every")))
        if job.video or job.trajectory:
            cfg = dataclasses.replace(cfg, record=True)
        res = r.run(job.clip, cfg, seed=job.seed)
        if job.trajectory:
            from eval import trajectories

            trajectories.save_rollout(job.trajectory, res, job.clip, job.method.name, job.set_name)
            res["trajectory"] = job.trajectory
        if job.video:
            from eval import video

            video.render_rollout(r.model, res["qpos"], job.clip, job.video)
            res["video"] = job.video
        if not job.keep_arrays:
            for k in ARRAY_KEYS:
                res.pop(k, None)
        res.update(index=job.index, method=job.method.name, set=job.set_name, push=job.rollout.push.magnitude,
                   setup_s=self.setup_s.get(job.method.name, 0.0), pid=os.getpid())
        return res


_SESSION: Session | None = None  # one per worker process (created by the pool initializer)


def _init_worker(cache_dir: str | None) -> None:
    global _SESSION
    import jax

    if cache_dir:
        jax.config.update("jax_compilation_cache_dir", cache_dir)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    _SESSION = Session()


def _run_in_worker(item: tuple[int, Job]) -> tuple[int, dict[str, Any]]:
    assert _SESSION is not None, "worker not initialized"
    return item[0], _SESSION.run(item[1])


def worker_env() -> dict[str, str]:
    """The worker processes' environment: CPU JAX with one compute thread per worker (workers = cores, and
    the per-step programs are tiny), after the caller's own XLA flags (the workers compile as it does)."""
    flags = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
    return {"JAX_PLATFORMS": "cpu", "XLA_FLAGS": f"{os.environ.get('XLA_FLAGS', '')} {flags}".strip(),
            "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}


def run_jobs(jobs: Sequence[Job], workers: int = 1, cache_dir: str | None = None,
             progress: Callable[[int, int, dict], None] | None = None,
             session: Session | None = None, spawn: bool = False) -> list[dict[str, Any]]:
    """Run all jobs; results in job order. workers <= 1 runs in this process (reusing `session`) unless
    `spawn` (then in worker processes with the single-threaded worker settings)."""
    order = sorted(range(len(jobs)), key=lambda i: -jobs[i].clip.length)  # longest first: better balance
    results: list[dict[str, Any] | None] = [None] * len(jobs)
    done = 0
    if (workers <= 1 or len(jobs) <= 1) and not spawn:
        s = Session() if session is None else session
        for i in order:
            results[i] = s.run(jobs[i])
            done += 1
            if progress:
                progress(done, len(jobs), results[i])
        return results  # type: ignore[return-value]
    ctx = mp.get_context("spawn")
    env = worker_env()
    saved = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    try:
        n = max(1, min(workers, len(jobs)))
        with ctx.Pool(n, initializer=_init_worker, initargs=(cache_dir,)) as pool:
            for i, res in pool.imap_unordered(_run_in_worker, [(i, jobs[i]) for i in order], chunksize=1):
                results[i] = res
                done += 1
                if progress:
                    progress(done, len(jobs), res)
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    return results  # type: ignore[return-value]


def default_cache_dir() -> str:
    return str(REPO_ROOT / ".cache" / "jax")


def cli_start(quiet: bool):
    """The evaluators' common start: JAX's persistent compile cache on, and the log function."""
    import jax

    jax.config.update("jax_compilation_cache_dir", default_cache_dir())
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    return (lambda *a, **k: None) if quiet else (lambda *a, **k: print(*a, **k, flush=True))


def print_progress(done: int, total: int, res: dict) -> None:
    status = "fell" if res.get("stopped") else "ok"
    speed = res["sim_s"] / max(res["wall_s"], 1e-9)
    print(f"[{done:>4}/{total}] {res['method']:<16} {res['set']:<14} push {res['push']:<4g} "
          f"{res['clip']:<28} CR {100 * res['cr']:5.1f}%  {status:<4} {speed:6.1f}x real time",
          file=sys.stderr, flush=True)
