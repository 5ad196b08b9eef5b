"""Training throughput for `make bench`: env steps/s of full PPO iterations (rollout + update)."""

from __future__ import annotations

import dataclasses
import time

import jax

from train import tracker


def bench_train(num_envs: int, impl: str, iterations: int = 3, preset: str = "gpu", motions=()) -> dict:
    cfg = tracker.TrackerConfig.preset_config(preset)
    cfg = dataclasses.replace(cfg, motions=tuple(motions), ppo=dataclasses.replace(cfg.ppo, num_envs=num_envs),
                              env=dataclasses.replace(cfg.env, impl=impl))
    _, _, init_fn, iteration_fn, _, _ = tracker.build(cfg)
    ts = init_fn(jax.random.PRNGKey(0))
    t0 = time.perf_counter()
    ts, m = iteration_fn(ts)
    jax.block_until_ready(m)
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(iterations):
        ts, m = iteration_fn(ts)
    jax.block_until_ready(m)
    dt = (time.perf_counter() - t0) / iterations
    steps = num_envs * cfg.ppo.rollout_len
    return dict(what="train", impl=impl, envs=num_envs, preset=preset, env_steps_per_s=steps / dt,
                iterations_per_s=1.0 / dt, compile_s=first - dt)
