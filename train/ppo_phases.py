"""The PPO iteration's phases, per device inside the trainer's shard_map: rollout -> advantages -> SGD ->
metrics. `train.ppo` composes them into the jitted iteration (its docstring describes the algorithm)."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax import struct

from heracles_jax import normalizer as norm_lib
from heracles_jax import sampler as sampler_lib
from train.ppo_math import AuxLossFn, PPOConfig, adapt_lr_factor, compute_gae, gaussian_log_prob, ppo_losses

AXIS = "dev"


@struct.dataclass
class TrainState:
    """Everything needed to resume training bit-exactly (checkpoint.save writes all leaves)."""

    actor_params: Any
    critic_params: Any
    actor_opt_state: Any
    critic_opt_state: Any
    normalizer: norm_lib.NormalizerState
    sampler: sampler_lib.SamplerState
    lr_factor: jax.Array  # () f32, shared lr factor (KL-adaptive)
    env_state: Any  # env State, leaves (num_envs, ...) sharded across devices (see _env_state_specs)
    episode_return: jax.Array  # (num_envs,) return of the running episodes, sharded
    key: jax.Array  # (2,) uint32 PRNG key, replicated
    iteration: jax.Array  # () int32 completed iterations
    steps_per_iteration: int = struct.field(pytree_node=False, default=0)

    @property
    def env_steps(self) -> int:
        """Env steps taken so far (exact Python int: iteration · num_envs · rollout_len)."""
        return int(jax.device_get(self.iteration)) * self.steps_per_iteration


def _global_norm(tree: Any) -> jax.Array:
    return jnp.sqrt(sum(jnp.sum(jnp.square(x)) for x in jax.tree.leaves(tree)))


def _set_lr(opt_state: Any, lr: jax.Array) -> Any:
    return opt_state._replace(hyperparams={**opt_state.hyperparams, "learning_rate": lr})


# ----------------------------------------------------------------------------------------------------
# The iteration's phases (per device, inside shard_map): rollout -> advantages -> SGD -> metrics
# ----------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Parts:
    """The static pieces every phase needs (built once by `_parts`)."""

    env: Any
    cfg: PPOConfig
    actor_module: nn.Module
    critic_module: nn.Module
    aux_loss_fn: AuxLossFn | None
    sampler_cfg: sampler_lib.SamplerConfig
    actor_tx: optax.GradientTransformation
    critic_tx: optax.GradientTransformation
    n_dev: int
    local_envs: int
    n_local: int
    mb_size: int
    top_k: int
    steps_per_iteration: int

    def normalize(self, normalizer: norm_lib.NormalizerState, obs: Mapping[str, jax.Array]) -> dict:
        if not self.cfg.normalize_obs:
            return dict(obs)
        return norm_lib.normalize(normalizer, obs, self.cfg.normalizer_config)

    def actor(self, params: Any, obs: Mapping[str, jax.Array]) -> tuple[jax.Array, jax.Array, Any]:
        mean, log_std, aux = self.actor_module.apply(params, obs)
        return mean, jnp.broadcast_to(log_std, mean.shape), aux

    def critic(self, params: Any, obs: Mapping[str, jax.Array]) -> jax.Array:
        return self.critic_module.apply(params, obs)


def _psum(x: Any) -> Any:
    return jax.lax.psum(x, AXIS)


def rollout(p: Parts, ts: TrainState, env_params: Any, key: jax.Array, probs: jax.Array
            ) -> tuple[Any, jax.Array, dict[str, Any], jax.Array]:
    """`rollout_len` env steps under the current policy -> (env_state, episode_return, traj, V(s_T))."""
    env_index = jax.lax.axis_index(AXIS) * p.local_envs + jnp.arange(p.local_envs)

    def env_step(carry: tuple[Any, jax.Array], step_key: jax.Array) -> tuple[Any, dict[str, Any]]:
        env_state, ep_ret = carry
        nobs = p.normalize(ts.normalizer, env_state.obs)
        mean, log_std, _ = p.actor(ts.actor_params, nobs)
        value = p.critic(ts.critic_params, nobs)
        keys = jax.vmap(lambda i: jax.random.fold_in(step_key, i))(env_index)
        noise = jax.vmap(lambda k: jax.random.normal(k, mean.shape[1:], mean.dtype))(keys)
        action = mean + jnp.exp(log_std) * noise
        nxt = p.env.step(env_state, action, probs, env_params)
        ret = ep_ret + nxt.reward
        info = nxt.info
        tr = dict(
            obs=env_state.obs, action=action, log_prob=gaussian_log_prob(action, mean, log_std),
            mean=mean, log_std=log_std, values=value, reward=nxt.reward, done=nxt.done,
            truncation=nxt.truncation, ep_bin=info["episode_bin"], ep_score=info["episode_score"],
            step_bin=info["step_bin"],
            ep_length=info["episode_length"].astype(jnp.float32), ep_return=ret, metrics=nxt.metrics,
        )
        return (nxt, ret * (1.0 - nxt.done)), tr

    step_keys = jax.random.split(key, p.cfg.rollout_len)
    (env_state, ep_ret), traj = jax.lax.scan(env_step, (ts.env_state, ts.episode_return), step_keys)
    bootstrap = p.critic(ts.critic_params, p.normalize(ts.normalizer, env_state.obs))
    return env_state, ep_ret, traj, bootstrap


def advantages(p: Parts, normalizer: norm_lib.NormalizerState, traj: dict[str, Any], bootstrap: jax.Array
               ) -> tuple[dict[str, jax.Array], jax.Array]:
    """GAE + global advantage normalization -> (flat SGD samples (n_local, ...), advantage std).

    The observations are normalized here, once for all epochs: the normalizer is fixed during the SGD,
    so this equals normalizing every minibatch (and saves num_epochs·num_minibatches passes)."""
    cfg = p.cfg
    termination = traj["done"] * (1.0 - traj["truncation"])
    adv, returns = compute_gae(traj["reward"], traj["values"], bootstrap, termination, traj["truncation"],
                               cfg.gamma, cfg.gae_lambda)
    mask = 1.0 - traj["truncation"]
    n_valid = jnp.maximum(_psum(jnp.sum(mask)), 1.0)
    adv_mean = _psum(jnp.sum(adv * mask)) / n_valid
    adv_var = _psum(jnp.sum(jnp.square(adv - adv_mean) * mask)) / n_valid
    if cfg.normalize_advantages:
        adv = (adv - adv_mean) / (jnp.sqrt(adv_var) + 1e-8)
    data = dict(
        obs=p.normalize(normalizer, traj["obs"]), action=traj["action"], log_prob=traj["log_prob"],
        mean=traj["mean"], log_std=traj["log_std"], values=traj["values"], advantages=adv,
        returns=returns, mask=mask,
    )
    return jax.tree.map(lambda x: x.reshape((p.n_local,) + x.shape[2:]), data), jnp.sqrt(adv_var)


Learner = tuple[Any, Any, Any, Any, jax.Array]  # actor params, critic params, their opt states, lr factor


def minibatch_grads(p: Parts, ap: Any, cp: Any, mb: dict[str, Any]) -> tuple[tuple[Any, Any], dict]:
    """This device's share of the global minibatch loss's gradients (actor, critic) and metrics, summed over
    `grad_chunks` micro-batches: every term is a masked sum over the global count or (aux) a mean scaled by
    1/(devices·chunks), so the sum is the whole minibatch's value while one chunk's activations are live."""
    k = p.cfg.grad_chunks
    denom = jnp.maximum(_psum(jnp.sum(mb["mask"])), 1.0)

    def loss(a: Any, c: Any, batch: dict[str, Any]) -> tuple[jax.Array, dict[str, jax.Array]]:
        return ppo_losses(a, c, batch, actor_apply=p.actor, critic_apply=p.critic, cfg=p.cfg,
                          aux_loss_fn=p.aux_loss_fn, denom=denom, aux_scale=1.0 / (p.n_dev * k))

    grad = jax.value_and_grad(loss, argnums=(0, 1), has_aux=True)
    if k == 1:
        (_, m), g = grad(ap, cp, mb)
        return g, m
    chunks = jax.tree.map(lambda x: x.reshape((k, x.shape[0] // k) + x.shape[1:]), mb)

    def add(acc: Any, chunk: dict[str, Any]) -> tuple[Any, None]:
        (_, m), g = grad(ap, cp, chunk)
        return jax.tree.map(jnp.add, acc, (g, m)), None

    (_, m_like), g_like = jax.eval_shape(grad, ap, cp, jax.tree.map(lambda x: x[0], chunks))
    zeros = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), (g_like, m_like))
    (g, m), _ = jax.lax.scan(add, zeros, chunks)
    return g, m


def minibatch_step(p: Parts, carry: Learner, mb: dict[str, Any]) -> tuple[Learner, dict[str, jax.Array]]:
    """One SGD step on one minibatch: global loss share, psum'd grads, KL-adapted lr, two Adams."""
    cfg = p.cfg
    ap, cp, aos, cos, factor = carry
    # check_vma=False: grads w.r.t. the replicated params are per-device; the psum is explicit.
    (ga, gc), m = minibatch_grads(p, ap, cp, mb)
    ga, gc, m = _psum((ga, gc, m))
    factor = adapt_lr_factor(factor, m["kl"], cfg)
    ua, aos = p.actor_tx.update(ga, _set_lr(aos, cfg.actor_lr * factor), ap)
    uc, cos = p.critic_tx.update(gc, _set_lr(cos, cfg.critic_lr_at(factor)), cp)
    m = dict(m, **{"grad_norm/actor": _global_norm(ga), "grad_norm/critic": _global_norm(gc)})
    return (optax.apply_updates(ap, ua), optax.apply_updates(cp, uc), aos, cos, factor), m


