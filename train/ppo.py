"""PPO for the tracker (spec §8): pure losses, one fully jitted training iteration, data-parallel.

One iteration (`iteration_fn`, a single jitted program, no host round-trip):
  1. rollout: `rollout_len` env steps as a lax.scan; Gaussian policy a = μ + σ·ε (no tanh; clipping
     actions is the env's job); the behaviour log-prob, μ, log σ and V(s) are stored per step.
  2. sampler: the episodes that ended during the rollout update the adaptive bin sampler
     (heracles_jax.sampler); the new reset distribution is used from the next iteration on.
  3. GAE (compute_gae) over the rollout, bootstrapped with V(s_T).
  4. num_epochs × num_minibatches SGD steps (nested lax.scan) on shuffled (time, env) samples, with the
     KL-adaptive learning rate, separate Adam optimizers for actor and critic, each grad-clipped. With
     grad_chunks = K a minibatch's gradient is summed over K micro-batches (a lax.scan): the same step at
     1/K of the backward pass's live activations.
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
(actor_lr·f, critic_lr·f, their ratio fixed; critic_lr_follows_kl=False keeps the critic's lr fixed), clamped so
the ACTOR lr stays in [lr_min, lr_max].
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
done, and 'step_bin' (the bin each env is in after the step, before an auto-reset; the sampler's failure
difficulty counts visits and failures there). An optional env attribute `bin_clip` (num_bins,) ints tells
the sampler which bins belong to the same clip (kernel smoothing stops at clip boundaries).

Multi-host: call jax.distributed.initialize() first in every process, then pass devices=jax.devices()
(all hosts' devices) to make_train_fns. The mesh then spans the hosts, each process owns the env shards of
its local devices, the same psums run over the interconnect, and init_fn (same key in every process)
builds global arrays through jit out_shardings. The metrics are replicated: read them from
`x.addressable_data(0)` on any process (log on process 0); orbax checkpointing needs every process to call
save/restore. Not tested here.
"""
from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from heracles_jax import normalizer as norm_lib
from heracles_jax import sampler as sampler_lib
from train.ppo_math import (  # noqa: F401  (re-exported: the public PPO API lives here)
    AuxLossFn,
    PPOConfig,
    adapt_lr_factor,
    compute_gae,
    default_aux_loss,
    gaussian_entropy,
    gaussian_kl,
    gaussian_log_prob,
    ppo_losses,
)
from train.ppo_phases import AXIS, Parts, TrainState, advantages, iteration, minibatch_step, rollout
from train.ppo_phases import after_rollout as _after_rollout

# ----------------------------------------------------------------------------------------------------
# Training state, and the portable learner part of it
# ----------------------------------------------------------------------------------------------------


LEARNER_FIELDS = ("actor_params", "critic_params", "actor_opt_state", "critic_opt_state", "normalizer",
                  "sampler", "lr_factor", "key", "iteration")


def learner_state(ts: TrainState) -> dict[str, Any]:
    """The portable part of a TrainState: everything but the envs (params, both optimizer states, the
    normalizer, the bin sampler, the lr factor, RNG and iteration). Small (no per-env leaf), so it
    leaves the GPU machine; `with_learner` puts it into a fresh state whose envs restart by RSI."""
    return {name: getattr(ts, name) for name in LEARNER_FIELDS}


def with_learner(ts: TrainState, learner: Mapping[str, Any]) -> TrainState:
    """`ts` (e.g. a fresh init_fn state: new envs, zero episode returns) with its learner fields taken from
    `learner`, each leaf placed like the one it replaces (replicated on the mesh). Shapes must match."""
    missing = set(LEARNER_FIELDS) - set(learner)
    if missing:
        raise ValueError(f"learner state lacks {sorted(missing)}")

    def place(path, cur, new):
        new = np.asarray(new)
        if new.shape != cur.shape or new.dtype != cur.dtype:
            raise ValueError(f"learner leaf {jax.tree_util.keystr(path)}: {new.shape} {new.dtype} != "
                             f"current {cur.shape} {cur.dtype}")
        return jax.device_put(new, cur.sharding)

    fields = {name: jax.tree_util.tree_map_with_path(place, getattr(ts, name), learner[name])
              for name in LEARNER_FIELDS}
    return ts.replace(**fields)


InitFn = Callable[[jax.Array], TrainState]
IterationFn = Callable[[TrainState], tuple[TrainState, dict[str, jax.Array]]]


def _optimizer(cfg: PPOConfig, lr: float) -> optax.GradientTransformation:
    def make(learning_rate: float) -> optax.GradientTransformation:
        return optax.chain(
            optax.clip_by_global_norm(cfg.max_grad_norm), optax.adam(learning_rate, eps=cfg.adam_eps)
        )

    return optax.inject_hyperparams(make)(learning_rate=lr)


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


# ----------------------------------------------------------------------------------------------------
# Building the jitted functions
# ----------------------------------------------------------------------------------------------------


