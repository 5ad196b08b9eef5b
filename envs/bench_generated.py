"""Env throughput with the generator in the loop: control steps/s of TrackingEnv and of GeneratorMixEnv at
several generator fractions, same batch, impl and corpus (zero actions, DR on; best of `rounds` interleaved
runs of `steps` steps).

    python -m envs.bench_generated --generator runs/dev14/gen_small_ct --envs 64 --fractions 0.25 1
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp

from envs.config import EnvConfig
from envs.generated import GeneratorMixConfig, make_env
from heracles_jax.motion import default_library, uniform_bin_probs


def make_runner(num_envs: int, impl: str, steps: int, mix: GeneratorMixConfig) -> tuple[Callable[[], None], float]:
    """(run: `steps` env steps of the batch, compile + first run seconds); mix.path "": TrackingEnv."""
    lib, _ = default_library()
    env, params = make_env(dataclasses.replace(EnvConfig.smoke(), impl=impl), num_envs, mix, lib)
    probs = uniform_bin_probs(lib)
    state = [jax.jit(env.reset)(jax.random.PRNGKey(0), probs, params)]
    act = jnp.zeros((num_envs, env.action_size))
    loop = jax.jit(lambda s, p: jax.lax.fori_loop(0, steps, lambda _, x: env.step(x, act, probs, p), s))

    def run() -> None:
        state[0] = jax.block_until_ready(loop(state[0], params))

    t0 = time.perf_counter()
    run()
    return run, time.perf_counter() - t0


def bench(num_envs: int, impl: str, steps: int, mixes: Sequence[GeneratorMixConfig], rounds: int = 5
          ) -> list[dict]:
    """Control steps/s of each env (best of `rounds`), the envs' runs interleaved so that a busy machine
    slows them alike."""
    runners = [make_runner(num_envs, impl, steps, m) for m in mixes]
    best = [float("inf")] * len(mixes)
    for _ in range(rounds):
        for i, (run, _) in enumerate(runners):
            t0 = time.perf_counter()
            run()
            best[i] = min(best[i], time.perf_counter() - t0)
    return [dict(what="env_generator_mix", impl=impl, envs=num_envs, fraction=m.fraction if m.enabled else 0.0,
                 generator=m.enabled, control_steps_per_s=num_envs * steps / b, compile_s=c - b,
                 ratio_to_tracking_env=best[0] / b) for m, b, (_, c) in zip(mixes, best, runners)]


def main(argv: Sequence[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--generator", required=True, help="generator run folder or generator.msgpack")
    p.add_argument("--envs", type=int, default=64)
    p.add_argument("--impl", choices=["jax", "warp"], default="jax")
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--fractions", type=float, nargs="+", default=[0.25, 1.0])
    p.add_argument("--rounds", type=int, default=5)
    a = p.parse_args(argv)
    mixes = [GeneratorMixConfig()] + [GeneratorMixConfig(path=a.generator, fraction=f) for f in a.fractions]
    for r in bench(a.envs, a.impl, a.steps, mixes, a.rounds):
        print(json.dumps(r), flush=True)


if __name__ == "__main__":
    main()
