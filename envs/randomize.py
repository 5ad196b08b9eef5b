"""Domain randomization (spec Tab. 1b) as pure functions of a PRNG key.

Per-env physical parameters (friction, CoM offset, default joint offsets) live in the env state as a small
`DRParams` pytree; `model_for` turns them into that env's model with `tree_replace`, so under `vmap` the
model fields become batched (the MuJoCo Playground `in_axes` pattern, built inside the vmap).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct
from mujoco import mjx

from envs.config import RandomizationConfig
from heracles_jax import robot


@struct.dataclass
class DRParams:
    friction: jax.Array  # () floor/robot friction coefficient
    com_offset: jax.Array  # (3,) CoM shift of `com_body` (m)
    joint_offset: jax.Array  # (29,) default joint position offsets (rad)

    def flat(self) -> jax.Array:
        """Vector for the critic's privileged observation (33,)."""
        return jnp.concatenate([self.friction[None], self.com_offset, self.joint_offset])


def nominal(num_joints: int = robot.NUM_JOINTS) -> DRParams:
    return DRParams(jnp.ones(()), jnp.zeros(3), jnp.zeros(num_joints))


def sample(key: jax.Array, cfg: RandomizationConfig) -> DRParams:
    if not cfg.enabled:
        return nominal()
    k1, k2, k3 = jax.random.split(key, 3)
    lo, hi = cfg.friction
    com = jnp.asarray(cfg.com_offset)
    return DRParams(
        friction=jax.random.uniform(k1, (), minval=lo, maxval=hi),
        com_offset=jax.random.uniform(k2, (3,), minval=-com, maxval=com),
        joint_offset=jax.random.uniform(
            k3, (robot.NUM_JOINTS,), minval=-cfg.default_joint_offset, maxval=cfg.default_joint_offset
        ),
    )


def model_for(mx: mjx.Model, p: DRParams, colliding_geoms: jax.Array, com_body: int) -> mjx.Model:
    """The model of one env: friction on every colliding geom, CoM offset on one body."""
    friction = mx.geom_friction.at[colliding_geoms, 0].set(p.friction)
    ipos = mx.body_ipos.at[com_body].add(p.com_offset)
    return mx.tree_replace({"geom_friction": friction, "body_ipos": ipos})


def push_kick(key: jax.Array, cfg: RandomizationConfig) -> jax.Array:
    """Root velocity kick (6,): world linear xyz, body angular roll/pitch/yaw."""
    hi = jnp.asarray(cfg.push_linvel + cfg.push_angvel)
    return jax.random.uniform(key, (6,), minval=-hi, maxval=hi)


def push_interval(key: jax.Array, cfg: RandomizationConfig, control_dt: float) -> jax.Array:
    lo, hi = cfg.push_interval_s
    return jnp.round(jax.random.uniform(key, (), minval=lo, maxval=hi) / control_dt).astype(jnp.int32)


def reference_noise(key: jax.Array, cfg: RandomizationConfig, window: int) -> tuple[jax.Array, ...]:
    """Command-level perturbations of the reference seen by the policy: joint targets, angular velocity and
    a small root rotation (as a rotation vector), per window frame."""
    k1, k2, k3 = jax.random.split(key, 3)
    u = lambda k, s, a: jax.random.uniform(k, s, minval=-a, maxval=a)  # noqa: E731
    on = 1.0 if cfg.enabled else 0.0
    return (
        on * u(k1, (window, robot.NUM_JOINTS), cfg.ref_joint_pos),
        on * u(k2, (window, 3), cfg.ref_angvel),
        on * u(k3, (window, 3), cfg.ref_root_rot),
    )
