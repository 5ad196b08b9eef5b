"""The generator's state space (38-D or 35-D) and the heading-canonical frame it lives in.

State vector layout (spec §7):
  38-D: [joint_pos (29), root_pos (3), root Rot6D (6)]
  35-D: [joint_pos (29), root Rot6D (6)]            (no root position)

Canonical frame. Every state of one training tuple or one replan is expressed in the frame of the START
(current) state: translated by the start's ground position (x0, y0, 0) and rotated by minus its heading.
Height stays absolute (it matters for falls). The model is therefore invariant to world heading and
ground position; the same canonicalization is applied when building the dataset and in `replan`.

Heading. `heading_yaw` is the yaw of the pelvis LATERAL (y) axis projected on the ground, rotated by
-90 deg, not the ZYX yaw of the forward (x) axis. Any heading has a singular orientation; the ZYX one is
singular when the pelvis x-axis is vertical, i.e. lying on the back or the front - exactly the
fall-and-recovery states. The lateral axis is vertical only when the pelvis lies on its side. For an
upright pelvis with no roll both definitions agree.
"""

from __future__ import annotations

from typing import Any

import jax.numpy as jnp
from flax import struct

from heracles_jax import robot
from heracles_jax import rotations as rot

NJ = robot.NUM_JOINTS
Array = Any


@struct.dataclass
class RobotState:
    """Raw robot (or reference) pose in the world: root_pos (..., 3), root_quat (..., 4) wxyz,
    joint_pos (..., 29) in robot.JOINT_NAMES order."""

    root_pos: Array
    root_quat: Array
    joint_pos: Array


def joint_slice(state_dim: int) -> slice:
    return slice(0, NJ)


def pos_slice(state_dim: int) -> slice | None:
    """Root-position channels (None for the 35-D state)."""
    return slice(NJ, NJ + 3) if state_dim == 38 else None


def rot_slice(state_dim: int) -> slice:
    return slice(NJ + 3, NJ + 9) if state_dim == 38 else slice(NJ, NJ + 6)


def check_state_dim(state_dim: int) -> None:
    if state_dim not in (38, 35):
        raise ValueError(f"state_dim must be 38 or 35; got {state_dim}")


def heading_yaw(q: Array) -> Array:
    """Heading (rad) from the pelvis lateral axis: atan2(-y_w[0], y_w[1]) with y_w = R(q) e_y."""
    y_w = rot.quat_rotate(q, jnp.asarray([0.0, 1.0, 0.0], dtype=jnp.result_type(q, jnp.float32)))
    return jnp.arctan2(-y_w[..., 0], y_w[..., 1])


def heading_quat(q: Array) -> Array:
    """Pure-yaw quaternion Rz(heading_yaw(q))."""
    half = heading_yaw(q) / 2
    z = jnp.zeros_like(half)
    return jnp.stack([jnp.cos(half), z, z, jnp.sin(half)], axis=-1)


def canonical_frame(root_pos: Array, root_quat: Array) -> tuple[Array, Array]:
    """(origin (..., 3) = (x0, y0, 0), heading quaternion (..., 4)) of a start state."""
    root_pos = jnp.asarray(root_pos)
    origin = jnp.concatenate([root_pos[..., :2], jnp.zeros_like(root_pos[..., 2:])], axis=-1)
    return origin, heading_quat(root_quat)


def encode(s: RobotState, origin: Array, heading: Array, state_dim: int) -> Array:
    """World pose -> state vector (..., D) in the canonical frame (origin, heading)."""
    check_state_dim(state_dim)
    inv = rot.quat_conj(heading)
    q_c = rot.quat_mul(inv, jnp.asarray(s.root_quat))
    parts = [jnp.asarray(s.joint_pos)]
    if state_dim == 38:
        parts.append(rot.quat_rotate(inv, jnp.asarray(s.root_pos) - origin))
    parts.append(rot.quat_to_rot6d(q_c))
    return jnp.concatenate(parts, axis=-1)


def decode(x: Array, origin: Array, heading: Array, state_dim: int) -> RobotState:
    """State vector (..., D) in the canonical frame -> world pose. Rot6D is re-orthonormalized
    (Gram-Schmidt). For the 35-D state the returned root_pos is the canonical origin (x0, y0, 0); callers
    supply the root position from elsewhere (see generator.flow.replan)."""
    check_state_dim(state_dim)
    x = jnp.asarray(x)
    q_c = rot.rot6d_to_quat(x[..., rot_slice(state_dim)])
    quat = rot.quat_normalize(rot.quat_mul(heading, q_c))
    if state_dim == 38:
        pos = rot.quat_rotate(heading, x[..., pos_slice(state_dim)]) + origin
    else:
        pos = jnp.broadcast_to(origin, x.shape[:-1] + (3,))
    return RobotState(root_pos=pos, root_quat=quat, joint_pos=x[..., joint_slice(state_dim)])

