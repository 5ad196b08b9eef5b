"""Processing: resampling to the control rate, velocities and the other per-frame fields of a library.

Resampling (`resample`): output times k / fps for k = 0 .. floor(duration · fps), so the clip keeps its
start and never extrapolates past its last source frame. Root orientation: slerp between the neighbouring
source frames (exact for a constant angular velocity). Root position and joints: linear (default; exact for
motions linear in time) or ``"cubic"`` (uniform Catmull-Rom with quadratic end extrapolation; exact for
motions quadratic in time, C1-continuous).

Body poses come from `kinematics`: `fields_from_qpos` takes them from `mjx_forward_kinematics` (library
builds) or from the numpy tree walk, fused with the velocity stencil (cache loading).

Velocities (`derive_fields`), per clip, never across clip boundaries: central differences
``v_k = (x_{k+1} − x_{k−1}) / (2·dt)`` at interior frames and one-sided differences ``(x_1 − x_0) / dt``,
``(x_{T−1} − x_{T−2}) / dt`` at the clip ends. The 3-tap central difference is the only smoothing: it is
exact for quadratic motion and averages the two neighbouring intervals (it damps the Nyquist component
fully). Angular velocities use the same stencil on the rotation: ``ω_w = log(q_{k+1} q_{k−1}⁻¹) / (2·dt)``
(world frame; exact for a constant angular velocity), and the body-frame value is ``R(q_k)ᵀ ω_w``.
Root linear velocity in the body frame is ``R(q_k)ᵀ v_w``. Everything is returned as float32.
"""

from __future__ import annotations

import mmap
from typing import Literal

import mujoco
import numpy as np

from heracles_jax import robot
from heracles_jax import rotations as rot
from heracles_jax.motion.kinematics import _body_ids, _fk_soa, _qconj, _qlog2, _qmul, _qrot, mjx_forward_kinematics
from heracles_jax.motion.raw import RawMotion
from heracles_jax.motion.validate import MotionFormatError

CONTROL_FPS = 50.0

Interp = Literal["linear", "cubic"]


# ---------------------------------------------------------------------------------------------------------
# resampling


def output_times(num_frames: int, fps_in: float, fps_out: float) -> np.ndarray:
    """Output sample times (s): k / fps_out for k = 0 .. floor((T − 1) / fps_in · fps_out)."""
    duration = (num_frames - 1) / fps_in
    k = int(np.floor(duration * fps_out + 1e-6)) + 1
    return np.arange(k) / fps_out


def continuous_quats(q: np.ndarray) -> np.ndarray:
    """Flip signs along axis 0 so consecutive quaternions lie in the same hemisphere (same rotations)."""
    q = np.array(q, dtype=np.float64, copy=True)
    if len(q) < 2:
        return q
    flip = np.sum(q[1:] * q[:-1], axis=-1) < 0
    sign = np.concatenate([[1.0], np.where(np.cumsum(flip) % 2 == 1, -1.0, 1.0)])
    return q * sign[:, None]


def _interp_linear(x: np.ndarray, i: np.ndarray, a: np.ndarray) -> np.ndarray:
    return x[i] * (1 - a)[:, None] + x[i + 1] * a[:, None]


def _interp_cubic(x: np.ndarray, i: np.ndarray, a: np.ndarray) -> np.ndarray:
    """Uniform Catmull-Rom between x[i] and x[i+1]; ghost points extrapolated quadratically."""
    t = len(x)
    if t < 3:
        return _interp_linear(x, i, a)
    lo = 3 * x[0] - 3 * x[1] + x[2]
    hi = 3 * x[-1] - 3 * x[-2] + x[-3]
    xe = np.concatenate([lo[None], x, hi[None]])  # xe[j + 1] = x[j]
    p0, p1, p2, p3 = xe[i], xe[i + 1], xe[i + 2], xe[i + 3]
    a = a[:, None]
    a2, a3 = a * a, a * a * a
    return 0.5 * (
        2 * p1 + (-p0 + p2) * a + (2 * p0 - 5 * p1 + 4 * p2 - p3) * a2 + (-p0 + 3 * p1 - 3 * p2 + p3) * a3
    )


