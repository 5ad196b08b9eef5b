"""ONNX export of the generator's replan step (`python -m eval.export --generator DIR --out generator.onnx`).

One call = one replan of the Heracles closed loop (`heracles_jax.generator.flow.plan_one`, the function the
evaluator jits), fixed shapes, float32, world frame, quaternions wxyz:
  inputs   root_pos (3), root_quat (4), joint_pos (29): the robot's current pose;
           ref_root_pos (3), ref_root_quat (4), ref_joint_pos (29), ref_root_lin_vel_b (3): the reference
           frame the plan heads for (the evaluator passes the library frame `lookahead` = H frames ahead;
           the 35-D model reads the velocity, the 38-D one ignores it);
           lookahead (1): frames to that reference frame (read only by a `model.cond_time` generator);
           noise (1, K, D): the standard-normal draw of the flow sampler (K = 8 keyframes, D = state_dim);
           `jax.random.normal(flow.episode_key(seed, t), (1, K, D))` reproduces the evaluator's plan at step
           t. It is an input because jax2onnx 0.17.1 converts threefry wrongly (fold_in and random_bits
           give other numbers than JAX), so the graph cannot draw the same noise itself.
  outputs  plan_root_pos (H+1, 3), plan_root_quat (H+1, 4), plan_joint_pos, plan_joint_vel (H+1, 29),
           plan_root_lin_vel_b, plan_root_ang_vel_b (H+1, 3): the dense 50 Hz frames from the current state
           (frame 0) to the end of the horizon, the rows the tracker's reference window reads.
"""

from __future__ import annotations

import contextlib
import importlib
import pathlib
from collections.abc import Iterator
from typing import Any

import jax
import jax.numpy as jnp

from eval.export import OPSET, require_deploy, to_onnx
from eval.policy import Generator, load_generator
from heracles_jax import robot

INPUTS = ("root_pos", "root_quat", "joint_pos", "ref_root_pos", "ref_root_quat", "ref_joint_pos",
          "ref_root_lin_vel_b", "lookahead", "noise")
OUTPUTS = ("plan_root_pos", "plan_root_quat", "plan_joint_pos", "plan_joint_vel", "plan_root_lin_vel_b",
           "plan_root_ang_vel_b")
_FIELDS = ("root_pos", "root_quat", "joint_pos", "joint_vel", "root_linvel_b", "root_angvel_b")


def load(path: str | pathlib.Path) -> Generator:
    return load_generator(path)


def _sign_continuous_unrolled(quats: jax.Array) -> jax.Array:
    """densify.sign_continuous without jnp.cumprod (ONNX CumProd has no onnxruntime kernel): the running
    product of K static ±1 flips, unrolled (exact: products of ±1)."""
    d = jnp.sum(quats[1:] * quats[:-1], axis=-1)
    flips = jnp.where(d < 0, -1.0, 1.0).astype(quats.dtype)
    signs = [jnp.ones((), quats.dtype)]
    for i in range(quats.shape[0] - 1):
        signs.append(signs[-1] * flips[i])
    return quats * jnp.stack(signs)[:, None]


class _JaxWithNoise:
    """flow's `jax` module while tracing, except that jax.random.normal returns the given noise."""

    def __init__(self, noise: jax.Array):
        self.random = _RandomWithNoise(noise)

    def __getattr__(self, name: str) -> Any:
        return getattr(jax, name)


class _RandomWithNoise:
    def __init__(self, noise: jax.Array):
        self.noise = noise

    def normal(self, key, shape=(), dtype=jnp.float32):
        return jnp.reshape(self.noise, shape).astype(dtype)

    def __getattr__(self, name: str) -> Any:
        return getattr(jax.random, name)


@contextlib.contextmanager
def onnx_friendly(noise: jax.Array | None = None) -> Iterator[None]:
    """While tracing for ONNX: the generator's one op without an onnxruntime kernel swapped for an
    equivalent (above), and with `noise`, the sampler's normal draw taken from that array."""
    densify = importlib.import_module("heracles_jax.generator.densify")  # the package exports densify()
    flow = importlib.import_module("heracles_jax.generator.flow")
    saved = densify.sign_continuous, flow.sign_continuous, flow.jax
    densify.sign_continuous = flow.sign_continuous = _sign_continuous_unrolled
    if noise is not None:
        flow.jax = _JaxWithNoise(noise)
    try:
        yield
    finally:
        densify.sign_continuous, flow.sign_continuous, flow.jax = saved


def replan_fn(gen: Generator):
    """The exported function (INPUTS -> OUTPUTS) and its input specs."""
    from heracles_jax.generator import flow
    from heracles_jax.generator.densify import RefFrames
    from heracles_jax.generator.state import RobotState

    cfg = flow._inference_cfg(gen.cfg)  # noqa: SLF001 - the config flow.replan itself runs
    nj = robot.NUM_JOINTS

    def fn(root_pos, root_quat, joint_pos, ref_root_pos, ref_root_quat, ref_joint_pos, ref_linvel_b,
           lookahead, noise):
        rs = RobotState(root_pos=root_pos, root_quat=root_quat, joint_pos=joint_pos)
        ref = RefFrames(root_pos=ref_root_pos, root_quat=ref_root_quat, joint_pos=ref_joint_pos,
                        joint_vel=jnp.zeros(nj, jnp.float32), root_linvel_b=ref_linvel_b,
                        root_angvel_b=jnp.zeros(3, jnp.float32))
        with onnx_friendly(noise):
            plan = flow.plan_one(gen.params, gen.stats, rs, ref, jax.random.PRNGKey(0), cfg, lookahead[0])
        return tuple(getattr(plan.frames, f) for f in _FIELDS)

    f32 = lambda *s: jax.ShapeDtypeStruct(s, jnp.float32)  # noqa: E731
    specs = [f32(3), f32(4), f32(nj), f32(3), f32(4), f32(nj), f32(3), f32(1),
             f32(1, cfg.num_keyframes, cfg.state_dim)]
    return fn, specs


def noise_for(gen: Generator, seed: int, t: int) -> jax.Array:
    """The `noise` input that reproduces the evaluator's replan at control step t of an episode with `seed`."""
    from heracles_jax.generator import flow

    c = gen.cfg
    return jax.random.normal(flow.episode_key(seed, t, c.sampler), (1, c.num_keyframes, c.state_dim))


def generator_metadata(gen: Generator) -> dict[str, Any]:
    c = gen.cfg
    return dict(generator_path=gen.path, state_dim=str(c.state_dim), horizon_frames=str(c.horizon_frames),
                num_keyframes=str(c.num_keyframes), fps=f"{c.fps:g}", cond_time=str(bool(c.model.cond_time)),
                sampler=str(c.sampler), joint_names=",".join(robot.JOINT_NAMES), opset=str(OPSET))


def write_generator(gen: Generator, out: str | pathlib.Path) -> pathlib.Path:
    require_deploy()
    fn, specs = replan_fn(gen)
    return to_onnx(fn, specs, INPUTS, OUTPUTS, generator_metadata(gen), out, "heracles_generator_replan")


def export_generator(path: str | pathlib.Path, out: str | pathlib.Path) -> pathlib.Path:
    return write_generator(load(path), out)