def xla_cost(lowered: Any, compiled: Any, trips: int = 1) -> dict[str, Any]:
    """XLA's cost analysis of one program: FLOPs of the lowered program (before the backend's passes, the
    same on every backend: XLA:GPU's count of the compiled program misses the GEMMs it hands to cuBLAS,
    jax-ml/jax#22249; the compiled count where jax gives none before them) and the bytes the compiled program
    reads and writes. XLA counts a loop's body once: `trips` scales both for a program that is one loop run
    that many times (the grad_chunks micro-batches of a minibatch; the work outside the loop is small)."""
    first = lambda c: c[0] if isinstance(c, (list, tuple)) else c  # noqa: E731  (a dict, or a list of one)
    cost, done = first(lowered.cost_analysis()), first(compiled.cost_analysis()) or {}
    return {"flops": trips * float((cost or done).get("flops", float("nan"))),
            "flops_source": "lowered" if cost else "compiled",
            "bytes_accessed": trips * float(done.get("bytes accessed", 0.0))}


def _parts(env: Any, actor_module: nn.Module, critic_module: nn.Module, cfg: PPOConfig,
           aux_loss_fn: AuxLossFn | None, sampler_cfg: sampler_lib.SamplerConfig, n_dev: int) -> Parts:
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
    if (n_local // cfg.num_minibatches) % cfg.grad_chunks:
        raise ValueError(f"minibatch size {n_local // cfg.num_minibatches} must be divisible by grad_chunks = "
                         f"{cfg.grad_chunks}")
    return Parts(
        env=env, cfg=cfg, actor_module=actor_module, critic_module=critic_module, aux_loss_fn=aux_loss_fn,
        sampler_cfg=sampler_cfg, actor_tx=_optimizer(cfg, cfg.actor_lr), critic_tx=_optimizer(cfg, cfg.critic_lr),
        n_dev=n_dev, local_envs=local_envs, n_local=n_local, mb_size=n_local // cfg.num_minibatches,
        top_k=min(sampler_cfg.top_k, env.num_bins), steps_per_iteration=cfg.num_envs * cfg.rollout_len,
    )


def _init_state(p: Parts, bin_clip: Any, key: jax.Array, env_params: Any) -> TrainState:
    k_env, k_actor, k_critic, k_state = jax.random.split(key, 4)
    sampler_state = sampler_lib.init(p.env.num_bins, p.sampler_cfg, bin_clip)
    env_state = p.env.reset(k_env, sampler_lib.probabilities(sampler_state, p.sampler_cfg), env_params)
    obs1 = jax.tree.map(lambda x: x[:1], env_state.obs)
    normalizer = norm_lib.init(jax.tree.map(lambda x: x[0], obs1), p.cfg.normalizer_config)
    nobs1 = p.normalize(normalizer, obs1)
    actor_params = p.actor_module.init(k_actor, nobs1)
    critic_params = p.critic_module.init(k_critic, nobs1)
    return TrainState(
        actor_params=actor_params, critic_params=critic_params, actor_opt_state=p.actor_tx.init(actor_params),
        critic_opt_state=p.critic_tx.init(critic_params), normalizer=normalizer, sampler=sampler_state,
        lr_factor=jnp.ones((), jnp.float32), env_state=env_state,
        episode_return=jnp.zeros((p.cfg.num_envs,), jnp.float32), key=k_state,
        iteration=jnp.zeros((), jnp.int32), steps_per_iteration=p.steps_per_iteration,
    )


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
    phases: bool = False,
) -> tuple[InitFn, IterationFn] | tuple[InitFn, IterationFn, dict[str, Callable]]:
    """Build (init_fn(key) -> TrainState, iteration_fn(TrainState) -> (TrainState, metrics)).

    iteration_fn is jitted and DONATES its input state (do not reuse a state after passing it); it returns
    replicated metric arrays (mostly scalars; 'sampler/hardest_bins' and 'sampler/hardest_difficulty' are
    (top_k,); episode means are NaN when no episode ended). `bin_clip` (num_bins,) ints overrides
    env.bin_clip; `devices` defaults to jax.local_devices(). See the module docstring for the algorithm.
    phases=True also returns the iteration split into separately jitted phases for profiling (`make bench`):
    {'rollout': ts -> (ts, traj, bootstrap), 'update': (ts, traj, bootstrap) -> (ts, metrics)}; the two
    compose to exactly one iteration (same keys, same result), without donation. 'advantages' (same
    inputs as 'update' -> the flat SGD samples) is the GAE part of 'update' alone. 'sgd_cost' (ts -> dict)
    is XLA's FLOP and byte count of one compiled SGD step, per device (`make bench`'s roofline).
    """
    sampler_cfg = sampler_lib.SamplerConfig() if sampler_cfg is None else sampler_cfg
    mesh = make_mesh(devices)
    p = _parts(env, actor_module, critic_module, cfg, aux_loss_fn, sampler_cfg, mesh.devices.size)
    if bin_clip is None:
        bin_clip = getattr(env, "bin_clip", None)
    probs0 = sampler_lib.probabilities(sampler_lib.init(env.num_bins, sampler_cfg, bin_clip), sampler_cfg)
    env_shapes = jax.eval_shape(env.reset, jax.random.PRNGKey(0), probs0, env_params)
    specs = _state_specs(p.steps_per_iteration, _env_state_specs(env, cfg.num_envs, env_shapes))

    def shard(fn: Callable, in_specs: tuple, out_specs: Any) -> Callable:
        return jax.shard_map(fn, mesh=mesh, in_specs=in_specs, out_specs=out_specs, check_vma=False)

    jitted = jax.jit(shard(lambda ts, ep: iteration(p, ts, ep), (specs, P()), (specs, P())), donate_argnums=0)

    def iteration_fn(ts: TrainState) -> tuple[TrainState, dict[str, jax.Array]]:
        # env_params (e.g. the motion library) is a jit argument, not a constant baked into the program.
        return jitted(ts, env_params)

    rep, split = NamedSharding(mesh, P()), NamedSharding(mesh, P(AXIS))

    def init_fn(key: jax.Array) -> TrainState:
        """Fresh TrainState from a raw uint32 PRNG key (typed keys are converted), placed on the mesh."""
        if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
            key = jax.random.key_data(key)
        fn = lambda k, ep: _init_state(p, bin_clip, k, ep)  # noqa: E731
        shapes = jax.eval_shape(fn, key, env_params)
        shardings = jax.tree.map(
            lambda spec, sub: jax.tree.map(lambda _: rep if spec == P() else split, sub),
            specs, shapes, is_leaf=lambda s: isinstance(s, P),
        )
        return jax.jit(fn, out_shardings=shardings)(key, env_params)

    if not phases:
        return init_fn, iteration_fn
    return init_fn, iteration_fn, _phase_fns(p, specs, shard, env_params)