def resample(raw: RawMotion, fps: float = CONTROL_FPS, method: Interp = "linear") -> np.ndarray:
    """Resample a validated motion to `fps`; returns qpos (K, 36) float64 (root xyz, quat wxyz, joints)."""
    if method not in ("linear", "cubic"):
        raise ValueError(f"resample: method must be 'linear' or 'cubic', got {method!r}")
    where = raw.path if raw.name_in_file is None else f"{raw.path} [{raw.name_in_file}]"
    t_out = output_times(raw.num_frames, raw.fps, fps)
    if len(t_out) < 2:
        raise MotionFormatError(
            where,
            f"too short: {raw.num_frames} frames at {raw.fps:g} fps give {len(t_out)} frame at {fps:g} fps",
        )
    quat = continuous_quats(raw.root_quat)
    if raw.fps == fps:
        qpos = np.concatenate([raw.root_pos, quat, raw.joint_pos], axis=1)[: len(t_out)]
        return qpos.astype(np.float64)
    s = t_out * raw.fps
    i = np.clip(np.floor(s + 1e-9).astype(np.int64), 0, raw.num_frames - 2)
    a = np.clip(s - i, 0.0, 1.0)
    interp = _interp_linear if method == "linear" else _interp_cubic
    pos = interp(raw.root_pos, i, a)
    joints = interp(raw.joint_pos, i, a)
    q = rot.slerp(quat[i], quat[i + 1], a)
    return np.concatenate([pos, continuous_quats(q), joints], axis=1)



# ---------------------------------------------------------------------------------------------------------
# velocities and derived fields