def sgd(p: Parts, ts: TrainState, data: dict[str, Any], key: jax.Array) -> tuple[Learner, dict[str, jax.Array]]:
    """num_epochs × num_minibatches SGD steps over reshuffled samples (nested lax.scan)."""
    cfg = p.cfg

    def epoch(carry: Learner, ekey: jax.Array) -> tuple[Learner, dict]:
        perm = jax.random.permutation(ekey, p.n_local)
        mbs = jax.tree.map(lambda x: x[perm].reshape((cfg.num_minibatches, p.mb_size) + x.shape[1:]), data)
        return jax.lax.scan(lambda c, mb: minibatch_step(p, c, mb), carry, mbs)

    epoch_keys = jax.random.split(jax.random.fold_in(key, jax.lax.axis_index(AXIS)), cfg.num_epochs)
    carry0 = (ts.actor_params, ts.critic_params, ts.actor_opt_state, ts.critic_opt_state, ts.lr_factor)
    learner, sgd_m = jax.lax.scan(epoch, carry0, epoch_keys)
    out = {k: jnp.mean(v) for k, v in sgd_m.items()}
    # Before the first step the current policy IS the behaviour policy: a KL above ~0 here is a mismatch
    # between the rollout's and the update's forward pass (e.g. iFSQ codes flipped by matmul rounding that
    # depends on the batch layout), not learning, and it drives the KL-adaptive lr down for nothing.
    out["kl/first_minibatch"] = sgd_m["kl"][0, 0]
    out["clip_fraction/first_minibatch"] = sgd_m["clip_fraction"][0, 0]
    return learner, out


