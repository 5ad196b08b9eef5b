"""Rotation utilities: quaternions (wxyz, as MuJoCo), rotation matrices, Rot6D, slerp, yaw decomposition.

Every function accepts numpy or jax arrays: if any input is a jax Array (tracers included) the computation
uses ``jax.numpy``, otherwise ``numpy``. Floating dtypes are kept (integer inputs become the default float).
Leading batch dimensions broadcast. There is no Python branching on values, so everything is jit- and
vmap-able; the small-angle paths use Taylor expansions behind a double ``where`` so ``jax.grad`` is finite
at zero rotation.

Conventions: ``q = (w, x, y, z)``; ``quat_rotate(q, v) = R(q) v`` maps body-frame vectors to the world;
a Rot6D vector is the first two COLUMNS of the rotation matrix, ``[R[:, 0], R[:, 1]]``; world "up" is +z.
"""

from __future__ import annotations

from typing import Any, Literal

import jax
import jax.numpy as jnp
import numpy as np

Array = Any  # numpy.ndarray or jax.Array

# Squared-magnitude threshold below which the small-angle Taylor branches are used (angle < ~1e-3 rad).
_SMALL2 = 1e-6


# ----------------------------------------------------------------------------------------------------------
# dispatch helpers


def _xp(*xs: Any):
    """jax.numpy if any input is a jax Array or tracer, else numpy."""
    return jnp if any(isinstance(x, jax.Array) for x in xs) else np


def _prep(*xs: Any):
    """Array module and the inputs as arrays of one common floating dtype."""
    xp = _xp(*xs)
    arrs = [x if isinstance(x, (int, float)) and not isinstance(x, bool) else xp.asarray(x) for x in xs]
    dtype = xp.result_type(*arrs)
    if not xp.issubdtype(dtype, xp.floating):
        dtype = xp.result_type(float)
    return xp, [xp.asarray(a, dtype=dtype) for a in arrs]


def _dot(a: Array, b: Array) -> Array:
    return (a * b).sum(axis=-1)


def _cross(xp, a: Array, b: Array) -> Array:
    a, b = xp.broadcast_arrays(a, b)
    ax, ay, az = a[..., 0], a[..., 1], a[..., 2]
    bx, by, bz = b[..., 0], b[..., 1], b[..., 2]
    return xp.stack([ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx], axis=-1)


def _safe_sqrt(xp, x2: Array) -> Array:
    """sqrt(max(x2, 0)) with zero (not NaN) gradient at x2 == 0."""
    pos = x2 > 0
    return xp.where(pos, xp.sqrt(xp.where(pos, x2, 1)), 0)


def _safe_normalize(xp, v: Array, fallback: Array | None = None) -> Array:
    """v / |v| along the last axis; ``fallback`` (default zeros) where |v| == 0."""
    n2 = _dot(v, v)[..., None]
    pos = n2 > 0
    out = v / xp.sqrt(xp.where(pos, n2, 1))
    if fallback is None:
        return xp.where(pos, out, 0)
    return xp.where(pos, out, fallback)


def _canonical(xp, q: Array) -> Array:
    """q with w >= 0 (same rotation)."""
    return xp.where(q[..., :1] < 0, -q, q)


# ----------------------------------------------------------------------------------------------------------
# basic quaternion algebra


def quat_normalize(q: Array) -> Array:
    """Unit quaternion q / |q| (a zero quaternion maps to the identity)."""
    xp, (q,) = _prep(q)
    ident = xp.asarray([1, 0, 0, 0], dtype=q.dtype)
    return _safe_normalize(xp, q, ident)


def quat_mul(q1: Array, q2: Array) -> Array:
    """Hamilton product q1 * q2 (apply q2 first, then q1)."""
    xp, (q1, q2) = _prep(q1, q2)
    w1, x1, y1, z1 = q1[..., 0], q1[..., 1], q1[..., 2], q1[..., 3]
    w2, x2, y2, z2 = q2[..., 0], q2[..., 1], q2[..., 2], q2[..., 3]
    return xp.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ],
        axis=-1,
    )


def quat_conj(q: Array) -> Array:
    """Conjugate (w, -x, -y, -z)."""
    xp, (q,) = _prep(q)
    return xp.concatenate([q[..., :1], -q[..., 1:]], axis=-1)


def quat_inv(q: Array) -> Array:
    """Inverse of a UNIT quaternion (= conjugate; no division by |q|^2)."""
    return quat_conj(q)


def quat_rotate(q: Array, v: Array) -> Array:
    """Rotate 3-vectors v by unit quaternion q: R(q) v (body -> world)."""
    xp, (q, v) = _prep(q, v)
    w, u = q[..., :1], q[..., 1:]
    t = 2 * _cross(xp, u, v)
    return v + w * t + _cross(xp, u, t)