def neighbor_indices(clip_length: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(prev, next) frame indices (N,) of the finite-difference stencil: k ± 1 inside a clip, clamped at its
    ends (one-sided differences there)."""
    clip_length = np.asarray(clip_length, np.int64)
    if (clip_length < 2).any():
        raise ValueError("every clip needs at least 2 frames for finite differences")
    starts = np.concatenate([[0], np.cumsum(clip_length)[:-1]])
    ends = starts + clip_length - 1
    clip = np.repeat(np.arange(len(clip_length)), clip_length)
    k = np.arange(int(clip_length.sum()))
    prev = np.maximum(k - 1, starts[clip])
    nxt = np.minimum(k + 1, ends[clip])
    return prev, nxt


def _soa(a: np.ndarray) -> tuple:
    """(..., C) array -> tuple of C contiguous arrays (...)."""
    return tuple(np.ascontiguousarray(a[..., i]) for i in range(a.shape[-1]))


def _aos(t: tuple, dtype) -> np.ndarray:
    return np.stack(t, axis=-1).astype(dtype, copy=False)


def angular_velocity(q_prev: np.ndarray, q_next: np.ndarray, h) -> np.ndarray:
    """World-frame angular velocity log(q_next q_prev⁻¹) / h for unit quaternion rows (..., 4); h (...)."""
    w = _qlog2(_qmul(_soa(q_next), _qconj(_soa(q_prev))))
    return _aos(tuple(c / h for c in w), q_prev.dtype)


def rotate_inv(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """R(q)ᵀ v for rows q (..., 4), v (..., 3)."""
    return _aos(_qrot(_qconj(_soa(q)), _soa(v)), v.dtype)


FRAME_FIELDS: tuple[str, ...] = (
    "qpos",
    "qvel",
    "joint_pos",
    "joint_vel",
    "root_pos",
    "root_quat",
    "root_linvel_w",
    "root_angvel_w",
    "root_linvel_b",
    "root_angvel_b",
    "body_pos",
    "body_quat",
    "body_linvel",
    "body_angvel",
)


def _alloc(n: int, nb: int) -> dict[str, np.ndarray]:
    nj = robot.NUM_JOINTS
    shapes = dict(
        qpos=(7 + nj,),
        qvel=(6 + nj,),
        joint_pos=(nj,),
        joint_vel=(nj,),
        root_pos=(3,),
        root_quat=(4,),
        root_linvel_w=(3,),
        root_angvel_w=(3,),
        root_linvel_b=(3,),
        root_angvel_b=(3,),
        body_pos=(nb, 3),
        body_quat=(nb, 4),
        body_linvel=(nb, 3),
        body_angvel=(nb, 3),
    )
    return {k: aligned_empty((n,) + shapes[k], np.float32) for k in FRAME_FIELDS}


def aligned_empty(shape: tuple[int, ...], dtype) -> np.ndarray:
    """Uninitialized array in its own anonymous mmap: page-aligned (so JAX on CPU can alias it without a
    copy) and without numpy's transparent-hugepage advice, whose page-compaction stalls were measured to make
    a cache load ~1.6x slower on the development VM."""
    dtype = np.dtype(dtype)
    count = int(np.prod(shape))
    buf = mmap.mmap(-1, max(1, count * dtype.itemsize))
    return np.frombuffer(buf, dtype, count=count).reshape(shape)


def _put(arr: np.ndarray, rows, comps) -> None:
    """arr[rows] = stack(comps, axis=-1), written in place when rows is a slice."""
    if isinstance(rows, slice):
        np.stack(comps, axis=-1, out=arr[rows])
    else:
        arr[rows] = np.stack(comps, axis=-1)


def _fill(out, rows, q, qp, qn, bpos, bp, bn, bquat, bqp, bqn, h) -> None:
    """Write the fields of frames `rows` (a slice or index array of `out`) given, for those frames, their
    qpos rows q and the stencil's prev/next rows qp/qn, the body poses as SoA tuples of (n, B) arrays
    (current, prev, next) and the stencil widths h (n,) in seconds."""
    out["qpos"][rows] = q
    out["root_pos"][rows] = q[:, :3]
    out["root_quat"][rows] = q[:, 3:7]
    out["joint_pos"][rows] = q[:, 7:]
    jv = (qn[:, 7:] - qp[:, 7:]) / h[:, None]
    out["joint_vel"][rows] = jv
    rq = _qconj(_soa(q[:, 3:7]))
    lin = tuple((qn[:, c] - qp[:, c]) / h for c in range(3))
    ang = tuple(c / h for c in _qlog2(_qmul(_soa(qn[:, 3:7]), _qconj(_soa(qp[:, 3:7])))))
    ang_b = _qrot(rq, ang)
    _put(out["root_linvel_w"], rows, lin)
    _put(out["root_angvel_w"], rows, ang)
    _put(out["root_linvel_b"], rows, _qrot(rq, lin))
    _put(out["root_angvel_b"], rows, ang_b)
    _put(out["qvel"], rows, lin + ang_b + tuple(jv[:, j] for j in range(jv.shape[1])))
    hb = h[:, None]
    w = _qlog2(_qmul(bqn, _qconj(bqp)))
    _put(out["body_pos"], rows, bpos)
    _put(out["body_quat"], rows, bquat)
    _put(out["body_linvel"], rows, tuple((bn[c] - bp[c]) / hb for c in range(3)))
    _put(out["body_angvel"], rows, tuple(c / hb for c in w))


def _derive_pass(out, qpos, poses, prev, nxt, fps: float, chunk: int) -> None:
    """Central differences with slices, chunk by chunk (`poses(a, b)` gives the body poses of frames [a, b)
    as SoA tuples of (b − a, B) arrays), then the clip-end frames redone with their one-sided stencil."""
    n = len(qpos)
    h2 = np.full(chunk, 2.0 / fps, np.float32)
    for s in range(0, n, chunk):
        e = min(s + chunk, n)
        a, b = max(s - 1, 0), min(e + 1, n)
        pos, quat = poses(a, b)
        qh = qpos[a:b]
        if a == s:  # replicate the edge frames so the slices below stay valid (those frames are fixed later)
            qh, pos, quat = (_pad(x, front=True) for x in (qh, pos, quat))
        if b == e:
            qh, pos, quat = (_pad(x, front=False) for x in (qh, pos, quat))
        m = e - s
        cur, pr, nx = slice(1, m + 1), slice(0, m), slice(2, m + 2)
        sl = lambda t, k: tuple(x[k] for x in t)  # noqa: E731
        _fill(
            out, slice(s, e), qh[cur], qh[pr], qh[nx], sl(pos, cur), sl(pos, pr), sl(pos, nx),
            sl(quat, cur), sl(quat, pr), sl(quat, nx), h2[:m],
        )  # fmt: skip
    k = np.flatnonzero((prev != np.arange(n) - 1) | (nxt != np.arange(n) + 1))  # clip starts and ends
    for s in range(0, len(k), chunk):
        rows = k[s : s + chunk]
        pos, quat = poses(np.concatenate([rows, prev[rows], nxt[rows]]), None)
        m = len(rows)
        part = lambda t, i, m=m: tuple(x[i * m : (i + 1) * m] for x in t)  # noqa: E731
        h = ((nxt[rows] - prev[rows]) / fps).astype(np.float32)
        _fill(
            out, rows, qpos[rows], qpos[prev[rows]], qpos[nxt[rows]],
            part(pos, 0), part(pos, 1), part(pos, 2), part(quat, 0), part(quat, 1), part(quat, 2), h,
        )  # fmt: skip


def _pad(x, front: bool):
    """Repeat the first (front) or last frame of an array or a tuple of arrays (frames on axis 0)."""
    if isinstance(x, tuple):
        return tuple(_pad(y, front) for y in x)
    return np.concatenate([x[:1], x]) if front else np.concatenate([x, x[-1:]])


def _aos_poses(body_pos: np.ndarray, body_quat: np.ndarray):
    """`poses` callback over stored (N, B, 3/4) arrays: a range [a, b) or an index array (b None)."""

    def poses(a, b):
        p = body_pos[a:b] if b is not None else body_pos[a]
        q = body_quat[a:b] if b is not None else body_quat[a]
        return _soa(p), _soa(q)

    return poses


def derive_fields(
    qpos: np.ndarray,
    body_pos: np.ndarray,
    body_quat: np.ndarray,
    clip_length: np.ndarray,
    fps: float = CONTROL_FPS,
    chunk: int = 8192,
) -> dict[str, np.ndarray]:
    """All per-frame library fields (float32 numpy, keys `FRAME_FIELDS`) from concatenated qpos (N, 36)
    and the tracked bodies' world poses (N, B, 3/4), by the per-clip stencil of the module docstring."""
    qpos = np.asarray(qpos, np.float32)
    body_pos = np.asarray(body_pos, np.float32)
    body_quat = np.asarray(body_quat, np.float32)
    prev, nxt = neighbor_indices(clip_length)
    out = _alloc(len(qpos), body_pos.shape[1])
    _derive_pass(out, qpos, _aos_poses(body_pos, body_quat), prev, nxt, float(fps), chunk)
    return out


def fields_from_qpos(
    qpos: np.ndarray,
    clip_length: np.ndarray,
    *,
    fps: float = CONTROL_FPS,
    fk: Literal["mjx", "host"] = "mjx",
    mj_model: mujoco.MjModel | None = None,
    chunk: int = 8192,
) -> dict[str, np.ndarray]:
    """Every per-frame field (float32 numpy, keys `FRAME_FIELDS`) for concatenated control-rate qpos clips
    (N, 36). ``fk="mjx"``: body poses by `mjx_forward_kinematics` (library builds); ``fk="host"``: by the
    numpy tree walk, fused chunk by chunk with the velocity stencil (cache loading; no compile)."""
    m = robot.load_mj_model() if mj_model is None else mj_model
    qpos = np.asarray(qpos, np.float32)
    if fk == "mjx":
        pos, quat = mjx_forward_kinematics(m, qpos)
        return derive_fields(qpos, pos, quat, clip_length, fps, chunk)
    if fk != "host":
        raise ValueError(f"fields_from_qpos: fk must be 'mjx' or 'host', got {fk!r}")
    tree, ids = _body_ids(m, None)
    prev, nxt = neighbor_indices(clip_length)
    out = _alloc(len(qpos), len(ids))

    def poses(a, b):
        rows = qpos[a:b] if b is not None else qpos[a]
        xp, xq = _fk_soa(tree, np.ascontiguousarray(rows.T), max(ids))
        return (
            tuple(np.stack([xp[i][c] for i in ids], axis=1) for c in range(3)),
            tuple(np.stack([xq[i][c] for i in ids], axis=1) for c in range(4)),
        )

    _derive_pass(out, qpos, poses, prev, nxt, float(fps), chunk)
    return out
