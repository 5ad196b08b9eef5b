"""Our tracking env behind brax's `Env` API (`brax.envs.base`), so that brax's wrappers and trainers run it.

    env = TrackingEnv(EnvConfig.smoke(), num_envs=N)   # N: the batch brax vmaps (sizes MJX-warp's contact pool)
    benv = BraxTrackingEnv(env, env.make_params(library))
    wrapped = wrap_for_training(benv, episode_length=env.cfg.max_episode_steps)
    state = wrapped.reset(jax.random.split(key, N))      # brax.envs.base.State, every leaf (N, ...)
    state = wrapped.step(state, actions)                 # actions (N, 29)

`BraxTrackingEnv` is ONE env (reset(rng) -> State, step(state, action) -> State): brax's VmapWrapper adds the
batch, brax's AutoResetWrapper the resets (TrackingEnv's own auto-reset is bypassed: the adapter calls its
single-env `_reset_one` / `_step_one`). Both calls are TrackingEnv's, with the same keys, so a step of the
adapter equals a step of TrackingEnv from the same state (tests/test_brax_env.py).

State layout:
- `pipeline_state`: `PipelineState(data, info)`, the MJX Data and TrackingEnv's per-episode info (frame,
  step count, DR parameters, proprio history, push timer, ...). AutoResetWrapper puts back an env's *first*
  pipeline_state and obs when it is done, so everything that restarts with an episode lives here.
- `info['rng']`: the env's key, outside pipeline_state so that an auto-reset does not replay the same
  observation noise and pushes; `info['time_out']`: TrackingEnv's truncation (clip end, episode cap).
- `obs`: {'state': the actor observation flattened (default proprio_hist ‖ ref_window, 930 + 410),
  'privileged_state': the critic's `privileged` observation}: brax PPO's asymmetric actor-critic keys
  (`make_ppo_networks(policy_obs_key='state', value_obs_key='privileged_state')`).

What differs from TrackingEnv's own loop (brax's design, not a bug of the adapter): a done env restarts at
its first state, i.e. the same start frame and the same DR parameters (friction, CoM, joint offsets) for the
whole run, where TrackingEnv draws a new start bin and new DR parameters at every reset (brax PPO's
`num_resets_per_eval` re-draws all envs between epochs). Start bins are drawn from `bin_probs` (uniform by
default): brax has no adaptive sampler. brax's EpisodeWrapper marks only its own episode_length as a
truncation; `TimeOutTruncation` (inside `wrap_for_training`) adds ours, so clip ends are not failures.

The motion library is closed over (not a jit argument as in TrackingEnv): jax passes constants above
`jax_embedded_constants_max_bytes` (32 B) to the compiled program as arguments, so the library is not baked
into the program text.
"""

from __future__ import annotations

import copy
import itertools
import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
from brax.envs import base as brax_base
from brax.envs.wrappers import training as brax_training
from flax import struct
from mujoco import mjx

from envs.tracking import EnvParams, TrackingEnv
from heracles_jax.motion import uniform_bin_probs

ACTOR_KEYS = ("proprio_hist", "ref_window")  # the iFSQ actor's observation (heracles_jax.networks.POLICY_OBS_KEYS)
CRITIC_KEYS = ("privileged",)
# TrackingEnv metrics passed on to brax (EpisodeWrapper sums them over an episode; brax's logger divides
# names ending in `_per_step` by the episode length): the mean tracking score s_t is our episode/score.
METRICS = {"score_per_step": "score", "terminated": "terminated", "truncated": "truncated",
           "nonfinite": "nonfinite"}


@struct.dataclass
class PipelineState:
    """What brax's AutoResetWrapper restores at an env's reset: the MJX Data and TrackingEnv's info (no rng)."""

    data: mjx.Data
    info: dict[str, Any]


def flatten_obs(obs: Mapping[str, jax.Array], keys: Sequence[str]) -> jax.Array:
    """One env's observation keys, each flattened, concatenated in the given order -> (D,)."""
    return jnp.concatenate([jnp.reshape(obs[k], (-1,)) for k in keys])


