"""Raw MJX physics throughput (and the generator's lines) for `make bench`, whose entry point is
`train.bench` (it adds the env and PPO training, which live above the library). One JSON line each:
  python -m heracles_jax.bench --envs 4096 16384 --impl jax warp        # raw mjx.step only
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from heracles_jax import cli, robot, sim


def _time(fn: Callable, *args, repeats: int = 3) -> tuple[float, float, object]:
    """(compile+first-run seconds, best steady-state seconds, the first call's output) of a jitted fn."""
    t0 = time.perf_counter()
    result = jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t0)
    return first, best, result


def randomized_model(mx, key: jax.Array, num_envs: int):
    """Per-env floor friction and CoM offsets as a batched model (the DR fields the env randomizes)."""
    k1, k2 = jax.random.split(key)
    fr = jax.random.uniform(k1, (num_envs,), minval=0.3, maxval=1.6)
    friction = jnp.broadcast_to(mx.geom_friction, (num_envs, *mx.geom_friction.shape))
    friction = friction.at[:, :, 0].set(fr[:, None])
    ipos = mx.body_ipos + jax.random.uniform(k2, (num_envs, *mx.body_ipos.shape), minval=-0.02, maxval=0.02)
    bm = mx.tree_replace({"geom_friction": friction, "body_ipos": ipos})
    axes = jax.tree_util.tree_map(lambda _: None, mx).tree_replace({"geom_friction": 0, "body_ipos": 0})
    return bm, axes


def bench_raw(num_envs: int, impl: str, steps: int, dr: bool, seed: int = 0, graph_mode: str | None = None) -> dict:
    """Raw physics: the line of `raw_run` (its docstring)."""
    return raw_run(num_envs, impl, steps, dr, seed, graph_mode)[0]


def raw_run(num_envs: int, impl: str, steps: int, dr: bool, seed: int = 0, graph_mode: str | None = None,
            warp_options: dict | None = None) -> tuple[dict, np.ndarray]:
    """Raw physics: `steps` control steps (4 physics steps each) from the default pose (joints perturbed by
    0.1 rad), targets held; `graph_mode` / `warp_options` (warp only, `sim.put_model`) override mjx's
    CUDA-graph capture mode or MJX-warp options. The line also checks the physics: the root heights after the
    steps (the robots stand, ~0.73 m; a lost floor contact shows as a low minimum). Returns (line, the envs'
    final qpos), so that a caller can compare two settings from the same states."""
    m = robot.load_mj_model()
    s = robot.robot_spec(m)
    mx = sim.put_model(m, impl=impl, graph_mode=graph_mode, warp_options=warp_options)
    q0 = jnp.asarray(s.default_qpos, jnp.float32)
    key = jax.random.PRNGKey(seed)
    qs = jnp.tile(q0, (num_envs, 1)).at[:, 7:].add(0.1 * jax.random.normal(key, (num_envs, robot.NUM_JOINTS)))
    ctrl = qs[:, 7:]
    if dr:
        bm, axes = randomized_model(mx, key, num_envs)
    else:
        bm, axes = mx, None
    blank = sim.blank_data(m, impl, num_envs)
    data = jax.jit(jax.vmap(lambda m_, q: sim.make_data(m_, q, impl=impl, blank=blank), in_axes=(axes, 0)))(bm, qs)

    @jax.jit
    def run(d, bm):
        def one(m_, d_, c):
            return jax.lax.fori_loop(0, steps, lambda _, x: sim.control_step(m_, x, c), d_)

        return jax.vmap(one, in_axes=(axes, 0, 0))(bm, d, ctrl)

    first, best, final = _time(run, data, bm)
    qpos = np.asarray(final.qpos)
    rate = num_envs * steps / best
    out = dict(what="raw", impl=impl, envs=num_envs, dr=dr, control_steps_per_s=rate,
               physics_steps_per_s=4 * rate, compile_s=first - best,
               root_z_mean=float(qpos[:, 2].mean()), root_z_min=float(qpos[:, 2].min()))
    if graph_mode is not None:
        out["graph_mode"] = graph_mode
    if warp_options:
        out["warp_options"] = dict(warp_options)
    return out, qpos


def bench_generator(device: str, batch: int) -> None:
    """Print the generator's replan and training throughput lines (presets by device)."""
    from heracles_jax.generator import bench as gbench

    presets = ("small", "paper") if device == "cpu" else ("small", "gpu", "paper")
    rep = gbench.bench_replan(presets, batch_size=batch)
    for name in presets:
        print(json.dumps({"what": "generator_replan", "preset": name, **rep[name], "batch": batch,
                          "device": device}), flush=True)
    for name in presets[:2]:
        print(json.dumps({"what": "generator_train", **gbench.bench_train(name), "device": device}), flush=True)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--envs", type=int, nargs="+", default=[64])
    p.add_argument("--impl", nargs="+", default=["jax"], choices=sim.IMPLS)
    p.add_argument("--steps", type=int, default=10, help="control steps per timed call")
    p.add_argument("--dr", action="store_true", help="randomize friction and CoM")
    a = p.parse_args(argv)
    device = jax.devices()[0].device_kind
    for impl in a.impl:
        for n in a.envs:
            print(json.dumps({**bench_raw(n, impl, a.steps, a.dr), "device": device}), flush=True)


if __name__ == "__main__":
    sys.exit(cli.run(main))