def _phase_fns(p: Parts, specs: TrainState, shard: Callable, env_params: Any) -> dict[str, Callable]:
    """The iteration as two jitted programs, rollout then update (see make_train_fns(phases=True))."""
    traj_spec, boot_spec = P(None, AXIS), P(AXIS)

    def roll(ts: TrainState, ep: Any):
        key, k_roll, _ = jax.random.split(ts.key, 3)
        probs = sampler_lib.probabilities(ts.sampler, p.sampler_cfg)
        env_state, ep_ret, traj, bootstrap = rollout(p, ts, ep, k_roll, probs)
        return ts.replace(env_state=env_state, episode_return=ep_ret), traj, bootstrap

    def update(ts_after: TrainState, traj: dict, bootstrap: jax.Array):
        key, _, k_sgd = jax.random.split(ts_after.key, 3)
        return _after_rollout(p, ts_after, ts_after.env_state, ts_after.episode_return, traj, bootstrap,
                              k_sgd, key)

    def adv(ts_after: TrainState, traj: dict, bootstrap: jax.Array):
        return advantages(p, ts_after.normalizer, traj, bootstrap)[0]

    roll_j = jax.jit(shard(roll, (specs, P()), (specs, traj_spec, boot_spec)))
    update_j = jax.jit(shard(update, (specs, traj_spec, boot_spec), (specs, P())))
    adv_j = jax.jit(shard(adv, (specs, traj_spec, boot_spec), P(AXIS)))
    step_j = jax.jit(shard(lambda c, mb: minibatch_step(p, c, mb), (P(), P(AXIS)), (P(), P())))

    def sgd_cost(ts: TrainState) -> dict[str, float]:
        """XLA's cost analysis of one SGD step (forward + backward of actor and critic on one minibatch, both
        Adam updates), on one device; nothing runs (shapes only). FLOPs from the program before the backend's
        passes, the same on every backend: XLA:GPU's count of the compiled program misses the GEMMs it hands to
        cuBLAS (jax-ml/jax#22249; 3.7 of the 9.5 MFLOP per sample of the gpu preset on an H200), XLA:CPU's
        equals this one. Bytes from the compiled program (after fusion). Counted over all grad_chunks
        micro-batches (`xla_cost`)."""
        data = jax.eval_shape(adv_j, *jax.eval_shape(roll_j, ts, env_params))
        mb = jax.tree.map(lambda x: jax.ShapeDtypeStruct((p.mb_size * p.n_dev,) + x.shape[1:], x.dtype), data)
        carry = (ts.actor_params, ts.critic_params, ts.actor_opt_state, ts.critic_opt_state, ts.lr_factor)
        lowered = step_j.lower(carry, mb)
        return {**xla_cost(lowered, lowered.compile(), trips=p.cfg.grad_chunks),
                "samples": p.mb_size, "steps_per_iteration": p.cfg.num_epochs * p.cfg.num_minibatches}

    return {"rollout": lambda ts: roll_j(ts, env_params), "update": update_j, "advantages": adv_j,
            "sgd_cost": sgd_cost}
