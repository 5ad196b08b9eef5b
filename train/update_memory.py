"""What one PPO minibatch's loss-and-gradient program needs in memory and arithmetic, per policy, matmul
dtype and micro-batch count.

    python -m train.update_memory --policy transformer mlp vqvae ifsq --grad-chunks 1 4 8 --envs 16384
    python -m train.update_memory --policy transformer ifsq mlp --dtype float32 bfloat16 --grad-chunks 1

XLA's compile-time memory analysis (`Compiled.memory_analysis()`, nothing is allocated or run) of
`ppo_phases.minibatch_grads` inside the trainer's shard_map, at the preset's networks and the minibatch of
`--envs` envs (envs · rollout_len / num_minibatches samples). It answers "will this policy's update fit in a
memory share?" on any machine, the CPU included: the temp bytes are the backward pass's live activations,
which `--grad-chunks` divides (README Results, "The Transformer's memory"). The GPU's buffers differ a little
(its fusions differ); the ratio between policies and chunk counts carries over.

Beside the memory, each row gives the program's FLOPs per sample (XLA's cost analysis before the backend's
passes: the same count on every backend, jax-ml/jax#22249) and the bytes its compiled form reads and writes
per sample on this backend. Their ratio (FLOP per byte) says whether a policy's update is bound by the
matmuls or by memory traffic: far below a GPU's ~150-300 FLOP/byte, the bytes set its time.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from collections.abc import Sequence

import jax
import jax.numpy as jnp
from jax.sharding import Mesh
from jax.sharding import PartitionSpec as P

from envs.generated import make_env
from heracles_jax import cli, networks
from heracles_jax.motion import default_library
from train import ppo, ppo_phases
from train.tracker_config import TrackerConfig
from train.tracker_policies import POLICIES, make_aux_loss


def _minibatch_like(obs: dict, action_dim: int, n: int) -> dict:
    """Abstract minibatch of `n` samples: the observations' shapes and the stored rollout fields."""
    f32 = lambda *s: jax.ShapeDtypeStruct((n,) + s, jnp.float32)  # noqa: E731
    return dict(obs={k: jax.ShapeDtypeStruct((n,) + v.shape[1:], v.dtype) for k, v in obs.items()},
                action=f32(action_dim), log_prob=f32(), mean=f32(action_dim), log_std=f32(action_dim),
                values=f32(), advantages=f32(), returns=f32(), mask=f32())


def update_memory(policy: str, grad_chunks: Sequence[int], num_envs: int, preset: str = "gpu",
                  dtype: str = "float32") -> list[dict]:
    """Per micro-batch count, the bytes of one minibatch's gradient program (temp = live intermediates,
    args = params + minibatch) and its cost per sample (FLOPs, bytes accessed). The trainer's own
    `ppo._parts` sizes the minibatch and refuses a K that does not divide it; `dtype` is the matmul dtype
    (TrackerNetConfig.dtype)."""
    cfg = TrackerConfig.preset_config(preset, policy)
    cfg = dataclasses.replace(cfg, net=dataclasses.replace(cfg.net, dtype=dtype))
    lib, _ = default_library()
    # abstract shapes only (impl jax: the same observations as warp, and no warp-lang needed)
    env, params = make_env(dataclasses.replace(cfg.env, impl="jax"), num_envs, cfg.generator, lib)
    actor, critic = networks.make_tracker_networks(cfg.net)
    parts = {k: ppo._parts(env, actor, critic, dataclasses.replace(cfg.ppo, num_envs=num_envs, grad_chunks=k),
                           make_aux_loss(cfg), cfg.sampler, 1) for k in grad_chunks}
    obs = jax.eval_shape(env.reset, jax.random.PRNGKey(0), jnp.ones(env.num_bins) / env.num_bins, params).obs
    two = jax.tree.map(lambda s: jnp.zeros((2,) + s.shape[1:], s.dtype), obs)
    ap, cp = actor.init(jax.random.PRNGKey(1), two), critic.init(jax.random.PRNGKey(2), two)
    mesh, rows = Mesh(jax.devices()[:1], (ppo_phases.AXIS,)), []
    for k, pk in parts.items():
        fn = jax.shard_map(lambda a, c, b, pk=pk: ppo_phases.minibatch_grads(pk, a, c, b), mesh=mesh,
                           in_specs=(P(), P(), P()), out_specs=P(), check_vma=False)
        batch = _minibatch_like(obs, cfg.net.action_dim, pk.mb_size)
        lowered = jax.jit(fn).lower(ap, cp, batch)
        compiled = lowered.compile()
        mem, cost = compiled.memory_analysis(), ppo.xla_cost(lowered, compiled, trips=k)
        rows.append(dict(policy=policy, preset=preset, dtype=dtype, envs=num_envs, minibatch=pk.mb_size,
                         grad_chunks=k, temp_gib=mem.temp_size_in_bytes / 2**30,
                         args_gib=mem.argument_size_in_bytes / 2**30,
                         mflop_per_sample=cost["flops"] / pk.mb_size / 1e6,
                         kb_accessed_per_sample=cost["bytes_accessed"] / pk.mb_size / 1e3,
                         device=jax.devices()[0].platform))
    return rows


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--policy", nargs="+", default=["transformer"], choices=list(POLICIES))
    p.add_argument("--grad-chunks", nargs="+", type=int, default=[1, 4])
    p.add_argument("--envs", type=int, default=16384)
    p.add_argument("--preset", default="gpu", choices=["smoke", "gpu", "paper"])
    p.add_argument("--dtype", nargs="+", default=["float32"], choices=sorted(networks.COMPUTE_DTYPES))
    a = p.parse_args(argv)
    rows = [r for pol in a.policy for dt in a.dtype for r in update_memory(pol, a.grad_chunks, a.envs, a.preset, dt)]
    print("| policy | dtype | grad chunks | minibatch | temp (GiB) | params + minibatch (GiB) | MFLOP / sample "
          "| KB accessed / sample | FLOP / byte |\n|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        intensity = r["mflop_per_sample"] * 1e3 / r["kb_accessed_per_sample"] if r["kb_accessed_per_sample"] else 0
        print(f"| {r['policy']} | {r['dtype']} | {r['grad_chunks']} | {r['minibatch']:,} | {r['temp_gib']:.2f} "
              f"| {r['args_gib']:.2f} | {r['mflop_per_sample']:.2f} | {r['kb_accessed_per_sample']:.0f} "
              f"| {intensity:.1f} |")
    for r in rows:
        print(json.dumps(r))
    return 0


if __name__ == "__main__":
    sys.exit(cli.run(main))
