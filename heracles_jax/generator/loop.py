"""The Heracles loop's replanning over a batch of envs, as pure traceable functions: the generator's dense
plan from each robot's pose toward a library frame, padded with library frames to the tracker's reference
buffer. Shared by the batched MJX evaluator (`eval.mjx_rollout`) and the training env with the generator
in the loop (`envs.generated`); the CPU evaluator's per-env loop (`eval.heracles`) does the same on
packed arrays.

    frames = replan_buffer(gen, cfg, rs, lib, frame, last, keys, lookahead, length)   # {field: (n, L, ...)}

Buffer layout after a replan at control step t (frame index f = the env's library frame at t):
plan frames 0 .. H (frame 0 = the robot's current pose, inpainted), then library frames f + H + 1, ...
clamped at `last` (the clip's or window's last frame), `buffer_length` frames in all. The plan heads for
the library frame min(f + lookahead, last); a generator with `model.cond_time` also reads the lookahead
as its time to the target. `sampler_overrides` parses the `k=v,...` sampler options of the CLIs.

The gate (`gated_buffer`, our extension; the paper replans always): the plan only for envs off the
reference (root height error > `height` m or root angle > `tilt` rad to the library frame at t), the
library frames otherwise, as `eval.heracles.GatedPlanner` does on the CPU. The generator runs only when some
env of the batch is off the reference.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp

from heracles_jax import rotations as rot
from heracles_jax.generator import flow
from heracles_jax.generator.config import GeneratorConfig, SamplerConfig
from heracles_jax.generator.densify import RefFrames
from heracles_jax.generator.state import RobotState
from heracles_jax.motion import library as mlib

REF_FIELDS = ("root_pos", "root_quat", "joint_pos", "joint_vel", "root_linvel_b", "root_angvel_b")


def buffer_length(horizon_frames: int, window: int, replan_every: int) -> int:
    """Frames the reference buffer must hold between two replans."""
    return max(horizon_frames + 1, replan_every - 1 + window)


def robot_state(qpos: jax.Array, qpos_adr: jax.Array) -> RobotState:
    """The generator's input pose of every env from MJX qpos (n, nq); `qpos_adr` (29,) the joints' addresses."""
    return RobotState(root_pos=qpos[:, :3], root_quat=qpos[:, 3:7], joint_pos=qpos[:, qpos_adr])


def target_frames(lib: mlib.MotionLibrary, frame: jax.Array, last: jax.Array, lookahead: int) -> RefFrames:
    """The library frame each env's plan heads for: min(frame + lookahead, last) (flat indices, (n,))."""
    f = mlib.get_frame(lib, jnp.minimum(frame + lookahead, last))
    return RefFrames(**{k: getattr(f, k) for k in REF_FIELDS})


def plan_frames_keyed(gen: tuple[Any, Any], cfg: GeneratorConfig, rs: RobotState, target: RefFrames,
                      keys: jax.Array, lookahead: float) -> dict[str, jax.Array]:
    """`flow.plan_one` under vmap with one sampling key per env (keys (n, 2)): dense frames
    {field: (n, H + 1, ...)} from each robot's pose toward its target frame. `gen` = (params, stats)."""
    params, stats = gen

    def one(r: RobotState, f: RefFrames, k: jax.Array) -> RefFrames:
        return flow.plan_one(params, stats, r, f, k, cfg, lookahead).frames

    out = jax.vmap(one)(rs, target, keys)
    return {k: getattr(out, k).astype(jnp.float32) for k in REF_FIELDS}


def episode_keys(cfg: GeneratorConfig, seed: jax.Array, t: jax.Array) -> jax.Array:
    """The evaluators' sampling keys (as eval.heracles.Planner): `flow.episode_key(seed, t)` of each env's
    job seed (seed (n,)) at control step t -> (n, 2)."""
    return jax.vmap(lambda s: flow.episode_key(s, t, cfg.sampler))(seed)


def with_library_tail(frames: dict[str, jax.Array], lib: mlib.MotionLibrary, first: jax.Array,
                      last: jax.Array, length: int) -> dict[str, jax.Array]:
    """The buffer of `length` frames: the plan (n, H + 1, ...), then library frames first, first + 1, ...
    (flat indices, (n,)) clamped at `last` (n,); or the plan's first `length` frames when it is longer."""
    extra = length - frames["root_pos"].shape[1]
    if extra <= 0:
        return {k: v[:, :length] for k, v in frames.items()}
    idx = jnp.minimum(first[:, None] + jnp.arange(extra)[None], last[:, None])
    tail = mlib.get_frame(lib, idx)
    return {k: jnp.concatenate([frames[k], getattr(tail, k)], 1) for k in REF_FIELDS}


