"""PPO's pure pieces (spec §8): the config, Gaussian policy densities, GAE, the clipped losses and the
KL-adaptive learning-rate rule. No state, no env, no devices: `train.ppo` builds the jitted iteration from
these (see its docstring for the algorithm and the data-parallel layout)."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping
from typing import Any

import jax
import jax.numpy as jnp

from heracles_jax import normalizer as norm_lib

_LOG_2PI = math.log(2.0 * math.pi)

AuxLossFn = Callable[[Mapping[str, Any], Mapping[str, jax.Array]], jax.Array]


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """PPO hyper-parameters (spec §8 defaults). value_loss_coef scales the critic loss; clip_eps also
    clips the value update when clip_value_loss."""

    num_envs: int = 4096
    rollout_len: int = 24
    gamma: float = 0.99
    gae_lambda: float = 0.95
    num_epochs: int = 5
    num_minibatches: int = 4
    clip_eps: float = 0.2
    actor_lr: float = 2e-3
    critic_lr: float = 1e-3
    # rsl_rl couples both lrs to the KL factor (one optimizer); the KL measures the policy only, and a critic
    # that restarts (a warm start from a deploy file) needs its own lr: False keeps critic_lr fixed.
    critic_lr_follows_kl: bool = True
    kl_target: float | None = 0.01
    kl_lr_factor: float = 1.5
    lr_min: float = 1e-5
    lr_max: float = 1e-2
    entropy_coef: float = 0.005
    value_loss_coef: float = 1.0
    clip_value_loss: bool = True
    max_grad_norm: float = 1.0
    aux_loss_coef: float = 1.0
    normalize_advantages: bool = True
    normalize_obs: bool = True
    obs_clip: float = 5.0
    obs_std_min: float = 1e-2
    normalizer_skip_keys: tuple[str, ...] = ()
    adam_eps: float = 1e-8
    # micro-batches per minibatch whose gradients are summed (the same gradient, up to float rounding): the
    # backward pass's activations shrink by this factor (the gpu Transformer's minibatch needs ~51 GiB at 1)
    grad_chunks: int = 1

    def critic_lr_at(self, factor: jax.Array) -> jax.Array:
        """The critic's lr for the shared KL factor (see critic_lr_follows_kl)."""
        return self.critic_lr * factor if self.critic_lr_follows_kl else self.critic_lr * jnp.ones_like(factor)

    def __post_init__(self) -> None:
        for name in ("num_envs", "rollout_len", "num_epochs", "num_minibatches", "grad_chunks"):
            if getattr(self, name) < 1:
                raise ValueError(f"PPOConfig.{name} must be >= 1, got {getattr(self, name)}")
        if not self.lr_min <= self.actor_lr <= self.lr_max:
            raise ValueError(
                f"actor_lr {self.actor_lr} outside [lr_min, lr_max] = [{self.lr_min}, {self.lr_max}]"
            )

    @property
    def normalizer_config(self) -> norm_lib.NormalizerConfig:
        return norm_lib.NormalizerConfig(
            clip=self.obs_clip, std_min=self.obs_std_min, skip_keys=tuple(self.normalizer_skip_keys)
        )

    @classmethod
    def smoke(cls) -> PPOConfig:
        """CPU tests: 64 envs, 2 epochs × 4 minibatches."""
        return cls(num_envs=64, num_epochs=2, num_minibatches=4)

    @classmethod
    def gpu(cls) -> PPOConfig:
        """One H100: 4096 envs, otherwise the paper's settings."""
        return cls(num_envs=4096)

    @classmethod
    def paper(cls) -> PPOConfig:
        """Paper Tab. 2: 16,384 envs, rollout 24, 5 epochs × 4 minibatches."""
        return cls(num_envs=16384)

    @classmethod
    def preset(cls, name: str) -> PPOConfig:
        if name not in ("smoke", "gpu", "paper"):
            raise ValueError(f"unknown PPOConfig preset {name!r} (smoke, gpu, paper)")
        return getattr(cls, name)()


# ----------------------------------------------------------------------------------------------------
# Gaussian policy
# ----------------------------------------------------------------------------------------------------


def gaussian_log_prob(x: jax.Array, mean: jax.Array, log_std: jax.Array) -> jax.Array:
    """log N(x; mean, diag exp(log_std)²), summed over the last axis."""
    z = (x - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * jnp.square(z) - log_std - 0.5 * _LOG_2PI, axis=-1)


def gaussian_entropy(log_std: jax.Array) -> jax.Array:
    """Entropy of a diagonal Gaussian, summed over the last axis."""
    return jnp.sum(log_std + 0.5 * (1.0 + _LOG_2PI), axis=-1)


def gaussian_kl(mean0: jax.Array, log_std0: jax.Array, mean1: jax.Array, log_std1: jax.Array) -> jax.Array:
    """KL(N0 ‖ N1) of diagonal Gaussians, summed over the last axis."""
    var0, var1 = jnp.exp(2.0 * log_std0), jnp.exp(2.0 * log_std1)
    return jnp.sum(log_std1 - log_std0 + (var0 + jnp.square(mean0 - mean1)) / (2.0 * var1) - 0.5, axis=-1)


# ----------------------------------------------------------------------------------------------------
# GAE and losses (pure)
# ----------------------------------------------------------------------------------------------------