def quat_rotate_inv(q: Array, v: Array) -> Array:
    """Rotate 3-vectors v by the inverse of unit quaternion q: R(q)^T v (world -> body)."""
    return quat_rotate(quat_conj(q), v)


# ----------------------------------------------------------------------------------------------------------
# matrices and Rot6D


def quat_to_mat(q: Array) -> Array:
    """Rotation matrix (..., 3, 3) of q; q need not be exactly unit (the matrix is that of q / |q|)."""
    xp, (q,) = _prep(q)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    n2 = _dot(q, q)
    s = 2 / xp.where(n2 > 0, n2, 1)
    xx, yy, zz = s * x * x, s * y * y, s * z * z
    xy, xz, yz = s * x * y, s * x * z, s * y * z
    wx, wy, wz = s * w * x, s * w * y, s * w * z
    rows = [
        [1 - yy - zz, xy - wz, xz + wy],
        [xy + wz, 1 - xx - zz, yz - wx],
        [xz - wy, yz + wx, 1 - xx - yy],
    ]
    return xp.stack([xp.stack(r, axis=-1) for r in rows], axis=-2)


def mat_to_quat(R: Array) -> Array:
    """Unit quaternion of rotation matrix R (..., 3, 3), canonical w >= 0.

    Branch-free Shepperd method: the four candidate formulas are evaluated and the one with the largest
    4*q_i^2 (always >= 1) is selected, so no division by a small number ever matters.
    """
    xp, (R,) = _prep(R)
    m00, m01, m02 = R[..., 0, 0], R[..., 0, 1], R[..., 0, 2]
    m10, m11, m12 = R[..., 1, 0], R[..., 1, 1], R[..., 1, 2]
    m20, m21, m22 = R[..., 2, 0], R[..., 2, 1], R[..., 2, 2]
    tw = 1 + m00 + m11 + m22  # 4 w^2
    tx = 1 + m00 - m11 - m22  # 4 x^2
    ty = 1 - m00 + m11 - m22  # 4 y^2
    tz = 1 - m00 - m11 + m22  # 4 z^2
    cands = xp.stack(
        [
            xp.stack([tw, m21 - m12, m02 - m20, m10 - m01], axis=-1),
            xp.stack([m21 - m12, tx, m01 + m10, m02 + m20], axis=-1),
            xp.stack([m02 - m20, m01 + m10, ty, m12 + m21], axis=-1),
            xp.stack([m10 - m01, m02 + m20, m12 + m21, tz], axis=-1),
        ],
        axis=-2,
    )  # (..., 4, 4), candidate i = 2 q_i * q, up to positive scale
    t = xp.stack([tw, tx, ty, tz], axis=-1)
    best = xp.argmax(t, axis=-1)[..., None, None]
    q = xp.take_along_axis(cands, best, axis=-2)[..., 0, :]
    t_best = xp.take_along_axis(t, best[..., 0], axis=-1)
    q = q / (2 * xp.sqrt(xp.maximum(t_best, 0.25)))
    return quat_normalize(_canonical(xp, q))


def mat_to_rot6d(R: Array) -> Array:
    """Rot6D (..., 6) = concat(R[..., :, 0], R[..., :, 1]) (first two columns)."""
    xp, (R,) = _prep(R)
    return xp.concatenate([R[..., :, 0], R[..., :, 1]], axis=-1)


def rot6d_to_mat(x: Array) -> Array:
    """Rotation matrix from a (not necessarily orthonormal) Rot6D vector: Gram-Schmidt on its two columns."""
    xp, (x,) = _prep(x)
    a1, a2 = x[..., :3], x[..., 3:6]
    e1 = xp.asarray([1, 0, 0], dtype=x.dtype)
    e2 = xp.asarray([0, 1, 0], dtype=x.dtype)
    b1 = _safe_normalize(xp, a1, e1)
    b2 = _safe_normalize(xp, a2 - _dot(b1, a2)[..., None] * b1, e2)
    b3 = _cross(xp, b1, b2)
    return xp.stack([b1, b2, b3], axis=-1)


def quat_to_rot6d(q: Array) -> Array:
    """Rot6D of q (first two columns of R(q))."""
    return mat_to_rot6d(quat_to_mat(q))


def rot6d_to_quat(x: Array) -> Array:
    """Unit quaternion (w >= 0) of a Rot6D vector."""
    return mat_to_quat(rot6d_to_mat(x))


# ----------------------------------------------------------------------------------------------------------
# axis-angle and rotation vectors


