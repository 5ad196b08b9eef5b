"""Observation terms (spec §4), as small pure functions shared by the MJX env and the CPU evaluator.

Single-env functions over jnp arrays (vmap for batches). Sizes: proprio p_t 93 = g_proj 3 + ω 3 + (q − q0)
29 + q̇ 29 + a_{t−1} 29; reference m_t 41 = v_ref 3 + ω_ref 3 + e_root 6 + q_ref 29 (+1 root height with
the "+H" option).

e_root: the spec writes Rot6D(R_des·R_rootᵀ). Expressed in world axes that relative rotation changes with
the robot's heading (it is the body-frame error conjugated by the yaw), which a policy that sees only
body-frame quantities cannot undo; we therefore use the same relative rotation in the root body frame,
R_rootᵀ·R_des (as BeyondMimic's anchor orientation). `anchor_frame="world"` gives the literal form.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from heracles_jax import rotations as rot
from heracles_jax.bodystate import BodyState

PROPRIO_DIM = 93
REF_DIM = 41
HISTORY = 10
WINDOW = 10


def proprio(state: BodyState, default_joint_pos: jax.Array, last_action: jax.Array) -> jax.Array:
    """p_t (93,)."""
    return jnp.concatenate([
        rot.projected_gravity(state.root_quat), state.root_angvel_b, state.joint_pos - default_joint_pos,
        state.joint_vel, last_action,
    ])


def root_error_rot6d(robot_quat: jax.Array, ref_quat: jax.Array, anchor_frame: str = "body") -> jax.Array:
    """Rot6D of the rotation that takes the robot root to the reference root (see module docstring)."""
    if anchor_frame == "body":
        rel = rot.quat_mul(rot.quat_conj(robot_quat), ref_quat)
    elif anchor_frame == "world":
        rel = rot.quat_mul(ref_quat, rot.quat_conj(robot_quat))
    else:
        raise ValueError(f"anchor_frame must be 'body' or 'world', got {anchor_frame!r}")
    return rot.quat_to_rot6d(rel)


def reference_frame(
    ref_root_quat: jax.Array, ref_linvel_b: jax.Array, ref_angvel_b: jax.Array, ref_joint_pos: jax.Array,
    robot_quat: jax.Array, ref_root_height: jax.Array | None = None, anchor_frame: str = "body",
) -> jax.Array:
    """m_t (41,) for one reference frame, or (42,) with the root height appended ("+H")."""
    parts = [ref_linvel_b, ref_angvel_b, root_error_rot6d(robot_quat, ref_root_quat, anchor_frame), ref_joint_pos]
    if ref_root_height is not None:
        parts.append(jnp.atleast_1d(ref_root_height))
    return jnp.concatenate(parts)


def reference_window(ref, robot_quat: jax.Array, height: bool = False, anchor_frame: str = "body") -> jax.Array:
    """M_{t:t+9} (W, 41|42) from a window of reference frames (fields with leading dim W)."""
    h = ref.root_pos[:, 2] if height else None
    fn = lambda q, v, w, j, z: reference_frame(q, v, w, j, robot_quat, z, anchor_frame)  # noqa: E731
    if h is None:
        return jax.vmap(lambda q, v, w, j: fn(q, v, w, j, None))(
            ref.root_quat, ref.root_linvel_b, ref.root_angvel_b, ref.joint_pos
        )
    return jax.vmap(fn)(ref.root_quat, ref.root_linvel_b, ref.root_angvel_b, ref.joint_pos, h)


def push_history(history: jax.Array, x: jax.Array) -> jax.Array:
    """Append x as the newest row of a (H, D) history (oldest first)."""
    return jnp.concatenate([history[1:], x[None]], axis=0)


def relative_to_root(state: BodyState) -> tuple[jax.Array, jax.Array]:
    """Tracked-body positions and linear velocities in the root frame (for the critic)."""
    pos = rot.quat_rotate_inv(state.root_quat[None], state.body_pos - state.root_pos[None])
    vel = rot.quat_rotate_inv(state.root_quat[None], state.body_linvel - state.root_linvel_w[None])
    return pos, vel


def beyondmimic(state: BodyState, ref, default_joint_pos: jax.Array, last_action: jax.Array) -> jax.Array:
    """BeyondMimic-style flat actor observation (160,) for the MLP baseline, from the current ref frame:
    [q_ref 29, q̇_ref 29, anchor pos in root frame 3, anchor ori Rot6D 6, v_b 3, ω_b 3, q − q0 29, q̇ 29, a 29]."""
    anchor_pos = rot.quat_rotate_inv(state.root_quat, ref.root_pos - state.root_pos)
    return jnp.concatenate([
        ref.joint_pos, ref.joint_vel, anchor_pos, root_error_rot6d(state.root_quat, ref.root_quat),
        state.root_linvel_b, state.root_angvel_b, state.joint_pos - default_joint_pos, state.joint_vel,
        last_action,
    ])


def privileged(state: BodyState, ref, contacts: jax.Array, dr_params: jax.Array) -> jax.Array:
    """Critic observation: root height and velocity, body positions/velocities relative to the root,
    body position errors to the reference (root frame), contact flags, randomized parameters."""
    pos, vel = relative_to_root(state)
    ref_pos = rot.quat_rotate_inv(ref.root_quat[None], ref.body_pos - ref.root_pos[None])
    return jnp.concatenate([
        state.root_pos[2:3], ref.root_pos[2:3] - state.root_pos[2:3], state.root_linvel_b,
        pos.ravel(), vel.ravel(), (ref_pos - pos).ravel(), contacts, dr_params,
    ])


def floor_contacts(geom_xpos: jax.Array, geom_xmat: jax.Array, radius: jax.Array, halflen: jax.Array,
                   margin: float) -> jax.Array:
    """Floor-contact flags (float) of sphere/capsule geoms on a flat floor at z = 0: the geom's lowest
    point is within `margin` of the floor. geom_xmat (G, 3, 3); halflen 0 for spheres."""
    lowest = geom_xpos[:, 2] - jnp.abs(geom_xmat[:, 2, 2]) * halflen - radius
    return (lowest < margin).astype(jnp.float32)


def tracker_obs(
    state: BodyState, ref_now, window, last_action: jax.Array, proprio_hist: jax.Array,
    default_joint_pos: jax.Array, contacts: jax.Array, dr_flat: jax.Array, *, height: bool = False,
    anchor_frame: str = "body", bm: bool = False, proprio_noise: jax.Array | None = None,
) -> tuple[dict[str, jax.Array], jax.Array]:
    """The tracker's observation dict and the updated proprio history, for one env.

    Used unchanged by the MJX env and the CPU evaluator. `ref_now` is the current reference frame (a
    BodyState-like with body fields; the critic and the BM observation read it), `window` the W future
    reference frames the actor's encoder reads (library frames or a generator's dense buffer).
    """
    p = proprio(state, default_joint_pos, last_action)
    if proprio_noise is not None:
        p = p + proprio_noise
    hist = push_history(proprio_hist, p)
    obs = {
        "proprio_hist": hist,
        "ref_window": reference_window(window, state.root_quat, height, anchor_frame),
        "privileged": jnp.concatenate([
            privileged(state, ref_now, contacts, dr_flat), p,
            reference_frame(ref_now.root_quat, ref_now.root_linvel_b, ref_now.root_angvel_b, ref_now.joint_pos,
                            state.root_quat),
        ]),
    }
    if bm:
        obs["bm"] = beyondmimic(state, ref_now, default_joint_pos, last_action)
    return obs, hist