def compute_gae(
    rewards: jax.Array,
    values: jax.Array,
    bootstrap_value: jax.Array,
    termination: jax.Array,
    truncation: jax.Array,
    gamma: float,
    gae_lambda: float,
) -> tuple[jax.Array, jax.Array]:
    """GAE over time-major arrays (T, ...) -> (advantages, returns = advantages + values).

    δ_t = (r_t + γ·(1−term_t)·V_{t+1} − V_t)·(1−trunc_t), V_T = bootstrap_value;
    A_t = δ_t + γλ·(1−term_t)·(1−trunc_t)·A_{t+1}. Truncated steps get A = 0 (see module docstring).
    """
    next_values = jnp.concatenate([values[1:], bootstrap_value[None]], axis=0)
    keep = (1.0 - termination) * (1.0 - truncation)
    deltas = (rewards + gamma * (1.0 - termination) * next_values - values) * (1.0 - truncation)

    def body(acc: jax.Array, xs: tuple[jax.Array, jax.Array]) -> tuple[jax.Array, jax.Array]:
        delta, k = xs
        acc = delta + gamma * gae_lambda * k * acc
        return acc, acc

    _, adv = jax.lax.scan(body, jnp.zeros_like(bootstrap_value), (deltas, keep), reverse=True)
    return adv, adv + values


def default_aux_loss(aux: Mapping[str, Any], obs: Mapping[str, jax.Array]) -> jax.Array:
    """aux['aux_loss'] (mean) when the actor returns one, else 0."""
    del obs
    if "aux_loss" in aux:
        return jnp.mean(aux["aux_loss"])
    return jnp.zeros((), jnp.float32)


def ppo_losses(
    actor_params: Any,
    critic_params: Any,
    batch: Mapping[str, Any],
    *,
    actor_apply: Callable[[Any, Mapping[str, jax.Array]], tuple[jax.Array, jax.Array, Mapping[str, Any]]],
    critic_apply: Callable[[Any, Mapping[str, jax.Array]], jax.Array],
    cfg: PPOConfig,
    aux_loss_fn: AuxLossFn | None = None,
    denom: jax.Array | None = None,
    aux_scale: float = 1.0,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Clipped-surrogate PPO loss on one minibatch -> (actor_loss + critic_loss, metrics).

    batch: obs (normalized dict), action, log_prob, mean, log_std (behaviour policy), advantages, returns,
    values (behaviour V), mask (1 − truncation). Masked means use `denom` (default Σ mask): pass the
    global count to make a device's loss its share of the global minibatch loss; `aux_scale` likewise
    scales the (per-device mean) aux loss, e.g. 1/num_devices. Metrics are scaled the same way, so their
    psum over devices is the global value.
    """
    aux_loss_fn = aux_loss_fn or default_aux_loss
    mask = batch["mask"]
    denom = jnp.maximum(jnp.sum(mask), 1.0) if denom is None else denom

    def mmean(x: jax.Array) -> jax.Array:
        return jnp.sum(x * mask) / denom

    obs = batch["obs"]
    mean, log_std, aux = actor_apply(actor_params, obs)
    log_std = jnp.broadcast_to(log_std, mean.shape)
    log_prob = gaussian_log_prob(batch["action"], mean, log_std)
    log_ratio = log_prob - batch["log_prob"]
    ratio = jnp.exp(log_ratio)
    adv = batch["advantages"]
    surrogate = jnp.minimum(ratio * adv, jnp.clip(ratio, 1.0 - cfg.clip_eps, 1.0 + cfg.clip_eps) * adv)
    policy_loss = -mmean(surrogate)
    entropy = mmean(gaussian_entropy(log_std))

    value = critic_apply(critic_params, obs)
    returns = batch["returns"]
    v_err = jnp.square(value - returns)
    if cfg.clip_value_loss:
        v_clip = batch["values"] + jnp.clip(value - batch["values"], -cfg.clip_eps, cfg.clip_eps)
        v_err = jnp.maximum(v_err, jnp.square(v_clip - returns))
    value_loss = mmean(v_err)

    aux_loss = aux_loss_fn(aux, obs) * aux_scale
    actor_loss = policy_loss - cfg.entropy_coef * entropy + cfg.aux_loss_coef * aux_loss
    critic_loss = cfg.value_loss_coef * value_loss
    total = actor_loss + critic_loss

    sg = jax.lax.stop_gradient
    metrics = {
        "loss/total": sg(total),
        "loss/policy": sg(policy_loss),
        "loss/value": sg(value_loss),
        "loss/entropy": sg(entropy),
        "loss/aux": sg(aux_loss),
        "kl": sg(mmean(gaussian_kl(batch["mean"], batch["log_std"], mean, log_std))),
        "approx_kl": sg(mmean(ratio - 1.0 - log_ratio)),
        "clip_fraction": sg(mmean((jnp.abs(ratio - 1.0) > cfg.clip_eps).astype(jnp.float32))),
    }
    return total, metrics


def adapt_lr_factor(factor: jax.Array, kl: jax.Array, cfg: PPOConfig) -> jax.Array:
    """rsl_rl rule on the shared lr factor; the actor lr actor_lr·factor is kept in [lr_min, lr_max]."""
    if cfg.kl_target is None:
        return factor
    f = jnp.where(kl > 2.0 * cfg.kl_target, factor / cfg.kl_lr_factor, factor)
    f = jnp.where((kl < 0.5 * cfg.kl_target) & (kl > 0.0), f * cfg.kl_lr_factor, f)
    return jnp.clip(f, cfg.lr_min / cfg.actor_lr, cfg.lr_max / cfg.actor_lr)
