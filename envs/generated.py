"""Tracking with the generator in the loop (issue #16 item 4): PPO on a `TrackingEnv` whose reference
window comes, for a share of the envs, from the flow-matching generator's plans, so the tracker learns to
follow the middleware's references (as the Heracles closed loop feeds them) while it is still rewarded and
terminated against the TRUE motion.

    env = GeneratorMixEnv(EnvConfig.smoke(), num_envs=64, generator=gen_cfg, fraction=0.25)
    params = env.make_params(lib, gen_params, gen_stats)      # MixParams: jit arguments, not constants
    state = env.reset(key, bin_probs, params)
    state = env.step(state, action, bin_probs, params)        # TrackingEnv's API: PPO runs it unchanged

Layout (chosen for cost: the generator runs only where its plans are read):
- Generator slots: the first G = round(fraction · n) envs of the batch a call sees (at least 1 when
  fraction > 0, at most n − 1 when fraction < 1; n = the per-device batch under the trainer's shard_map, so
  every device holds the same share). Which motion a slot tracks is still random: every episode starts at a
  bin drawn by the adaptive sampler. The other envs read the library.
- Replanning: every `replan_every` control steps of a per-batch tick (a step whose incoming tick is a
  multiple replans, the first step included), for the G slots only (`plan_one` under vmap over a static
  slice): from each robot's pose after the step (after an auto-reset: the new episode's start) toward its
  library frame at frame + lookahead (lookahead = the generator's horizon H, clamped at the clip end),
  padded with library frames to the buffer length (`heracles_jax.generator.loop.replan_buffer`, the same
  function as the MJX evaluator). Sampling keys: fold_in of each env's own RNG (the env's RNG stream is
  left as TrackingEnv draws it). The replan costs G plans per `replan_every` steps.
- The window: a slot whose buffer holds a plan of its running episode (`info['planned']`) reads buffer
  frames ptr .. ptr + W − 1 (frame 0 = the replan step); any other env, and a slot from an auto-reset until
  the next replan tick (at most replan_every − 1 steps; its start state lies on the reference), reads the
  library window, exactly as TrackingEnv(reference="library"): a stale plan of the previous episode is never
  read, and with fraction 0 the env equals the library env (same keys, same observations, rewards, dones).
  Training's reference perturbations (DR) are drawn for planned windows as for library ones.
- The gate (`gate=(height, tilt)`, train.tracker `--generator-gate`; as the gated Heracles loop of the
  evaluators, `loop.gated_buffer`): at a replan, only the slots off the reference (root height error > height
  m or root angle > tilt rad to the library frame) get a plan; the others read the library until the next
  replan tick. Without it every slot replans (the paper's loop).
- Rewards, terminations and the critic's privileged observation compare with the library reference.

Metrics (per env, averaged by the trainer as `env/mix/...`): 'mix/generator' (1 on slots: its mean is the
generator-fed share), 'mix/planned' (the share of slots whose window reads a plan), 'mix/score_generator' /
'mix/score_library' and 'mix/terminated_generator' / 'mix/terminated_library': the per-step tracking score
and failure rate, scaled by n/G (n/(n − G)) on the group's envs and 0 elsewhere, so their batch mean is the
group's mean.

`sampler.fixed_noise` (one noise draw per episode) is not honoured: every replan draws fresh noise.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs import randomize
from envs.config import EnvConfig
from envs.tracking import RefBuffer, State, TrackingEnv
from heracles_jax import observations
from heracles_jax import rotations as rot
from heracles_jax.generator import io as generator_io
from heracles_jax.generator import loop
from heracles_jax.generator.config import GeneratorConfig
from heracles_jax.generator.dataset import NormStats
from heracles_jax.motion import library as mlib

PLAN_SALT, OBS_SALT = 0x9E4A, 0x9E4B  # fold_in constants of the plan and window-noise keys


@dataclasses.dataclass(frozen=True)
class GeneratorMixConfig:
    """The generator-in-the-loop options of a tracker run (train.tracker `--generator*`); path "" = off."""

    path: str = ""  # generator run folder or generator.msgpack
    fraction: float = 0.25  # share of envs fed by the generator
    replan_every: int = 2  # control steps between replans (the closed loop's N_exec)
    sampler: tuple[tuple[str, Any], ...] = ()  # SamplerConfig overrides, e.g. (("t_start", 0.3),)
    gate: tuple[float, ...] = ()  # (height m, tilt rad): plans only for slots off the reference; () = always

    def __post_init__(self) -> None:
        if not 0.0 <= self.fraction <= 1.0:
            raise ValueError(f"generator fraction must be in [0, 1], got {self.fraction}")
        if self.replan_every < 1:
            raise ValueError(f"generator replan_every must be >= 1, got {self.replan_every}")
        if self.gate and (len(self.gate) != 2 or min(self.gate) <= 0):
            raise ValueError(f"generator gate must be (height m, tilt rad), both > 0, got {self.gate}")

    @property
    def enabled(self) -> bool:
        return bool(self.path)


@struct.dataclass
class MixParams:
    """EnvParams plus the generator's arrays (replicated across devices, passed as jit arguments)."""

    lib: mlib.MotionLibrary
    gen_params: Any
    gen_stats: NormStats