class BraxTrackingEnv(brax_base.Env):
    """One TrackingEnv env as a brax `Env` (module docstring). `sys` is the (nominal) MJX model; brax's
    DomainRandomizationVmapWrapper swaps it for a per-env model, which the step then uses (our own DR, when
    enabled, is applied on top of it: friction set, CoM offset added)."""

    def __init__(self, env: TrackingEnv, params: EnvParams, bin_probs: jax.Array | None = None,
                 actor_keys: Sequence[str] = ACTOR_KEYS, critic_keys: Sequence[str] = CRITIC_KEYS):
        self._env = env
        self._lib = params.lib
        self._probs = uniform_bin_probs(params.lib) if bin_probs is None else jnp.asarray(bin_probs)
        self.actor_keys, self.critic_keys = tuple(actor_keys), tuple(critic_keys)
        self.sys = env.mx

    # ------------------------------------------------------------------ brax API
    def reset(self, rng: jax.Array) -> brax_base.State:
        """Reference-state initialization at a bin ~ bin_probs: TrackingEnv's reset of one env with key `rng`.
        Only qpos/qvel/ctrl of the Data are set, no forward pass (as `TrackingEnv.reset_at`): every physics
        step computes the kinematics before integrating, so the first step is TrackingEnv's (tested), and
        the reset compiles in seconds instead of 20-45 s on a CPU."""
        data, obs, info = self._reset_one(rng)
        rng_next = info.pop("rng")
        zero = jnp.zeros(())
        return brax_base.State(
            pipeline_state=PipelineState(data=data, info=info), obs=self._obs(obs), reward=zero, done=zero,
            metrics={k: zero for k in METRICS}, info={"rng": rng_next, "time_out": zero},
        )

    def step(self, state: brax_base.State, action: jax.Array) -> brax_base.State:
        """One control step of TrackingEnv (physics, pushes, rewards, terminations), without its reset."""
        ps: PipelineState = state.pipeline_state
        info = {**ps.info, "rng": state.info["rng"]}
        data, obs, reward, done, trunc, met, info = self._model_env()._step_one(
            ps.data, info, action, self._lib, jnp.zeros(6))
        rng = info.pop("rng")
        info.pop("push_kick")  # per-step output of _step_one, not episode state
        return state.replace(
            pipeline_state=PipelineState(data=data, info=info), obs=self._obs(obs), reward=reward, done=done,
            metrics={**state.metrics, **{k: met[v] for k, v in METRICS.items()}},  # keys of wrappers kept
            info={**state.info, "rng": rng, "time_out": trunc},
        )

    @property
    def observation_size(self) -> dict[str, tuple[int, ...]]:
        shapes = jax.eval_shape(self.reset, jax.random.PRNGKey(0)).obs
        return {k: v.shape for k, v in shapes.items()}

    @property
    def action_size(self) -> int:
        return self._env.action_size

    @property
    def backend(self) -> str:
        return "mjx"

    @property
    def dt(self) -> float:
        return self._env.control_dt

    @property
    def tracking_env(self) -> TrackingEnv:
        return self._env

    def actor_obs(self, state: jax.Array) -> dict[str, jax.Array]:
        """The actor's observation keys back from obs['state'] (..., D), any leading batch axes: the inverse
        of the flattening, so that a policy of our own (dict observations) acts in this env."""
        shapes = {k: v.shape for k, v in jax.eval_shape(self._reset_one, jax.random.PRNGKey(0))[1].items()}
        sizes = [math.prod(shapes[k]) for k in self.actor_keys]
        if state.shape[-1] != sum(sizes):
            raise ValueError(f"obs['state'] has {state.shape[-1]} entries, the actor keys {self.actor_keys} "
                             f"{sum(sizes)}")
        parts = jnp.split(state, list(itertools.accumulate(sizes))[:-1], axis=-1)
        return {k: x.reshape(state.shape[:-1] + shapes[k]) for k, x in zip(self.actor_keys, parts)}

    # ------------------------------------------------------------------ pieces
    def _reset_one(self, rng: jax.Array) -> tuple[mjx.Data, dict[str, jax.Array], dict[str, Any]]:
        env = self._env
        q0 = jnp.asarray(env.spec.default_qpos, jnp.float32)
        blank = env._blank.replace(qpos=q0, qvel=jnp.zeros(env.mx.nv), ctrl=q0[7:])
        return env._reset_one(rng, blank, self._probs, self._lib)

    def _obs(self, obs: Mapping[str, jax.Array]) -> dict[str, jax.Array]:
        return {"state": flatten_obs(obs, self.actor_keys), "privileged_state": flatten_obs(obs, self.critic_keys)}

    def _model_env(self) -> TrackingEnv:
        """TrackingEnv stepping `self.sys` (a shallow copy with another model when a DR wrapper swapped it)."""
        if self.sys is self._env.mx:
            return self._env
        env = copy.copy(self._env)
        env.mx = self.sys
        return env


class TimeOutTruncation(brax_base.Wrapper):
    """Goes between EpisodeWrapper and AutoResetWrapper: EpisodeWrapper marks only its own episode_length
    as a truncation; this adds TrackingEnv's (info['time_out']: clip end, episode cap), so that brax's GAE
    masks them instead of treating them as failures (as our PPO does)."""

    def step(self, state: brax_base.State, action: jax.Array) -> brax_base.State:
        state = self.env.step(state, action)
        trunc = jnp.maximum(state.info["truncation"], state.info["time_out"])
        return state.replace(info={**state.info, "truncation": trunc})


def wrap_for_training(env: brax_base.Env, episode_length: int = 1000, action_repeat: int = 1,
                      randomization_fn: Callable[[Any], tuple[Any, Any]] | None = None) -> brax_base.Wrapper:
    """brax's `envs.training.wrap` (Vmap or DomainRandomizationVmap, Episode, AutoReset) with
    `TimeOutTruncation` inserted; the signature of brax PPO's `wrap_env_fn`."""
    if randomization_fn is None:
        env = brax_training.VmapWrapper(env)
    else:
        env = brax_training.DomainRandomizationVmapWrapper(env, randomization_fn)
    env = brax_training.EpisodeWrapper(env, episode_length, action_repeat)
    env = TimeOutTruncation(env)
    return brax_training.AutoResetWrapper(env)
