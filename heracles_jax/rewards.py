"""Tracking rewards (spec §4, Tab. 1a): r_i = w_i·exp(−e_i/σ_i²) with e_i a squared error, plus the three
regularizers. Pure single-env functions over `BodyState`s; the env vmaps them.

Body terms follow BeyondMimic: reference bodies are re-anchored at the robot's root (xy position and
heading of the robot, the reference's root height), so relative body position/orientation measure pose
errors independent of drift; errors are averaged over the 14 tracked bodies.

One optional term outside Tab. 1a (`RewardConfig.joint_pos`, weight 0 = off = the paper's reward): a
joint-position term w·exp(−‖q − q_ref‖²/σ²) on the 29-D joint error, for the recipe experiment of issue #13
item 4 (limbs tracked loosely while CR rises). It adds to the reward, not to the tracking score s_t, so the
adaptive sampler's difficulty means the same with and without it.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp

from heracles_jax import rotations as rot
from heracles_jax.bodystate import BodyState

TERMS = (
    "root_pos", "root_ori", "root_linvel", "root_angvel", "body_pos", "body_ori", "body_linvel", "body_angvel",
)


@dataclasses.dataclass(frozen=True)
class RewardConfig:
    """Weights w and widths σ of Tab. 1a, and the regularizer weights."""

    weights: tuple[float, ...] = (0.1, 0.5, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0)
    sigmas: tuple[float, ...] = (0.30, 0.40, 0.50, 1.00, 0.30, 0.40, 1.00, math.sqrt(math.pi))
    action_rate: float = -0.1
    joint_limit: float = -10.0
    undesired_contact: float = -0.1
    joint_pos: float = 0.0  # weight of the optional joint-position term (module docstring); 0: off
    joint_pos_sigma: float = 1.0  # its σ, rad, on the L2 norm of the 29-D joint error

    def __post_init__(self):
        if len(self.weights) != len(TERMS) or len(self.sigmas) != len(TERMS):
            raise ValueError(f"reward: {len(TERMS)} weights and sigmas expected ({', '.join(TERMS)}), got "
                             f"{len(self.weights)} and {len(self.sigmas)}")
        if self.joint_pos < 0 or not self.joint_pos_sigma > 0:
            raise ValueError(f"reward: joint_pos must be >= 0 and joint_pos_sigma > 0, got {self.joint_pos} and "
                             f"{self.joint_pos_sigma}")

    @property
    def total_weight(self) -> float:
        return float(sum(self.weights))


def anchored_reference(robot: BodyState, ref: BodyState) -> tuple[jax.Array, jax.Array]:
    """Reference body positions/orientations moved to the robot's root xy and heading."""
    dq = rot.quat_mul(rot.quat_yaw_only(robot.root_quat), rot.quat_conj(rot.quat_yaw_only(ref.root_quat)))
    anchor = jnp.concatenate([robot.root_pos[:2], ref.root_pos[2:3]])
    pos = anchor[None] + rot.quat_rotate(dq[None], ref.body_pos - ref.root_pos[None])
    quat = rot.quat_mul(dq[None], ref.body_quat)
    return pos, quat


def tracking_errors(robot: BodyState, ref: BodyState) -> jax.Array:
    """The eight squared errors e_i in TERMS order, (8,)."""
    sq = lambda x: jnp.sum(jnp.square(x), axis=-1)  # noqa: E731
    ref_pos, ref_quat = anchored_reference(robot, ref)
    return jnp.stack([
        sq(robot.root_pos - ref.root_pos),
        jnp.square(rot.quat_angle_error(robot.root_quat, ref.root_quat)),
        sq(robot.root_linvel_w - ref.root_linvel_w),
        sq(robot.root_angvel_w - ref.root_angvel_w),
        jnp.mean(sq(robot.body_pos - ref_pos)),
        jnp.mean(jnp.square(rot.quat_angle_error(robot.body_quat, ref_quat))),
        jnp.mean(sq(robot.body_linvel - ref.body_linvel)),
        jnp.mean(sq(robot.body_angvel - ref.body_angvel)),
    ])


def tracking_terms(robot: BodyState, ref: BodyState, cfg: RewardConfig) -> jax.Array:
    """r_i = w_i·exp(−e_i/σ_i²), (8,)."""
    w = jnp.asarray(cfg.weights)
    s = jnp.asarray(cfg.sigmas)
    return w * jnp.exp(-tracking_errors(robot, ref) / jnp.square(s))


def tracking_score(terms: jax.Array, cfg: RewardConfig) -> jax.Array:
    """Per-step tracking score s_t ∈ [0, 1] for the adaptive sampler: Σ r_i / Σ w_i."""
    return jnp.sum(terms) / cfg.total_weight


def joint_pos_term(joint_pos: jax.Array, ref_joint_pos: jax.Array, cfg: RewardConfig) -> jax.Array:
    """The optional joint-position term w·exp(−‖q − q_ref‖²/σ²) (0 when cfg.joint_pos is 0)."""
    e = jnp.sum(jnp.square(joint_pos - ref_joint_pos), axis=-1)
    return cfg.joint_pos * jnp.exp(-e / cfg.joint_pos_sigma**2)


def action_rate(action: jax.Array, last_action: jax.Array) -> jax.Array:
    return jnp.sum(jnp.square(action - last_action))


def joint_limit_violation(q: jax.Array, lower: jax.Array, upper: jax.Array) -> jax.Array:
    """Σ max(0, q − q_max) + max(0, q_min − q)."""
    return jnp.sum(jnp.maximum(q - upper, 0.0) + jnp.maximum(lower - q, 0.0))