def iteration_metrics(p: Parts, new_ts: TrainState, traj: dict[str, Any], adv_std: jax.Array,
                      sgd_m: dict[str, jax.Array]) -> dict[str, jax.Array]:
    """The logged scalars (replicated: every sum is psum'd over devices)."""
    cfg, n_steps = p.cfg, float(p.cfg.rollout_len * p.cfg.num_envs)
    done = traj["done"]
    n_ep = _psum(jnp.sum(done))

    def ep_mean(x: jax.Array) -> jax.Array:
        return jnp.where(n_ep > 0, _psum(jnp.sum(x * done)) / jnp.maximum(n_ep, 1.0), jnp.nan)

    new_probs = sampler_lib.probabilities(new_ts.sampler, p.sampler_cfg)
    hard_f, hard_i = sampler_lib.hardest_bins(new_ts.sampler.difficulty, p.top_k)
    factor = new_ts.lr_factor
    metrics = dict(sgd_m)
    metrics.update({
        "iteration": new_ts.iteration,
        "reward/mean_step": _psum(jnp.sum(traj["reward"])) / n_steps,
        "episode/count": n_ep,
        "episode/length": ep_mean(traj["ep_length"]),
        "episode/return": ep_mean(traj["ep_return"]),
        "episode/score": ep_mean(traj["ep_score"]),
        "episode/truncated_fraction": jnp.where(
            n_ep > 0, _psum(jnp.sum(traj["truncation"])) / jnp.maximum(n_ep, 1.0), jnp.nan),
        "value/mean": _psum(jnp.sum(traj["values"])) / n_steps,
        "advantage/std": adv_std,
        "policy/std": _psum(jnp.sum(jnp.exp(traj["log_std"]))) / (n_steps * traj["log_std"].shape[-1]),
        "lr/factor": factor,
        "lr/actor": cfg.actor_lr * factor,
        "lr/critic": cfg.critic_lr_at(factor),
        "sampler/entropy": sampler_lib.entropy(new_probs),
        "sampler/max_prob": jnp.max(new_probs),
        "sampler/mean_difficulty": jnp.mean(new_ts.sampler.difficulty),
        "sampler/hardest_bins": hard_i,
        "sampler/hardest_difficulty": hard_f,
    })
    for k, v in traj["metrics"].items():
        per_step = max(1, math.prod(v.shape[2:]))
        metrics[f"env/{k}"] = _psum(jnp.sum(v.astype(jnp.float32))) / (n_steps * per_step)
    return metrics


