"""Generator benchmarks (beside the tests, not inside them): replan latency at batch 1, batched replans/s,
training samples/s. Each function returns a plain dict; `python -m heracles_jax.generator.bench` prints
them as JSON.

Latency is wall time per jitted call, measured after a warm-up (compilation excluded), including the
host dispatch and the device->host wait; weights are a random (init) model, which costs the same as a
trained one.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import time
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from heracles_jax.generator import dataset as ds
from heracles_jax.generator import flow
from heracles_jax.generator.config import GeneratorConfig
from heracles_jax.generator.densify import RefFrames
from heracles_jax.generator.state import RobotState
from heracles_jax.generator.transformer import init_params, param_count


def _example(batch: int | None) -> tuple[RobotState, RefFrames]:
    spec_pose = np.zeros(29, np.float32)
    rs = RobotState(root_pos=jnp.array([0.0, 0.0, 0.75]), root_quat=jnp.array([1.0, 0.0, 0.0, 0.0]),
                    joint_pos=jnp.asarray(spec_pose))
    ref = RefFrames(root_pos=jnp.array([0.1, 0.0, 0.74]), root_quat=jnp.array([1.0, 0.0, 0.0, 0.0]),
                    joint_pos=jnp.asarray(spec_pose + 0.1), joint_vel=jnp.zeros(29),
                    root_linvel_b=jnp.array([0.5, 0.0, 0.0]), root_angvel_b=jnp.zeros(3))
    if batch is None:
        return rs, ref
    tile = lambda t: jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (batch,) + a.shape), t)  # noqa: E731
    return tile(rs), tile(ref)


def _timeit(fn, n_iter: int, warmup: int = 3) -> list[float]:
    for _ in range(warmup):
        jax.block_until_ready(fn())
    out = []
    for _ in range(n_iter):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        out.append(time.perf_counter() - t0)
    return out


def bench_replan(presets: Sequence[str] = ("smoke", "small"), batch_size: int = 1024, n_iter: int = 50,
                 state_dim: int = 38) -> dict[str, Any]:
    """Per preset: batch-1 replan latency (ms: median, p90, min) and batched replans/s at `batch_size`."""
    out: dict[str, Any] = {"device": str(jax.devices()[0]), "batch_size": batch_size}
    for name in presets:
        cfg = GeneratorConfig.preset(name, state_dim)
        params = init_params(cfg, jax.random.PRNGKey(0))
        stats = ds.NormStats.identity(cfg)
        rs, ref = _example(None)
        key = jax.random.PRNGKey(1)
        t1 = _timeit(lambda: flow.replan(params, stats, cfg, rs, ref, key), n_iter)  # noqa: B023
        rsb, refb = _example(batch_size)
        keys = jax.random.split(key, batch_size)
        tb = _timeit(lambda: flow.replan_batch(params, stats, cfg, rsb, refb, keys),  # noqa: B023
                     max(3, n_iter // 10))
        out[name] = {
            "params": param_count(cfg),
            "latency_ms_median": 1e3 * statistics.median(t1),
            "latency_ms_p90": 1e3 * float(np.percentile(t1, 90)),
            "latency_ms_min": 1e3 * min(t1),
            "batched_replans_per_s": batch_size / statistics.median(tb),
        }
    return out


def bench_train(preset: str = "small", batch_size: int | None = None, n_steps: int = 20,
                state_dim: int = 38) -> dict[str, Any]:
    """Training throughput (samples/s) of one jitted n_steps chunk on a toy corpus (kinematic weights off:
    they are precomputed, so they do not change the step cost)."""
    cfg = GeneratorConfig.preset(preset, state_dim)
    t = dataclasses.replace(cfg.train, steps=10 * n_steps,
                            batch_size=batch_size if batch_size else cfg.train.batch_size)
    cfg = cfg.replace(train=t, data=dataclasses.replace(cfg.data, kin_weighting=False))
    data, _, _ = ds.build_dataset(ds.toy_motion(num_clips=4, seconds=8.0), cfg)
    stats = ds.compute_stats(data, jax.random.PRNGKey(0), cfg)
    opt = flow.make_optimizer(cfg.train, t.steps)
    state = flow.init_train_state(cfg, opt, 0)
    chunk = flow.make_train_chunk(cfg, opt, n_steps, t.steps)
    state, _ = chunk(state, data, stats)  # compile + warm up
    jax.block_until_ready(state)
    times = []
    for _ in range(3):
        t0 = time.perf_counter()
        state, m = chunk(state, data, stats)
        jax.block_until_ready(m["loss"])
        times.append(time.perf_counter() - t0)
    dt = statistics.median(times)
    return {"device": str(jax.devices()[0]), "preset": preset, "batch_size": t.batch_size,
            "params": param_count(cfg), "step_ms": 1e3 * dt / n_steps,
            "samples_per_s": n_steps * t.batch_size / dt}


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m heracles_jax.generator.bench")
    p.add_argument("--presets", nargs="*", default=["smoke", "small"])
    p.add_argument("--batch-size", type=int, default=1024, help="batched replan size")
    p.add_argument("--train-preset", default="small")
    p.add_argument("--iters", type=int, default=50)
    a = p.parse_args(argv)
    res = {"replan": bench_replan(a.presets, a.batch_size, a.iters), "train": bench_train(a.train_preset)}
    print(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