def generator_slots(n: int, fraction: float) -> int:
    """G, the generator-fed envs of a batch of n: round(fraction · n), >= 1 if fraction > 0, <= n − 1 if
    fraction < 1."""
    if fraction <= 0.0:
        return 0
    if fraction >= 1.0:
        return n
    return int(min(n - 1, max(1, round(fraction * n))))


class GeneratorMixEnv(TrackingEnv):
    """TrackingEnv (buffer mode) whose first G envs read the generator's plans (module docstring)."""

    def __init__(self, cfg: EnvConfig, num_envs: int, generator: GeneratorConfig, fraction: float = 0.25,
                 replan_every: int = 2, gate: tuple[float, ...] = ()):
        GeneratorMixConfig(fraction=fraction, replan_every=replan_every, gate=tuple(gate))  # range checks
        self.gen_cfg = generator
        self.fraction, self.replan_every = float(fraction), int(replan_every)
        self.gate = tuple(float(x) for x in gate)
        self.lookahead = int(generator.horizon_frames)
        super().__init__(cfg, num_envs, reference="buffer",
                         buffer_len=loop.buffer_length(self.lookahead, cfg.window, self.replan_every))
        self._qadr = np.asarray(self.spec.qpos_adr)

    def make_params(self, lib: mlib.MotionLibrary, gen_params: Any = None,
                    gen_stats: NormStats | None = None) -> MixParams:
        """The library and the generator's params + normalization stats (required when fraction > 0)."""
        if self.fraction > 0 and (gen_params is None or gen_stats is None):
            raise ValueError("GeneratorMixEnv.make_params: fraction > 0 needs the generator's params and stats")
        return MixParams(lib=super().make_params(lib).lib, gen_params=gen_params, gen_stats=gen_stats)

    def slots(self, n: int) -> int:
        """Generator-fed envs of a batch of n (the first ones)."""
        return generator_slots(n, self.fraction)

    # ------------------------------------------------------------------ TrackingEnv hooks
    def _start_at(self, keys, data, b, idx, lib):
        data, obs, info = super()._start_at(keys, data, b, idx, lib)
        return data, obs, dict(info, planned=jnp.zeros((), bool), tick=jnp.zeros((), jnp.int32))

    def _ref_window(self, info: dict, lib: mlib.MotionLibrary) -> RefBuffer:
        """The buffer window where the running episode holds a plan, else the library window."""
        buf: RefBuffer = info["ref_buf"]
        f = mlib.get_frame(lib, mlib.future_window_indices(lib, info["frame"], self.cfg.window))
        lib_win = RefBuffer(ptr=buf.ptr, **{k: getattr(f, k) for k in loop.REF_FIELDS})
        if "planned" not in info:  # inside a reset: no plan yet
            return lib_win
        return jax.tree.map(lambda a, b: jnp.where(info["planned"], a, b), self._buffer_window(buf, buf.ptr),
                            lib_win)

    def _empty_metrics(self, n: int) -> dict[str, jax.Array]:
        return {**super()._empty_metrics(n), **{k: jnp.zeros(n) for k in self._mix_keys()}}

    # ------------------------------------------------------------------ the loop
    def step(self, state: State, action: jax.Array, bin_probs: jax.Array, params: MixParams,
             kick: jax.Array | None = None) -> State:
        """TrackingEnv.step (physics, rewards vs the library, auto-reset), then the slots' replan when due."""
        tick = state.info["tick"]
        state = super().step(state, action, bin_probs, params, kick)
        n = action.shape[0]
        g = self.slots(n)
        info, obs = dict(state.info, tick=tick + 1), dict(state.obs)
        if g:
            cur = (info["ref_buf"], obs["ref_window"], info["planned"])
            new = jax.lax.cond(tick[0] % self.replan_every == 0,
                               lambda c: self._replan(c, info, state.data.qpos, params, g), lambda c: c, cur)
            info["ref_buf"], obs["ref_window"], info["planned"] = new
        met = {**state.metrics, **self._mix_metrics(state.metrics, n, g, info["planned"])}
        return state.replace(info=info, obs=obs, metrics=met)

    def _replan(self, cur: tuple, info: dict, qpos: jax.Array, params: MixParams, g: int) -> tuple:
        """(ref_buf, ref_window obs, planned) with the first g envs replanned from their pose `qpos`."""
        buf, window, planned = cur
        frame, rng, q = info["frame"][:g], info["rng"][:g], qpos[:g]
        salt = lambda s: jax.vmap(lambda k: jax.random.fold_in(k, s))(rng)  # noqa: E731
        gen, last = (params.gen_params, params.gen_stats), mlib.clip_last_index(params.lib, frame)
        # with the gate, library frames for the slots on the reference (their window = the library window)
        frames, on_plan = loop.planned_buffer(gen, self.gen_cfg, q, self._qadr, params.lib, frame, last,
                                              salt(PLAN_SALT), self.lookahead, self.buffer_len, self.gate or None)
        new = RefBuffer(ptr=jnp.zeros(g, jnp.int32), **frames)
        win = jax.vmap(self._window_obs)(salt(OBS_SALT), new, q[:, 3:7])
        buf = jax.tree.map(lambda full, part: full.at[:g].set(part.astype(full.dtype)), buf, new)
        return buf, window.at[:g].set(win), planned.at[:g].set(on_plan)

    def _window_obs(self, key: jax.Array, buf: RefBuffer, robot_quat: jax.Array) -> jax.Array:
        """The actor's 'ref_window' from buffer frames 0 .. W − 1 with training's reference perturbations
        (as TrackingEnv._observe)."""
        cfg = self.cfg
        w = self._buffer_window(buf, jnp.zeros((), jnp.int32))
        dq, dw, drot = randomize.reference_noise(key, cfg.randomization, cfg.window)
        w = dataclasses.replace(w, joint_pos=w.joint_pos + dq, root_angvel_b=w.root_angvel_b + dw,
                                root_quat=rot.quat_mul(w.root_quat, rot.rotvec_to_quat(drot)))
        return observations.reference_window(w, robot_quat, cfg.height_obs, cfg.anchor_frame)

    # ------------------------------------------------------------------ metrics
    def _mix_keys(self) -> list[str]:
        keys = ["mix/generator"]
        if self.fraction > 0:
            keys += ["mix/score_generator", "mix/terminated_generator", "mix/planned"]
        if self.fraction < 1:
            keys += ["mix/score_library", "mix/terminated_library"]
        return keys

    def _mix_metrics(self, met: dict[str, jax.Array], n: int, g: int, planned: jax.Array
                     ) -> dict[str, jax.Array]:
        """Per-env metrics whose batch means are the generator-fed share, each group's means and the share
        of the generator-fed envs whose window reads a plan ('mix/planned': below 1 after auto-resets and,
        with the gate, for slots on the reference)."""
        gen = (jnp.arange(n) < g).astype(jnp.float32)
        out = {"mix/generator": gen}
        if g:
            out["mix/planned"] = planned.astype(jnp.float32) * gen * (n / g)
        groups = {"generator": (gen, n / max(g, 1)), "library": (1.0 - gen, n / max(n - g, 1))}
        for name, (mask, scale) in groups.items():
            if f"mix/score_{name}" in self._mix_keys():
                out[f"mix/score_{name}"] = met["score"] * mask * scale
                out[f"mix/terminated_{name}"] = met["terminated"] * mask * scale
        return out


def make_env(cfg: EnvConfig, num_envs: int, mix: GeneratorMixConfig, lib: mlib.MotionLibrary
             ) -> tuple[TrackingEnv, Any]:
    """(env, env_params): a TrackingEnv when `mix` is off, else a GeneratorMixEnv with the generator loaded
    from `mix.path` (sampler overrides applied; its params and stats go into the env params)."""
    if not mix.enabled:
        env = TrackingEnv(cfg, num_envs)
        return env, env.make_params(lib)
    gen_params, gen_stats, gen_cfg = generator_io.load_generator(mix.path)
    env = GeneratorMixEnv(cfg, num_envs, loop.with_sampler(gen_cfg, dict(mix.sampler)), mix.fraction,
                          mix.replan_every, mix.gate)
    return env, env.make_params(lib, gen_params, gen_stats)