def quat_from_axis_angle(axis: Array, angle: Array) -> Array:
    """Quaternion of a rotation by ``angle`` (rad, shape (...)) about ``axis`` (..., 3; normalized here)."""
    xp, (axis, angle) = _prep(axis, angle)
    axis = _safe_normalize(xp, axis)
    half = angle[..., None] / 2
    v = xp.sin(half) * axis
    w = xp.broadcast_to(xp.cos(half), v.shape[:-1] + (1,))
    return xp.concatenate([w, v], axis=-1)


def quat_to_axis_angle(q: Array) -> tuple[Array, Array]:
    """(axis (..., 3), angle (...) in [0, pi]) of q; the axis is (1, 0, 0) for the identity."""
    xp, (q,) = _prep(q)
    q = _canonical(xp, q)
    v = q[..., 1:]
    s = _safe_sqrt(xp, _dot(v, v))
    angle = 2 * xp.arctan2(s, q[..., 0])
    axis = _safe_normalize(xp, v, xp.asarray([1, 0, 0], dtype=q.dtype))
    return axis, angle


def quat_to_rotvec(q: Array) -> Array:
    """Rotation vector axis * angle (angle in [0, pi], shortest path); smooth and differentiable at 0."""
    xp, (q,) = _prep(q)
    q = _canonical(xp, q)
    w, v = q[..., 0], q[..., 1:]
    s2 = _dot(v, v)
    small = s2 < _SMALL2 * (w * w)
    s = xp.sqrt(xp.where(small, 1, s2))
    w_t = xp.where(small, w, 1)
    # 2 atan2(s, w) / s ; near 0: (2 / w) (1 - s^2 / (3 w^2))
    taylor = (2 / w_t) * (1 - s2 / (3 * w_t * w_t))
    exact = 2 * xp.arctan2(s, w) / s
    return xp.where(small, taylor, exact)[..., None] * v


def rotvec_to_quat(v: Array) -> Array:
    """Unit quaternion exp(v / 2) of a rotation vector; smooth and differentiable at 0."""
    xp, (v,) = _prep(v)
    th2 = _dot(v, v)
    small = th2 < _SMALL2
    th = xp.sqrt(xp.where(small, 1, th2))
    w = xp.where(small, 1 - th2 / 8 + th2 * th2 / 384, xp.cos(th / 2))
    k = xp.where(small, 0.5 - th2 / 48 + th2 * th2 / 3840, xp.sin(th / 2) / th)  # sin(th/2) / th
    return xp.concatenate([w[..., None], k[..., None] * v], axis=-1)


# ----------------------------------------------------------------------------------------------------------
# interpolation


def slerp(q0: Array, q1: Array, t: Array) -> Array:
    """Spherical linear interpolation along the shortest path; t (...) broadcasts; returns unit quaternions.

    The angle is computed as 2 atan2(|q1 - q0|, |q1 + q0|) (accurate at all angles); below ~1e-3 rad the
    normalized linear interpolation is used, so q0 ~ q1 is safe (also under jax.grad).
    """
    xp, (q0, q1, t) = _prep(q0, q1, t)
    q0 = quat_normalize(q0)
    q1 = quat_normalize(q1)
    q1 = xp.where(_dot(q0, q1)[..., None] < 0, -q1, q1)
    d, p = q1 - q0, q1 + q0
    d2 = _dot(d, d)
    omega = 2 * xp.arctan2(_safe_sqrt(xp, d2), _safe_sqrt(xp, _dot(p, p)))  # angle between the 4-vectors
    small = omega < 1e-3
    sin_o = xp.sin(xp.where(small, 1, omega))
    om = xp.where(small, 1, omega)
    t = t[..., None]
    om_ = om[..., None]
    w0 = xp.where(small[..., None], 1 - t, xp.sin((1 - t) * om_) / sin_o[..., None])
    w1 = xp.where(small[..., None], t, xp.sin(t * om_) / sin_o[..., None])
    return quat_normalize(w0 * q0 + w1 * q1)


# ----------------------------------------------------------------------------------------------------------
# heading (yaw) decomposition


def quat_yaw(q: Array) -> Array:
    """Heading angle about world z: the direction of the body x-axis projected on the ground,
    atan2(R[1, 0], R[0, 0]) (the yaw of the ZYX Euler decomposition). Undefined (returns atan2 of ~0)
    when the body x-axis is vertical."""
    xp, (q,) = _prep(q)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return xp.arctan2(2 * (w * z + x * y), w * w + x * x - y * y - z * z)


def quat_yaw_only(q: Array) -> Array:
    """Heading quaternion (cos(yaw/2), 0, 0, sin(yaw/2)) with yaw = quat_yaw(q)."""
    xp, (q,) = _prep(q)
    half = quat_yaw(q) / 2
    zero = xp.zeros_like(half)
    return xp.stack([xp.cos(half), zero, zero, xp.sin(half)], axis=-1)


