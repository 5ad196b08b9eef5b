"""The tracker run's configuration: `TrackerConfig` (frozen, with the `smoke` / `gpu` / `paper` presets for each
policy of train.tracker_policies) and its inverse of `checkpoint.config_to_dict` (config.json -> config)."""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from envs.config import EnvConfig
from envs.generated import GeneratorMixConfig
from heracles_jax import checkpoint, networks
from heracles_jax import sampler as sampler_lib
from train import ppo
from train.tracker_policies import POLICIES


@dataclasses.dataclass(frozen=True)
class TrackerConfig:
    preset: str = "smoke"
    policy: str = "ifsq"  # a POLICIES name: ifsq | mlp | transformer | vqvae | ifsq_bm | ifsq_h
    iterations: int = 40
    seed: int = 0
    motions: tuple[str, ...] = ()  # empty: the synthetic default corpus
    bin_seconds: float = 1.0
    checkpoint_every: int = 20
    log_every: int = 5
    env: EnvConfig = EnvConfig.smoke()
    ppo: ppo.PPOConfig = ppo.PPOConfig.smoke()
    net: networks.TrackerNetConfig = networks.TrackerNetConfig.smoke()
    sampler: sampler_lib.SamplerConfig = sampler_lib.SamplerConfig.smoke()
    generator: GeneratorMixConfig = GeneratorMixConfig()  # the generator in the loop (off: path "")

    @classmethod
    def preset_config(cls, name: str, policy: str = "ifsq") -> TrackerConfig:
        if policy not in POLICIES:
            raise ValueError(f"unknown policy {policy!r} ({' | '.join(POLICIES)})")
        kind, bm, height = POLICIES[policy]
        obs = dict(bm_obs=bm, height_obs=height)
        if name == "smoke":
            # CPU minutes: a smaller initial action noise (std 0.37 instead of 1) so that the action-rate
            # penalty does not dominate the first iterations of such a short run.
            net = dataclasses.replace(networks.TrackerNetConfig.smoke(kind), init_log_std=-1.0)
            return cls(preset=name, policy=policy, iterations=80, env=EnvConfig.smoke(**obs), net=net)
        if name == "gpu":
            return cls(preset=name, policy=policy, iterations=3000, checkpoint_every=200, log_every=10,
                       env=EnvConfig.gpu(**obs), ppo=dataclasses.replace(ppo.PPOConfig.gpu(), num_envs=16384),
                       net=dataclasses.replace(networks.TrackerNetConfig.gpu(kind), dtype=preset_dtype(policy)),
                       sampler=sampler_lib.SamplerConfig())
        if name == "paper":
            return cls(preset=name, policy=policy, iterations=100_000, checkpoint_every=1000, log_every=50,
                       env=EnvConfig.paper(**obs), ppo=ppo.PPOConfig.paper(),
                       net=dataclasses.replace(networks.TrackerNetConfig.paper(kind), dtype=preset_dtype(policy)),
                       sampler=sampler_lib.SamplerConfig())
        raise ValueError(f"unknown preset {name!r} (smoke | gpu | paper)")


def preset_dtype(policy: str) -> str:
    """The gpu and paper presets' matmul dtype. bf16 heads for the iFSQ tracker: from scratch at the paper's
    5 × 4 schedule on one H100 they learn as much per env step as float32 and take 18 % more env steps per
    second (README, Benchmarks, 2026-12-22). The Tab. 4 policies keep float32, as their rows were trained."""
    return "bfloat16" if policy == "ifsq" else "float32"


def config_from_dict(d: dict) -> TrackerConfig:
    """Inverse of checkpoint.config_to_dict for TrackerConfig (as written to config.json)."""
    from envs import config as ec
    from heracles_jax import rewards

    def build(cls, v):
        if not dataclasses.is_dataclass(cls):
            return tuple(v) if isinstance(v, list) else v
        kw = {}
        hints = {f.name: f for f in dataclasses.fields(cls)}
        sub = {"env": ec.EnvConfig, "ppo": ppo.PPOConfig, "net": networks.TrackerNetConfig,
               "sampler": sampler_lib.SamplerConfig, "reward": rewards.RewardConfig,
               "randomization": ec.RandomizationConfig, "noise": ec.ObsNoiseConfig,
               "termination": ec.TerminationConfig, "generator": GeneratorMixConfig}
        for k, val in v.items():
            if k not in hints:
                raise ValueError(f"config key {k!r} is not a field of {cls.__name__}")
            kw[k] = build(sub[k], val) if k in sub and isinstance(val, dict) else (
                tuple(tuple(x) if isinstance(x, list) else x for x in val) if isinstance(val, list) else val)
        return cls(**kw)

    return build(TrackerConfig, d)


def load_policy_file(path: str | os.PathLike) -> tuple[TrackerConfig, Any, Any, Callable[..., jax.Array]]:
    """(config, params, normalizer or None, policy_fn(params, normalizer, obs, key=None)) of a deploy file
    written by train.tracker (`<run>/policy.msgpack`), leaves as jax arrays; the normalizer is None when the
    run did not normalize. A config that is not a tracker's is a ValueError naming the file."""
    params, normalizer, conf = checkpoint.load_policy(path)
    try:
        cfg = config_from_dict({k: v for k, v in conf.items() if k != "motion_clips"})
    except (TypeError, ValueError) as e:
        raise ValueError(f"{path}: config is not a tracker config ({e})") from e
    actor, _ = networks.make_tracker_networks(cfg.net)
    use_norm = normalizer is not None and cfg.ppo.normalize_obs
    policy = ppo.make_policy_fn(actor, cfg.ppo.normalizer_config if use_norm else None)
    to_j = lambda t: jax.tree.map(jnp.asarray, t)  # noqa: E731
    return cfg, to_j(params), to_j(normalizer) if use_norm else None, policy
