"""Env throughput for `make bench`: control steps/s of TrackingEnv.step (zero actions, DR on) on the
synthetic corpus, for the same batch and impl as the raw-physics line."""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp

from envs.config import EnvConfig
from envs.tracking import TrackingEnv
from heracles_jax.motion import default_library, uniform_bin_probs


def bench_env(num_envs: int, impl: str, steps: int, dr: bool = True, lib=None) -> dict:
    cfg = dataclasses.replace(EnvConfig(impl=impl), randomization=dataclasses.replace(EnvConfig().randomization,
                                                                                      enabled=dr))
    if lib is None:
        lib, _ = default_library()
    env = TrackingEnv(cfg, num_envs)
    params = env.make_params(lib)
    probs = uniform_bin_probs(lib)
    state = jax.jit(env.reset)(jax.random.PRNGKey(0), probs, params)
    act = jnp.zeros((num_envs, env.action_size))

    @jax.jit
    def run(state, params):
        return jax.lax.fori_loop(0, steps, lambda _, s: env.step(s, act, probs, params), state)

    t0 = time.perf_counter()
    state = jax.block_until_ready(run(state, params))
    first = time.perf_counter() - t0
    best = float("inf")
    for _ in range(3):
        t0 = time.perf_counter()
        state = jax.block_until_ready(run(state, params))
        best = min(best, time.perf_counter() - t0)
    return dict(what="env", impl=impl, envs=num_envs, dr=dr, control_steps_per_s=num_envs * steps / best,
                compile_s=first - best, nonfinite_frac=float(state.metrics["nonfinite"].mean()))