def quat_remove_yaw(q: Array) -> Array:
    """Tilt quaternion yaw_only(q)^{-1} * q, so that q = quat_yaw_only(q) * quat_remove_yaw(q) exactly and
    the tilt's heading is 0. As a rotation it is unchanged by a world yaw of q; its sign may flip (the half
    yaw angle wraps at +-pi), so compare tilts as rotations, not as 4-vectors."""
    return quat_mul(quat_conj(quat_yaw_only(q)), q)


# ----------------------------------------------------------------------------------------------------------
# angles and errors


def quat_angle(q: Array) -> Array:
    """Rotation angle of q in [0, pi] (gradient 0, not NaN, at the identity)."""
    xp, (q,) = _prep(q)
    v = q[..., 1:]
    return 2 * xp.arctan2(_safe_sqrt(xp, _dot(v, v)), xp.abs(q[..., 0]))


def quat_angle_error(q1: Array, q2: Array) -> Array:
    """Angle in [0, pi] of the relative rotation q1^{-1} q2."""
    return quat_angle(quat_mul(quat_conj(q1), q2))


def projected_gravity(q: Array) -> Array:
    """World gravity direction (0, 0, -1) expressed in the body frame: R(q)^T (0, 0, -1)."""
    xp, (q,) = _prep(q)
    g = xp.asarray([0, 0, -1], dtype=q.dtype)
    return quat_rotate_inv(q, g)


def tilt_angle_error(q1: Array, q2: Array) -> Array:
    """Orientation error excluding yaw, in [0, pi].

    Defined as the angle between the two gravity directions expressed in their body frames,
    angle(projected_gravity(q1), projected_gravity(q2)). Equivalently: the smallest relative rotation angle
    after the best heading alignment, min over psi of quat_angle_error(q1, Rz(psi) q2). It is invariant to an
    independent world-yaw of either orientation and has no singularity (unlike ZYX-yaw removal, which breaks
    down when the body x-axis is vertical, e.g. lying on the back). Note that the angle between the body
    z-axes expressed in WORLD is not yaw-invariant (two equal 30-degree pitches with headings 180 degrees
    apart give 60 degrees there, 0 here).
    """
    xp = _xp(q1, q2)
    g1, g2 = projected_gravity(q1), projected_gravity(q2)
    c = _cross(xp, g1, g2)
    return xp.arctan2(_safe_sqrt(xp, _dot(c, c)), _dot(g1, g2))


def angvel_from_quats(
    q0: Array, q1: Array, dt: float | Array, frame: Literal["world", "body"] = "world"
) -> Array:
    """Angular velocity that rotates q0 into q1 in time dt (log map of the relative rotation, shortest path).

    frame="world": log(q1 q0^{-1}) / dt, in world coordinates.
    frame="body":  log(q0^{-1} q1) / dt, in body coordinates (the same vector in the frame of q0 or q1;
    equals mju_subQuat(q1, q0) / dt, the MuJoCo free-joint qvel[3:6] convention).
    """
    if frame == "world":
        rel = quat_mul(q1, quat_conj(q0))
    elif frame == "body":
        rel = quat_mul(quat_conj(q0), q1)
    else:
        raise ValueError(f"angvel_from_quats: frame must be 'world' or 'body', got {frame!r}")
    xp, (rv, dt) = _prep(quat_to_rotvec(rel), dt)
    return rv / xp.asarray(dt)[..., None]


# ----------------------------------------------------------------------------------------------------------
# file-boundary conversions


def xyzw_to_wxyz(q: Array) -> Array:
    """(x, y, z, w) -> (w, x, y, z)."""
    xp, (q,) = _prep(q)
    return xp.concatenate([q[..., 3:4], q[..., :3]], axis=-1)


def wxyz_to_xyzw(q: Array) -> Array:
    """(w, x, y, z) -> (x, y, z, w)."""
    xp, (q,) = _prep(q)
    return xp.concatenate([q[..., 1:4], q[..., :1]], axis=-1)


__all__ = [
    "angvel_from_quats",
    "mat_to_quat",
    "mat_to_rot6d",
    "projected_gravity",
    "quat_angle",
    "quat_angle_error",
    "quat_conj",
    "quat_from_axis_angle",
    "quat_inv",
    "quat_mul",
    "quat_normalize",
    "quat_remove_yaw",
    "quat_rotate",
    "quat_rotate_inv",
    "quat_to_axis_angle",
    "quat_to_mat",
    "quat_to_rot6d",
    "quat_to_rotvec",
    "quat_yaw",
    "quat_yaw_only",
    "rot6d_to_mat",
    "rot6d_to_quat",
    "rotvec_to_quat",
    "slerp",
    "tilt_angle_error",
    "wxyz_to_xyzw",
    "xyzw_to_wxyz",
]