def replan_buffer(gen: tuple[Any, Any], cfg: GeneratorConfig, rs: RobotState, lib: mlib.MotionLibrary,
                  frame: jax.Array, last: jax.Array, keys: jax.Array, lookahead: int,
                  length: int) -> dict[str, jax.Array]:
    """Every env's reference buffer after a replan (module docstring): `frame` (n,) the env's current
    library frame, `last` (n,) the frame it clamps at, keys (n, 2) the sampling keys."""
    target = target_frames(lib, frame, last, lookahead)
    plan = plan_frames_keyed(gen, cfg, rs, target, keys, float(max(lookahead, 1)))
    return with_library_tail(plan, lib, frame + cfg.horizon_frames + 1, last, length)


def library_buffer(lib: mlib.MotionLibrary, frame: jax.Array, last: jax.Array,
                   length: int) -> dict[str, jax.Array]:
    """The buffer of a robot that follows the library: frames frame .. frame + length - 1, clamped at last."""
    idx = jnp.minimum(frame[:, None] + jnp.arange(length)[None], last[:, None])
    f = mlib.get_frame(lib, idx)
    return {k: getattr(f, k) for k in REF_FIELDS}


def off_reference(qpos: jax.Array, lib: mlib.MotionLibrary, frame: jax.Array, height: float,
                  tilt: float) -> jax.Array:
    """(n,) bool: root height error > height (m) or root angle > tilt (rad) to the library frame `frame`."""
    ref = mlib.get_frame(lib, frame)
    angle = rot.quat_angle_error(qpos[:, 3:7], ref.root_quat)
    return (jnp.abs(qpos[:, 2] - ref.root_pos[:, 2]) > height) | (angle > tilt)


def gated_buffer(gen: tuple[Any, Any], cfg: GeneratorConfig, qpos: jax.Array, qpos_adr: jax.Array,
                 lib: mlib.MotionLibrary, frame: jax.Array, last: jax.Array, keys: jax.Array, lookahead: int,
                 length: int, height: float, tilt: float) -> tuple[dict[str, jax.Array], jax.Array]:
    """(buffer, off): `replan_buffer` for the envs off the reference, `library_buffer` for the others."""
    off = off_reference(qpos, lib, frame, height, tilt)
    library = library_buffer(lib, frame, last, length)

    def planned(_):
        plan = replan_buffer(gen, cfg, robot_state(qpos, qpos_adr), lib, frame, last, keys, lookahead, length)
        return {k: jnp.where(off.reshape((-1,) + (1,) * (v.ndim - 1)), plan[k], v) for k, v in library.items()}

    return jax.lax.cond(jnp.any(off), planned, lambda _: library, None), off


def planned_buffer(gen: tuple[Any, Any], cfg: GeneratorConfig, qpos: jax.Array, qpos_adr: jax.Array,
                   lib: mlib.MotionLibrary, frame: jax.Array, last: jax.Array, keys: jax.Array, lookahead: int,
                   length: int, gate: tuple[float, float] | None = None) -> tuple[dict[str, jax.Array], jax.Array]:
    """(buffer, planned) of a replan step: `gated_buffer` with gate = (height m, tilt rad), else
    `replan_buffer` for every env (planned all True). The one dispatch of the MJX evaluator and the
    fine-tuning env."""
    if gate is not None:
        return gated_buffer(gen, cfg, qpos, qpos_adr, lib, frame, last, keys, lookahead, length, *gate)
    plan = replan_buffer(gen, cfg, robot_state(qpos, qpos_adr), lib, frame, last, keys, lookahead, length)
    return plan, jnp.ones(qpos.shape[0], bool)


def sampler_overrides(text: str) -> dict[str, Any]:
    """`t_start=0.3,noise_scale=0,fixed_noise=1` -> {name: value} of SamplerConfig fields (typed like the
    field: bools accept 1/0/true/false/yes/no/on/off). Raises ValueError on an unknown key or bad value."""
    fields = {f.name: f for f in dataclasses.fields(SamplerConfig)}
    out: dict[str, Any] = {}
    for kv in filter(None, (s.strip() for s in text.split(","))):
        k, eq, v = kv.partition("=")
        k, v = k.strip(), v.strip()
        if not eq or k not in fields:
            raise ValueError(f"sampler option {kv!r}: expected key=value with key one of {sorted(fields)}")
        out[k] = _typed(k, v, type(getattr(SamplerConfig(), k)))
    SamplerConfig(**out)  # the config's own range checks
    return out


def _typed(key: str, text: str, kind: type) -> Any:
    if kind is bool:
        low = text.lower()
        if low not in ("1", "0", "true", "false", "yes", "no", "on", "off"):
            raise ValueError(f"sampler option {key}={text!r}: not a boolean")
        return low in ("1", "true", "yes", "on")
    try:
        return kind(float(text)) if kind is int and float(text).is_integer() else kind(text)
    except ValueError as e:
        raise ValueError(f"sampler option {key}={text!r}: not a {kind.__name__}") from e


def with_sampler(cfg: GeneratorConfig, overrides: dict[str, Any]) -> GeneratorConfig:
    """`cfg` with its sampler options replaced by `overrides` (sampler_overrides' output)."""
    return cfg.replace(sampler=dataclasses.replace(cfg.sampler, **overrides)) if overrides else cfg