def after_rollout(p: Parts, ts: TrainState, env_state: Any, ep_ret: jax.Array, traj: dict[str, Any],
                   bootstrap: jax.Array, k_sgd: jax.Array, key: jax.Array
                   ) -> tuple[TrainState, dict[str, jax.Array]]:
    """Sampler update, advantages, SGD, normalizer update -> (next TrainState, metrics)."""
    new_sampler = sampler_lib.update(ts.sampler, p.sampler_cfg, traj["ep_bin"], traj["ep_score"],
                                     traj["done"], axis_name=AXIS, step_bins=traj["step_bin"],
                                     failed=traj["done"] * (1.0 - traj["truncation"]))
    data, adv_std = advantages(p, ts.normalizer, traj, bootstrap)
    (ap, cp, aos, cos, factor), sgd_m = sgd(p, ts, data, k_sgd)
    normalizer = (norm_lib.update(ts.normalizer, traj["obs"], axis_name=AXIS) if p.cfg.normalize_obs
                  else ts.normalizer)
    new_ts = TrainState(
        actor_params=ap, critic_params=cp, actor_opt_state=aos, critic_opt_state=cos, normalizer=normalizer,
        sampler=new_sampler, lr_factor=factor, env_state=env_state, episode_return=ep_ret, key=key,
        iteration=ts.iteration + 1, steps_per_iteration=p.steps_per_iteration,
    )
    return new_ts, iteration_metrics(p, new_ts, traj, adv_std, sgd_m)


def iteration(p: Parts, ts: TrainState, env_params: Any) -> tuple[TrainState, dict[str, jax.Array]]:
    """One PPO iteration on one device's envs (the body of the shard_map)."""
    key, k_roll, k_sgd = jax.random.split(ts.key, 3)
    probs = sampler_lib.probabilities(ts.sampler, p.sampler_cfg)
    env_state, ep_ret, traj, bootstrap = rollout(p, ts, env_params, k_roll, probs)
    return after_rollout(p, ts, env_state, ep_ret, traj, bootstrap, k_sgd, key)
