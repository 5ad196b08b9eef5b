"""The robot's kinematic state in the quantities that observations, rewards and metrics read.

One struct for both sources: a simulator (MJX `Data` or CPU `MjData`: `from_sim`) and a reference frame of
the motion library (`from_frame`, where the robot is exactly on the reference, as at reference-state
initialization). All world frame unless named `_b` (root body frame).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from heracles_jax import rotations as rot


@struct.dataclass
class BodyState:
    root_pos: jax.Array  # (3,)
    root_quat: jax.Array  # (4,) wxyz
    root_linvel_w: jax.Array  # (3,)
    root_angvel_b: jax.Array  # (3,)
    joint_pos: jax.Array  # (29,)
    joint_vel: jax.Array  # (29,)
    body_pos: jax.Array  # (14, 3) tracked bodies
    body_quat: jax.Array  # (14, 4)
    body_linvel: jax.Array  # (14, 3)
    body_angvel: jax.Array  # (14, 3)

    @property
    def root_linvel_b(self) -> jax.Array:
        return rot.quat_rotate_inv(self.root_quat, self.root_linvel_w)

    @property
    def root_angvel_w(self) -> jax.Array:
        return rot.quat_rotate(self.root_quat, self.root_angvel_b)


def body_velocities(xpos, cvel, subtree_com, body_rootid, ids):
    """World linear velocity of each body frame origin and its angular velocity, from MuJoCo's cvel.

    cvel[b] = (angular, linear) spatial velocity of body b expressed at subtree_com[rootid[b]] (world
    orientation); the velocity at the body origin is v + ω × (x_b − c) (= mj_objectVelocity, world frame).
    """
    ang = cvel[ids, :3]
    lin = cvel[ids, 3:]
    offset = xpos[ids] - subtree_com[body_rootid[ids]]
    return lin + jnp.cross(ang, offset), ang


def from_sim(qpos, qvel, xpos, xquat, cvel, subtree_com, body_rootid, qpos_adr, dof_adr, tracked_ids) -> BodyState:
    """BodyState from simulator arrays (jnp; works for mjx.Data fields and for MjData copied to jnp)."""
    linvel, angvel = body_velocities(xpos, cvel, subtree_com, body_rootid, tracked_ids)
    return BodyState(
        root_pos=qpos[:3], root_quat=qpos[3:7], root_linvel_w=qvel[:3], root_angvel_b=qvel[3:6],
        joint_pos=qpos[qpos_adr], joint_vel=qvel[dof_adr],
        body_pos=xpos[tracked_ids], body_quat=xquat[tracked_ids], body_linvel=linvel, body_angvel=angvel,
    )


def from_frame(frame) -> BodyState:
    """BodyState of a robot exactly on a motion-library frame (`MotionFrame`)."""
    return BodyState(
        root_pos=frame.root_pos, root_quat=frame.root_quat, root_linvel_w=frame.root_linvel_w,
        root_angvel_b=frame.root_angvel_b, joint_pos=frame.joint_pos, joint_vel=frame.joint_vel,
        body_pos=frame.body_pos, body_quat=frame.body_quat, body_linvel=frame.body_linvel,
        body_angvel=frame.body_angvel,
    )
