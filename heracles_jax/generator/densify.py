"""Keyframes -> dense 50 Hz reference frames in the tracker's format (`RefFrames`).

Joints and root position: cubic spline through the K keyframes (not-a-knot ends for K >= 4, natural ends
below), evaluated together with its analytic derivative (joint and root velocities). Root orientation:
piecewise slerp between consecutive keyframes; its body-frame angular velocity on a segment is the
constant log(q_k^-1 q_{k+1}) / h_k, exact for slerp. The root linear velocity is the spline derivative
(world) rotated into the body frame of the interpolated orientation. The spline and slerp weights depend
only on the (static) knot and query times and are computed once in numpy at trace time.
"""

from __future__ import annotations

from typing import Any

import jax.numpy as jnp
import numpy as np
from flax import struct

from heracles_jax import rotations as rot

Array = Any


@struct.dataclass
class RefFrames:
    """Reference frames consumed by the tracker (leading time axis T; extra leading batch axes allowed).

    root_pos (T, 3) world; root_quat (T, 4) wxyz; joint_pos (T, 29); joint_vel (T, 29);
    root_linvel_b (T, 3) and root_angvel_b (T, 3): root velocities in the root (body) frame.
    """

    root_pos: Array
    root_quat: Array
    joint_pos: Array
    joint_vel: Array
    root_linvel_b: Array
    root_angvel_b: Array


@struct.dataclass
class Keyframes:
    """Generated keyframes in the world: times (K,) seconds after the current state, root_pos (K, 3),
    root_quat (K, 4) wxyz (sign-continuous), joint_pos (K, 29)."""

    times: Array
    root_pos: Array
    root_quat: Array
    joint_pos: Array


def cubic_spline_basis(knots: np.ndarray, queries: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Linear maps (Q, K) from knot values to spline values and first derivatives at the queries.

    Piecewise cubic y_i(s) = a + b s + c s^2 + d s^3 on [t_i, t_{i+1}], C2 at interior knots; not-a-knot
    end conditions (third derivative continuous at t_1 and t_{K-2}) for K >= 4, natural (y'' = 0) for
    K = 3, linear for K = 2. Queries outside [t_0, t_{K-1}] extrapolate the end pieces.
    """
    t = np.asarray(knots, np.float64)
    q = np.asarray(queries, np.float64)
    k = t.shape[0]
    n = k - 1
    if k < 2 or np.any(np.diff(t) <= 0):
        raise ValueError(f"cubic_spline_basis: need >= 2 strictly increasing knots; got {t}")
    h = np.diff(t)
    coef = np.zeros((n, 4, k))  # coefficients of each piece as linear functions of the knot values
    if k == 2:
        coef[0, 0, 0] = 1.0
        coef[0, 1, 0], coef[0, 1, 1] = -1.0 / h[0], 1.0 / h[0]
    else:
        a = np.zeros((4 * n, 4 * n))
        rhs = np.zeros((4 * n, k))
        r = 0
        for i in range(n):
            j = 4 * i
            a[r, j] = 1.0
            rhs[r, i] = 1.0
            r += 1
            a[r, j: j + 4] = [1.0, h[i], h[i] ** 2, h[i] ** 3]
            rhs[r, i + 1] = 1.0
            r += 1
        for i in range(n - 1):
            j = 4 * i
            a[r, j: j + 4] = [0.0, 1.0, 2 * h[i], 3 * h[i] ** 2]
            a[r, j + 5] = -1.0
            r += 1
            a[r, j: j + 4] = [0.0, 0.0, 2.0, 6 * h[i]]
            a[r, j + 6] = -2.0
            r += 1
        if k >= 4:
            a[r, 3], a[r, 7] = 1.0, -1.0
            r += 1
            a[r, 4 * (n - 2) + 3], a[r, 4 * (n - 1) + 3] = 1.0, -1.0
        else:
            a[r, 2] = 1.0
            r += 1
            a[r, 4 * (n - 1) + 2], a[r, 4 * (n - 1) + 3] = 2.0, 6 * h[n - 1]
        coef = np.linalg.solve(a, rhs).reshape(n, 4, k)
    seg = np.clip(np.searchsorted(t, q, side="right") - 1, 0, n - 1)
    s = q - t[seg]
    c = coef[seg]  # (Q, 4, K)
    val = c[:, 0] + c[:, 1] * s[:, None] + c[:, 2] * (s ** 2)[:, None] + c[:, 3] * (s ** 3)[:, None]
    der = c[:, 1] + 2 * c[:, 2] * s[:, None] + 3 * c[:, 3] * (s ** 2)[:, None]
    return val, der


def slerp_segments(knots: np.ndarray, queries: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(segment index (Q,), fraction in [0, 1] (Q,)) of each query for piecewise slerp."""
    t = np.asarray(knots, np.float64)
    q = np.asarray(queries, np.float64)
    seg = np.clip(np.searchsorted(t, q, side="right") - 1, 0, t.shape[0] - 2)
    u = np.clip((q - t[seg]) / (t[seg + 1] - t[seg]), 0.0, 1.0)
    return seg, u


def sign_continuous(quats: Array) -> Array:
    """Flip quaternions (K, 4) so that consecutive ones have a non-negative dot product."""
    d = jnp.sum(quats[1:] * quats[:-1], axis=-1)
    flips = jnp.concatenate([jnp.ones((1,), quats.dtype), jnp.where(d < 0, -1.0, 1.0).astype(quats.dtype)])
    return quats * jnp.cumprod(flips)[:, None]


def densify(kf: Keyframes, knot_times: np.ndarray, query_times: np.ndarray) -> RefFrames:
    """Dense reference frames at `query_times` (static, seconds) from keyframes at `knot_times` (static).

    Unbatched (K leading); vmap for batches.
    """
    val, der = cubic_spline_basis(knot_times, query_times)
    seg, u = slerp_segments(knot_times, query_times)
    dt = np.diff(np.asarray(knot_times, np.float64))[seg]
    dtype = jnp.result_type(kf.joint_pos)
    val, der = jnp.asarray(val, dtype), jnp.asarray(der, dtype)
    joint = val @ kf.joint_pos
    joint_vel = der @ kf.joint_pos
    pos = val @ kf.root_pos
    vel_w = der @ kf.root_pos
    q = sign_continuous(rot.quat_normalize(kf.root_quat))
    q0, q1 = q[seg], q[seg + 1]
    quat = rot.slerp(q0, q1, jnp.asarray(u, dtype))
    angvel_b = rot.angvel_from_quats(q0, q1, jnp.asarray(dt, dtype), frame="body")
    return RefFrames(root_pos=pos, root_quat=quat, joint_pos=joint, joint_vel=joint_vel,
                     root_linvel_b=rot.quat_rotate_inv(quat, vel_w), root_angvel_b=angvel_b)

