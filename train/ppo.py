"""PPO for the tracker (spec §8): pure losses, one fully jitted training iteration, data-parallel.

One iteration (`iteration_fn`, a single jitted program, no host round-trip):
  1. rollout: `rollout_len` env steps as a lax.scan; Gaussian policy a = μ + σ·ε (no tanh; clipping
     actions is the env's job); the behaviour log-prob, μ, log σ and V(s) are stored per step.
  2. sampler: the episodes that ended during the rollout update the adaptive bin sampler
     (heracles_jax.sampler); the new reset distribution is used from the next iteration on.
  3. GAE (compute_gae) over the rollout, bootstrapped with V(s_T).
  4. num_epochs × num_minibatches SGD steps (nested lax.scan) on shuffled (time, env) samples, with the
     KL-adaptive learning rate, separate Adam optimizers for actor and critic, each grad-clipped.
  5. the observation normalizer absorbs the rollout's observations. It is updated AFTER the SGD, so the
     policy optimised in an iteration sees exactly the normalization it collected its data with (the PPO
     ratio is exactly 1 at the first minibatch); the new statistics apply from the next rollout.

Truncation (like brax): a step with truncation = 1 ended by time limit / clip end, and the env already
auto-reset, so V of its true next state is unknown. Such steps are masked out: their TD error is 0, the
GAE recursion is cut there (as at terminations), and they carry zero weight in the policy, value and
entropy terms. The step BEFORE a truncation is still bootstrapped normally from V(s_trunc). Terminations
(done and not truncation) bootstrap with 0.

KL-adaptive learning rate (rsl_rl style): after each minibatch's forward pass, with the exact KL between
the behaviour and current Gaussians, kl > 2·kl_target → factor /= 1.5, kl < kl_target/2 → factor *= 1.5;
the factor then applies to this minibatch's step. One shared factor scales both learning rates
(actor_lr·f, critic_lr·f, their ratio fixed), clamped so the ACTOR lr stays in [lr_min, lr_max].
kl_target = None keeps the learning rates fixed.

Auxiliary loss: the actor returns (mean, log_std, aux); `aux_loss_fn(aux, obs)` (obs = the normalized
obs dict the actor saw) gives a scalar added to the actor loss with weight aux_loss_coef, so e.g. the iFSQ
reconstruction loss L_rec reaches the shared encoder. Default: aux['aux_loss'] when present, else 0.

Data parallelism: jax.shard_map over a 1-D mesh (axis "dev") of `devices` (default: all local devices).
Envs (env_state, per-env returns) are split along their leading dim; params, optimizer states,
normalizer, sampler, lr factor and key are replicated. Every reduction that defines the update is
global: the loss on each device is its share of the global minibatch loss (sums divided by the global
sample count), gradients are psum'd (shard_map runs with check_vma=False, so the grads are
local and the psum explicit), advantage normalization, KL, normalizer and sampler statistics are psum'd.
Policy noise is drawn per env from fold_in(key, global env index), so a rollout does not depend on the
device count. num_envs must divide by the device count and the per-device samples by num_minibatches.
One device runs the same code on a 1-device mesh.

Env protocol (train.toy_env is a small example): env.num_envs, env.num_bins, env.action_size;
env.reset(key, bin_probs, params) -> State for all num_envs envs (called once, outside shard_map, under jit
with sharded outputs); env.step(state, action, bin_probs, params) -> State, auto-resetting finished envs,
where `params` is the `env_params` pytree given to make_train_fns (replicated; e.g. the motion library),
passed as a jit argument so large arrays are not baked into the compiled program; step must
derive its batch size from the state (it runs on the per-device slice). State fields obs (dict), reward,
done, truncation, metrics (dict), info with 'episode_bin', 'episode_score', 'episode_length' valid where
done. An optional env attribute `bin_clip` (num_bins,) ints tells the sampler which bins belong to the
same clip (kernel smoothing stops at clip boundaries).

Multi-host: call jax.distributed.initialize() first in every process, then pass devices=jax.devices()
(all hosts' devices) to make_train_fns. The mesh then spans the hosts, each process owns the env shards of
its local devices, the same psums run over the interconnect, and init_fn (same key in every process)
builds global arrays through jit out_shardings. The metrics are replicated: read them from
`x.addressable_data(0)` on any process (log on process 0); orbax checkpointing needs every process to call
save/restore. Not tested here.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from heracles_jax import sampler as sampler_lib
from train import normalizer as norm_lib

AXIS = "dev"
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

    def __post_init__(self) -> None:
        for name in ("num_envs", "rollout_len", "num_epochs", "num_minibatches"):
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


# ----------------------------------------------------------------------------------------------------
# Training state and the jitted iteration
# ----------------------------------------------------------------------------------------------------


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


InitFn = Callable[[jax.Array], TrainState]
IterationFn = Callable[[TrainState], tuple[TrainState, dict[str, jax.Array]]]


def _optimizer(cfg: PPOConfig, lr: float) -> optax.GradientTransformation:
    def make(learning_rate: float) -> optax.GradientTransformation:
        return optax.chain(
            optax.clip_by_global_norm(cfg.max_grad_norm), optax.adam(learning_rate, eps=cfg.adam_eps)
        )

    return optax.inject_hyperparams(make)(learning_rate=lr)


def _to_varying(tree: Any) -> Any:
    """Identity: the shard_map runs with check_vma=False (MJX's solver uses lax.cond with constants that
    the varying-axis type check rejects), so grads w.r.t. replicated params are already per-device and
    the explicit psum below is the only reduction."""
    return tree


def _global_norm(tree: Any) -> jax.Array:
    return jnp.sqrt(sum(jnp.sum(jnp.square(x)) for x in jax.tree.leaves(tree)))


def _set_lr(opt_state: Any, lr: jax.Array) -> Any:
    return opt_state._replace(hyperparams={**opt_state.hyperparams, "learning_rate": lr})


def make_mesh(devices: Sequence[jax.Device] | None = None) -> Mesh:
    """1-D data-parallel mesh (axis "dev") over `devices` (default: all local devices)."""
    devices = list(jax.local_devices() if devices is None else devices)
    return Mesh(np.asarray(devices), (AXIS,))


def _env_state_specs(env: Any, num_envs: int, env_shapes: Any) -> Any:
    """PartitionSpec per env State leaf: split along the env axis, except leaves the env declares shared
    by the whole batch (`env.shared_leaves(state)`, e.g. MJX-warp's pooled contact buffer): those are
    per-device scratch, replicated in the specs and never read across envs."""
    shared = env.shared_leaves(env_shapes) if hasattr(env, "shared_leaves") else jax.tree.map(
        lambda _: False, env_shapes)

    def spec(path, leaf, is_shared):
        if is_shared:
            return P()
        if leaf.ndim == 0 or leaf.shape[0] != num_envs:
            raise ValueError(f"env State leaf {jax.tree_util.keystr(path)} has shape {leaf.shape}: every "
                             f"per-env leaf needs the leading dim num_envs={num_envs}")
        return P(AXIS)

    return jax.tree_util.tree_map_with_path(spec, env_shapes, shared)


def _state_specs(steps_per_iteration: int, env_specs: Any) -> TrainState:
    rep, shard = P(), P(AXIS)
    return TrainState(
        actor_params=rep, critic_params=rep, actor_opt_state=rep, critic_opt_state=rep, normalizer=rep,
        sampler=rep, lr_factor=rep, env_state=env_specs, episode_return=shard, key=rep, iteration=rep,
        steps_per_iteration=steps_per_iteration,
    )


def make_policy_fn(
    actor_module: nn.Module, normalizer_cfg: norm_lib.NormalizerConfig | None
) -> Callable[..., jax.Array]:
    """(actor_params, normalizer_state, obs, key=None) -> action (mean when key is None, else a sample).

    normalizer_cfg None skips the normalization (runs trained with normalize_obs=False).
    """

    def policy(
        actor_params: Any, normalizer: Any, obs: Mapping[str, jax.Array], key: jax.Array | None = None
    ) -> jax.Array:
        nobs = obs if normalizer_cfg is None else norm_lib.normalize(normalizer, obs, normalizer_cfg)
        mean, log_std, _ = actor_module.apply(actor_params, nobs)
        if key is None:
            return mean
        return mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape, mean.dtype)

    return policy


def make_train_fns(
    env: Any,
    actor_module: nn.Module,
    critic_module: nn.Module,
    cfg: PPOConfig,
    aux_loss_fn: AuxLossFn | None = None,
    sampler_cfg: sampler_lib.SamplerConfig | None = None,
    bin_clip: jax.Array | None = None,
    devices: Sequence[jax.Device] | None = None,
    env_params: Any = None,
) -> tuple[InitFn, IterationFn]:
    """Build (init_fn(key) -> TrainState, iteration_fn(TrainState) -> (TrainState, metrics)).

    iteration_fn is jitted and DONATES its input state (do not reuse a state after passing it); it returns
    replicated metric arrays (mostly scalars; 'sampler/hardest_bins' and 'sampler/hardest_difficulty' are
    (top_k,); episode means are NaN when no episode ended). `bin_clip` (num_bins,) ints overrides
    env.bin_clip; `devices` defaults to jax.local_devices(). See the module docstring for the algorithm.
    """
    sampler_cfg = sampler_lib.SamplerConfig() if sampler_cfg is None else sampler_cfg
    mesh = make_mesh(devices)
    n_dev = mesh.devices.size
    if env.num_envs != cfg.num_envs:
        raise ValueError(f"env.num_envs = {env.num_envs} but PPOConfig.num_envs = {cfg.num_envs}")
    if cfg.num_envs % n_dev:
        raise ValueError(f"num_envs = {cfg.num_envs} must be divisible by the number of devices ({n_dev})")
    local_envs = cfg.num_envs // n_dev
    n_local = local_envs * cfg.rollout_len
    if n_local % cfg.num_minibatches:
        raise ValueError(
            f"per-device samples num_envs/devices·rollout_len = {local_envs}·{cfg.rollout_len} = {n_local} "
            f"must be divisible by num_minibatches = {cfg.num_minibatches}"
        )
    mb_size = n_local // cfg.num_minibatches
    num_bins = env.num_bins
    if bin_clip is None:
        bin_clip = getattr(env, "bin_clip", None)
    top_k = min(sampler_cfg.top_k, num_bins)
    norm_cfg = cfg.normalizer_config
    actor_tx = _optimizer(cfg, cfg.actor_lr)
    critic_tx = _optimizer(cfg, cfg.critic_lr)
    steps_per_iteration = cfg.num_envs * cfg.rollout_len
    probs0 = sampler_lib.probabilities(sampler_lib.init(num_bins, sampler_cfg, bin_clip), sampler_cfg)
    env_shapes = jax.eval_shape(env.reset, jax.random.PRNGKey(0), probs0, env_params)
    specs = _state_specs(steps_per_iteration, _env_state_specs(env, cfg.num_envs, env_shapes))

    def normalize(normalizer: norm_lib.NormalizerState, obs: Mapping[str, jax.Array]) -> dict[str, jax.Array]:
        return norm_lib.normalize(normalizer, obs, norm_cfg) if cfg.normalize_obs else dict(obs)

    def actor_apply(params: Any, obs: Mapping[str, jax.Array]) -> tuple[jax.Array, jax.Array, Any]:
        mean, log_std, aux = actor_module.apply(params, obs)
        return mean, jnp.broadcast_to(log_std, mean.shape), aux

    def critic_apply(params: Any, obs: Mapping[str, jax.Array]) -> jax.Array:
        return critic_module.apply(params, obs)

    def psum(x: Any) -> Any:
        return jax.lax.psum(x, AXIS)

    # ---------------------------------------------------------------- per-device iteration body
    def iteration(ts: TrainState, env_params: Any) -> tuple[TrainState, dict[str, jax.Array]]:
        key, k_roll, k_sgd = jax.random.split(ts.key, 3)
        probs = sampler_lib.probabilities(ts.sampler, sampler_cfg)
        env_index = jax.lax.axis_index(AXIS) * local_envs + jnp.arange(local_envs)

        def env_step(carry: tuple[Any, jax.Array], step_key: jax.Array) -> tuple[Any, dict[str, Any]]:
            env_state, ep_ret = carry
            nobs = normalize(ts.normalizer, env_state.obs)
            mean, log_std, _ = actor_apply(ts.actor_params, nobs)
            value = critic_apply(ts.critic_params, nobs)
            keys = jax.vmap(lambda i: jax.random.fold_in(step_key, i))(env_index)
            noise = jax.vmap(lambda k: jax.random.normal(k, mean.shape[1:], mean.dtype))(keys)
            action = mean + jnp.exp(log_std) * noise
            nxt = env.step(env_state, action, probs, env_params)
            ret = ep_ret + nxt.reward
            info = nxt.info
            tr = dict(
                obs=env_state.obs, action=action, log_prob=gaussian_log_prob(action, mean, log_std),
                mean=mean, log_std=log_std, values=value, reward=nxt.reward, done=nxt.done,
                truncation=nxt.truncation, ep_bin=info["episode_bin"], ep_score=info["episode_score"],
                ep_length=info["episode_length"].astype(jnp.float32), ep_return=ret,
                metrics=nxt.metrics,
            )
            return (nxt, ret * (1.0 - nxt.done)), tr

        step_keys = jax.random.split(k_roll, cfg.rollout_len)
        (env_state, ep_ret), traj = jax.lax.scan(env_step, (ts.env_state, ts.episode_return), step_keys)
        bootstrap = critic_apply(ts.critic_params, normalize(ts.normalizer, env_state.obs))

        new_sampler = sampler_lib.update(
            ts.sampler, sampler_cfg, traj["ep_bin"], traj["ep_score"], traj["done"], axis_name=AXIS
        )

        termination = traj["done"] * (1.0 - traj["truncation"])
        adv, returns = compute_gae(
            traj["reward"], traj["values"], bootstrap, termination, traj["truncation"], cfg.gamma,
            cfg.gae_lambda,
        )
        mask = 1.0 - traj["truncation"]
        n_valid = psum(jnp.sum(mask))
        adv_mean = psum(jnp.sum(adv * mask)) / jnp.maximum(n_valid, 1.0)
        adv_var = psum(jnp.sum(jnp.square(adv - adv_mean) * mask)) / jnp.maximum(n_valid, 1.0)
        if cfg.normalize_advantages:
            adv = (adv - adv_mean) / (jnp.sqrt(adv_var) + 1e-8)

        data = dict(
            obs=traj["obs"], action=traj["action"], log_prob=traj["log_prob"], mean=traj["mean"],
            log_std=traj["log_std"], values=traj["values"], advantages=adv, returns=returns, mask=mask,
        )
        data = jax.tree.map(lambda x: x.reshape((n_local,) + x.shape[2:]), data)

        def minibatch_step(carry: tuple[Any, ...], mb: dict[str, Any]) -> tuple[tuple[Any, ...], dict]:
            ap, cp, aos, cos, factor = carry
            mb = dict(mb, obs=normalize(ts.normalizer, mb["obs"]))
            denom = jnp.maximum(psum(jnp.sum(mb["mask"])), 1.0)

            def loss(a: Any, c: Any) -> tuple[jax.Array, dict[str, jax.Array]]:
                return ppo_losses(
                    a, c, mb, actor_apply=actor_apply, critic_apply=critic_apply, cfg=cfg,
                    aux_loss_fn=aux_loss_fn, denom=denom, aux_scale=1.0 / n_dev,
                )

            # pcast: differentiate w.r.t. per-device copies, so the grads are local and the psum explicit.
            a_v, c_v = _to_varying((ap, cp))
            (_, m), (ga, gc) = jax.value_and_grad(loss, argnums=(0, 1), has_aux=True)(a_v, c_v)
            ga, gc, m = psum((ga, gc, m))
            factor = adapt_lr_factor(factor, m["kl"], cfg)
            lr_a, lr_c = cfg.actor_lr * factor, cfg.critic_lr * factor
            ua, aos = actor_tx.update(ga, _set_lr(aos, lr_a), ap)
            uc, cos = critic_tx.update(gc, _set_lr(cos, lr_c), cp)
            m = dict(m, **{"grad_norm/actor": _global_norm(ga), "grad_norm/critic": _global_norm(gc)})
            return (optax.apply_updates(ap, ua), optax.apply_updates(cp, uc), aos, cos, factor), m

        def epoch(carry: tuple[Any, ...], ekey: jax.Array) -> tuple[tuple[Any, ...], dict]:
            perm = jax.random.permutation(ekey, n_local)
            mbs = jax.tree.map(lambda x: x[perm].reshape((cfg.num_minibatches, mb_size) + x.shape[1:]), data)
            return jax.lax.scan(minibatch_step, carry, mbs)

        epoch_keys = jax.random.split(jax.random.fold_in(k_sgd, jax.lax.axis_index(AXIS)), cfg.num_epochs)
        carry0 = (ts.actor_params, ts.critic_params, ts.actor_opt_state, ts.critic_opt_state, ts.lr_factor)
        (ap, cp, aos, cos, factor), sgd_m = jax.lax.scan(epoch, carry0, epoch_keys)

        normalizer = norm_lib.update(ts.normalizer, traj["obs"], axis_name=AXIS) if cfg.normalize_obs else (
            ts.normalizer)

        new_ts = TrainState(
            actor_params=ap, critic_params=cp, actor_opt_state=aos, critic_opt_state=cos,
            normalizer=normalizer, sampler=new_sampler, lr_factor=factor, env_state=env_state,
            episode_return=ep_ret, key=key, iteration=ts.iteration + 1,
            steps_per_iteration=steps_per_iteration,
        )

        # ------------------------------------------------------------ metrics (replicated)
        n_steps = float(cfg.rollout_len * cfg.num_envs)
        done = traj["done"]
        n_ep = psum(jnp.sum(done))

        def ep_mean(x: jax.Array) -> jax.Array:
            return jnp.where(n_ep > 0, psum(jnp.sum(x * done)) / jnp.maximum(n_ep, 1.0), jnp.nan)

        metrics = {k: jnp.mean(v) for k, v in sgd_m.items()}
        new_probs = sampler_lib.probabilities(new_sampler, sampler_cfg)
        hard_f, hard_i = sampler_lib.hardest_bins(new_sampler.difficulty, top_k)
        metrics.update({
            "iteration": new_ts.iteration,
            "reward/mean_step": psum(jnp.sum(traj["reward"])) / n_steps,
            "episode/count": n_ep,
            "episode/length": ep_mean(traj["ep_length"]),
            "episode/return": ep_mean(traj["ep_return"]),
            "episode/score": ep_mean(traj["ep_score"]),
            "episode/truncated_fraction": jnp.where(
                n_ep > 0, psum(jnp.sum(traj["truncation"])) / jnp.maximum(n_ep, 1.0), jnp.nan
            ),
            "value/mean": psum(jnp.sum(traj["values"])) / n_steps,
            "advantage/std": jnp.sqrt(adv_var),
            "policy/std": psum(jnp.sum(jnp.exp(traj["log_std"]))) / (n_steps * traj["log_std"].shape[-1]),
            "lr/factor": factor,
            "lr/actor": cfg.actor_lr * factor,
            "lr/critic": cfg.critic_lr * factor,
            "sampler/entropy": sampler_lib.entropy(new_probs),
            "sampler/max_prob": jnp.max(new_probs),
            "sampler/mean_difficulty": jnp.mean(new_sampler.difficulty),
            "sampler/hardest_bins": hard_i,
            "sampler/hardest_difficulty": hard_f,
        })
        for k, v in traj["metrics"].items():
            per_step = max(1, math.prod(v.shape[2:]))
            metrics[f"env/{k}"] = psum(jnp.sum(v.astype(jnp.float32))) / (n_steps * per_step)
        return new_ts, metrics

    sharded_iteration = jax.shard_map(
        iteration, mesh=mesh, in_specs=(specs, P()), out_specs=(specs, P()), check_vma=False
    )
    jitted_iteration = jax.jit(sharded_iteration, donate_argnums=0)

    def iteration_fn(ts: TrainState) -> tuple[TrainState, dict[str, jax.Array]]:
        # env_params (e.g. the motion library) is a jit argument, not a constant baked into the program.
        return jitted_iteration(ts, env_params)

    # ---------------------------------------------------------------- init
    def init_state(key: jax.Array, env_params: Any) -> TrainState:
        k_env, k_actor, k_critic, k_state = jax.random.split(key, 4)
        sampler_state = sampler_lib.init(num_bins, sampler_cfg, bin_clip)
        env_state = env.reset(k_env, sampler_lib.probabilities(sampler_state, sampler_cfg), env_params)
        obs1 = jax.tree.map(lambda x: x[:1], env_state.obs)
        normalizer = norm_lib.init(jax.tree.map(lambda x: x[0], obs1), norm_cfg)
        nobs1 = normalize(normalizer, obs1)
        actor_params = actor_module.init(k_actor, nobs1)
        critic_params = critic_module.init(k_critic, nobs1)
        return TrainState(
            actor_params=actor_params,
            critic_params=critic_params,
            actor_opt_state=actor_tx.init(actor_params),
            critic_opt_state=critic_tx.init(critic_params),
            normalizer=normalizer,
            sampler=sampler_state,
            lr_factor=jnp.ones((), jnp.float32),
            env_state=env_state,
            episode_return=jnp.zeros((cfg.num_envs,), jnp.float32),
            key=k_state,
            iteration=jnp.zeros((), jnp.int32),
            steps_per_iteration=steps_per_iteration,
        )

    rep = NamedSharding(mesh, P())
    shard = NamedSharding(mesh, P(AXIS))

    def init_fn(key: jax.Array) -> TrainState:
        """Fresh TrainState from a raw uint32 PRNG key (typed keys are converted), placed on the mesh."""
        if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
            key = jax.random.key_data(key)
        shapes = jax.eval_shape(init_state, key, env_params)
        shardings = jax.tree.map(
            lambda spec, sub: jax.tree.map(lambda _: rep if spec == P() else shard, sub),
            specs, shapes, is_leaf=lambda s: isinstance(s, P),
        )
        return jax.jit(init_state, out_shardings=shardings)(key, env_params)

    return init_fn, iteration_fn
