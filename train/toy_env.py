"""A batched, jit-able 2-D point-mass env implementing the trainer's BatchedEnv protocol (for tests/demos).

A point with velocity damping must reach the origin. Bin b (the "start configuration") puts the start at
radius r_b = r_min + (r_max − r_min)·b/(B−1) and angle 2π·b/B (plus small noise), so higher bins are
harder. Action (2,) = force, clipped to [−1, 1] here (the env's job). Per-step tracking score
s = exp(−‖pos‖), reward = s. Episodes end by truncation after `episode_length` steps or by termination
(failure) when the point leaves the box |pos|_∞ > bound. Finished envs auto-reset inside step(), drawing
the new start bin from `bin_probs` with the per-env key in info['rng'].

obs: 'state' (B, 4) = [pos, vel], 'phase' (B, 1) = t/episode_length. ToyActor/ToyCritic are tiny flax
networks with the project's actor/critic call signatures for tests.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class State:
    """Protocol state: obs dict, reward/done/truncation (B,), metrics and info dicts of (B, ...) arrays."""

    obs: dict[str, jax.Array]
    reward: jax.Array
    done: jax.Array
    truncation: jax.Array
    metrics: dict[str, jax.Array]
    info: dict[str, jax.Array]


@dataclasses.dataclass(frozen=True)
class PointMassConfig:
    num_envs: int = 64
    num_bins: int = 8
    episode_length: int = 50
    dt: float = 0.1
    force: float = 2.0
    damping: float = 0.1
    r_min: float = 0.5
    r_max: float = 2.5
    start_noise: float = 0.05
    bound: float = 3.5
    random_start_time: bool = True


class PointMassEnv:
    """Batched point-mass env; reset/step are pure and batch-polymorphic in the leading dim of the state."""

    action_size = 2

    def __init__(self, cfg: PointMassConfig = PointMassConfig()):
        self.cfg = cfg
        self.num_envs = cfg.num_envs
        self.num_bins = cfg.num_bins

    def _bin_start(self, bins: jax.Array) -> jax.Array:
        c = self.cfg
        frac = bins.astype(jnp.float32) / max(c.num_bins - 1, 1)
        r = c.r_min + (c.r_max - c.r_min) * frac
        ang = 2.0 * math.pi * bins.astype(jnp.float32) / c.num_bins
        return jnp.stack([r * jnp.cos(ang), r * jnp.sin(ang)], axis=-1)

    def _fresh(self, rng: jax.Array, bin_probs: jax.Array) -> tuple[jax.Array, ...]:
        """Per-env new episode from per-env keys rng (B, 2) -> (rng', bin, pos, vel)."""
        keys = jax.vmap(lambda k: jax.random.split(k, 3))(rng)
        logits = jnp.log(jnp.maximum(bin_probs, 1e-30))
        bins = jax.vmap(lambda k: jax.random.categorical(k, logits))(keys[:, 1]).astype(jnp.int32)
        noise = jax.vmap(lambda k: jax.random.normal(k, (2,)))(keys[:, 2]) * self.cfg.start_noise
        pos = self._bin_start(bins) + noise
        return keys[:, 0], bins, pos, jnp.zeros_like(pos)

    def _obs(self, pos: jax.Array, vel: jax.Array, t: jax.Array) -> dict[str, jax.Array]:
        phase = (t.astype(jnp.float32) / self.cfg.episode_length)[:, None]
        return {"state": jnp.concatenate([pos, vel], axis=-1), "phase": phase}

    def reset(self, key: jax.Array, bin_probs: jax.Array, params: Any = None) -> State:
        """All envs start a new episode; with `random_start_time` at a random step in [0, T), which
        desynchronises the truncations of the batch."""
        n = self.num_envs
        k_env, k_t = jax.random.split(key)
        rng, bins, pos, vel = self._fresh(jax.random.split(k_env, n), bin_probs)
        t = jnp.zeros((n,), jnp.int32)
        if self.cfg.random_start_time:
            t = jax.random.randint(k_t, (n,), 0, self.cfg.episode_length)
        zeros = jnp.zeros((n,), jnp.float32)
        steps = jnp.zeros((n,), jnp.int32)
        info = dict(
            rng=rng, bin=bins, t=t, steps=steps, pos=pos, vel=vel, score_sum=zeros,
            episode_bin=bins, episode_score=zeros, episode_length=steps, step_bin=bins,
        )
        metrics = {"dist": jnp.linalg.norm(pos, axis=-1)}
        return State(self._obs(pos, vel, t), zeros, zeros, zeros, metrics, info)

    def step(self, state: State, action: jax.Array, bin_probs: jax.Array, params: Any = None) -> State:
        c = self.cfg
        info = state.info
        a = jnp.clip(action, -1.0, 1.0)
        vel = info["vel"] * (1.0 - c.damping) + a * c.force * c.dt
        pos = info["pos"] + vel * c.dt
        dist = jnp.linalg.norm(pos, axis=-1)
        score = jnp.exp(-dist)
        t1 = info["t"] + 1
        steps = info["steps"] + 1
        fail = jnp.max(jnp.abs(pos), axis=-1) > c.bound
        trunc = (t1 >= c.episode_length) & ~fail
        done = fail | trunc
        score_sum = info["score_sum"] + score

        rng, new_bin, new_pos, new_vel = self._fresh(info["rng"], bin_probs)
        d2 = done[:, None]
        pos_n = jnp.where(d2, new_pos, pos)
        vel_n = jnp.where(d2, new_vel, vel)
        t_n = jnp.where(done, 0, t1)
        new_info = dict(
            rng=rng,
            bin=jnp.where(done, new_bin, info["bin"]),
            t=t_n,
            steps=jnp.where(done, 0, steps),
            pos=pos_n,
            vel=vel_n,
            score_sum=jnp.where(done, 0.0, score_sum),
            episode_bin=info["bin"],
            episode_score=score_sum / steps.astype(jnp.float32),
            episode_length=steps,
            step_bin=info["bin"],  # the toy's bins are per episode, not along time
        )
        return State(
            obs=self._obs(pos_n, vel_n, t_n),
            reward=score,
            done=done.astype(jnp.float32),
            truncation=trunc.astype(jnp.float32),
            metrics={"dist": dist},
            info=new_info,
        )


class ToyActor(nn.Module):
    """Tiny tanh MLP Gaussian actor with the project's actor signature: obs -> (mean, log_std, aux)."""

    action_dim: int = 2
    hidden: int = 32
    init_log_std: float = 0.0

    @nn.compact
    def __call__(self, obs: Mapping[str, jax.Array]) -> tuple[jax.Array, jax.Array, dict[str, jax.Array]]:
        x = jnp.concatenate([obs["state"], obs["phase"]], axis=-1)
        x = nn.tanh(nn.Dense(self.hidden)(x))
        x = nn.tanh(nn.Dense(self.hidden)(x))
        small = nn.initializers.variance_scaling(0.01, "fan_in", "normal")
        mean = nn.Dense(self.action_dim, kernel_init=small)(x)
        log_std = self.param("log_std", nn.initializers.constant(self.init_log_std), (self.action_dim,))
        return mean, log_std, {}


class ToyCritic(nn.Module):
    """Tiny tanh MLP critic: obs -> value (...,)."""

    hidden: int = 32

    @nn.compact
    def __call__(self, obs: Mapping[str, jax.Array]) -> jax.Array:
        x = jnp.concatenate([obs["state"], obs["phase"]], axis=-1)
        x = nn.tanh(nn.Dense(self.hidden)(x))
        x = nn.tanh(nn.Dense(self.hidden)(x))
        return nn.Dense(1)(x)[..., 0]
