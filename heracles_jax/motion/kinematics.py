"""Forward kinematics of the G1 model: world poses of (by default) the tracked bodies for qpos rows.

`mjx_forward_kinematics` runs ``mjx.kinematics`` jitted and vmapped over fixed-size chunks (`FK_CHUNK`
frames; one compile per process and chunk size); library builds use it. `host_forward_kinematics` walks the
model's kinematic tree (`KinematicTree`) in numpy (the equations of ``mj_kinematics`` for free, hinge, slide
and ball joints) with no compile; it rebuilds the body fields when a cache is loaded (an MJX compile alone
would take longer than the load budget on a CPU). Both agree with CPU MuJoCo's ``xpos``/``xquat`` (tests).
The host tree walk runs on structure-of-arrays quaternions (`_qmul`, `_qconj`, `_qrot`, `_qlog2`), kernels
that `process` also uses for the velocities.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from heracles_jax import robot

FK_CHUNK = 1024  # frames per MJX FK call (on this CPU: ~3 µs/frame at 1024, ~13 µs/frame at 4096)


def _mjx_fk_impl(mx, qpos: jax.Array, body_ids: jax.Array) -> tuple[jax.Array, jax.Array]:
    from mujoco import mjx

    def one(q):
        d = mjx.make_data(mx).replace(qpos=q)
        d = mjx.kinematics(mx, d)
        return d.xpos[body_ids], d.xquat[body_ids]

    return jax.vmap(one)(qpos)


_mjx_fk_chunk = jax.jit(_mjx_fk_impl)


def mjx_forward_kinematics(
    mj_model: mujoco.MjModel, qpos: np.ndarray, body_ids: np.ndarray | None = None, chunk: int = FK_CHUNK
) -> tuple[np.ndarray, np.ndarray]:
    """World positions (N, B, 3) and orientations (N, B, 4, wxyz) of `body_ids` (default: the tracked bodies)
    for qpos (N, nq), by ``mjx.kinematics`` in jitted, vmapped chunks of `chunk` frames. float32."""
    from mujoco import mjx

    if body_ids is None:
        body_ids = robot.robot_spec(mj_model).tracked_body_ids
    mx = mjx.put_model(mj_model)
    ids = jnp.asarray(body_ids, jnp.int32)
    qpos = np.asarray(qpos, np.float32)
    n = len(qpos)
    pos = np.empty((n, len(body_ids), 3), np.float32)
    quat = np.empty((n, len(body_ids), 4), np.float32)
    for s in range(0, n, chunk):
        q = qpos[s : s + chunk]
        m = len(q)
        if m < chunk:  # pad to the static chunk shape (one compile)
            q = np.concatenate([q, np.repeat(q[-1:], chunk - m, axis=0)])
        p, r = _mjx_fk_chunk(mx, jnp.asarray(q), ids)
        pos[s : s + m] = np.asarray(p)[:m]
        quat[s : s + m] = np.asarray(r)[:m]
    return pos, quat


# Host kernels on structure-of-arrays quaternions: tuples (w, x, y, z) / (x, y, z) of contiguous (n,) arrays
# (or Python floats for constants). numpy runs these several times faster than the same math on (n, 4) rows,
# which is what makes a cache load (FK + velocities of every frame) fit in its time budget. They implement
# exactly rotations.quat_mul / quat_rotate / quat_to_rotvec (checked in the tests).

_ONE = (1.0, 0.0, 0.0, 0.0)


def _qmul(a, b):
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def _qconj(q):
    return (q[0], -q[1], -q[2], -q[3])


def _qrot(q, v):
    """R(q) v."""
    w, x, y, z = q
    vx, vy, vz = v
    tx, ty, tz = 2 * (y * vz - z * vy), 2 * (z * vx - x * vz), 2 * (x * vy - y * vx)
    return (vx + w * tx + (y * tz - z * ty), vy + w * ty + (z * tx - x * tz), vz + w * tz + (x * ty - y * tx))


def _qlog2(q):
    """Rotation vector (shortest path) of unit q: 2 atan2(|v|, |w|) / |v| · sign(w) · v (→ 2 v / |w| at 0)."""
    w, x, y, z = q
    s = np.sqrt(x * x + y * y + z * z)
    aw = np.abs(w)
    small = s < 1e-6
    k = np.where(small, 2.0 / np.maximum(aw, 1e-12), 2.0 * np.arctan2(s, aw) / np.where(small, 1.0, s))
    k = np.where(w < 0, -k, k)
    return (k * x, k * y, k * z)


def _hinge_mul(q, axis: np.ndarray, ang):
    """q ⊗ (cos(ang/2), sin(ang/2)·axis), specialised when the axis is a coordinate axis (the common case)."""
    h = 0.5 * ang
    c, s = np.cos(h), np.sin(h)
    w, x, y, z = q
    nz = np.flatnonzero(np.abs(axis) > 1e-12)
    if len(nz) == 1 and abs(abs(axis[nz[0]]) - 1.0) < 1e-12:
        s = s * float(np.sign(axis[nz[0]]))
        if nz[0] == 0:
            return (w * c - x * s, x * c + w * s, y * c + z * s, z * c - y * s)
        if nz[0] == 1:
            return (w * c - y * s, x * c - z * s, y * c + w * s, z * c + x * s)
        return (w * c - z * s, x * c + y * s, y * c - x * s, z * c + w * s)
    return _qmul(q, (c, s * float(axis[0]), s * float(axis[1]), s * float(axis[2])))


@dataclasses.dataclass(frozen=True)
class KinematicTree:
    """The model's kinematic tree as plain arrays (from an ``MjModel``), for `host_forward_kinematics`."""

    parent: tuple[int, ...]  # per body; body 0 is the world
    body_pos: np.ndarray  # (nbody, 3)
    body_quat: np.ndarray  # (nbody, 4)
    joints: tuple[tuple[tuple[int, int, int], ...], ...]  # per body: ((type, joint id, qpos adr), ...)
    jnt_axis: np.ndarray  # (njnt, 3)
    jnt_pos: np.ndarray  # (njnt, 3)
    qpos0: np.ndarray  # (nq,)

    @classmethod
    def from_model(cls, m: mujoco.MjModel) -> KinematicTree:
        joints = tuple(
            tuple(
                (int(m.jnt_type[j]), int(j), int(m.jnt_qposadr[j]))
                for j in range(m.body_jntadr[b], m.body_jntadr[b] + m.body_jntnum[b])
            )
            for b in range(m.nbody)
        )
        return cls(
            parent=tuple(int(p) for p in m.body_parentid),
            body_pos=m.body_pos.copy(),
            body_quat=m.body_quat.copy(),
            joints=joints,
            jnt_axis=m.jnt_axis.copy(),
            jnt_pos=m.jnt_pos.copy(),
            qpos0=m.qpos0.copy(),
        )


def _fk_soa(tree: KinematicTree, qs: np.ndarray, last: int) -> tuple[list, list]:
    """Body poses 0..last as SoA tuples for qpos given as (nq, n) rows (the equations of mj_kinematics)."""
    xpos: list = [(0.0, 0.0, 0.0)]
    xquat: list = [_ONE]
    for b in range(1, last + 1):
        p = tree.parent[b]
        jts = tree.joints[b]
        if jts and jts[0][0] == int(mujoco.mjtJoint.mjJNT_FREE):
            a = jts[0][2]
            pos = (qs[a], qs[a + 1], qs[a + 2])
            w, x, y, z = qs[a + 3], qs[a + 4], qs[a + 5], qs[a + 6]
            inv = 1.0 / np.sqrt(w * w + x * x + y * y + z * z)
            quat = (w * inv, x * inv, y * inv, z * inv)
            jts = jts[1:]
        else:
            bp = tuple(float(v) for v in tree.body_pos[b])
            off = _qrot(xquat[p], bp) if p else bp
            pos = tuple(xpos[p][i] + off[i] for i in range(3))
            bq = tuple(float(v) for v in tree.body_quat[b])
            quat = xquat[p] if bq == _ONE else _qmul(xquat[p], bq)
        for jtype, j, a in jts:
            if jtype == int(mujoco.mjtJoint.mjJNT_SLIDE):
                d = qs[a] - tree.qpos0[a]
                ax = _qrot(quat, tuple(float(v) for v in tree.jnt_axis[j]))
                pos = tuple(pos[i] + ax[i] * d for i in range(3))
                continue
            jp = tuple(float(v) for v in tree.jnt_pos[j])
            off_j = any(jp)
            if off_j:
                r = _qrot(quat, jp)
                anchor = tuple(pos[i] + r[i] for i in range(3))
            if jtype == int(mujoco.mjtJoint.mjJNT_HINGE):
                quat = _hinge_mul(quat, tree.jnt_axis[j], qs[a] - tree.qpos0[a])
            elif jtype == int(mujoco.mjtJoint.mjJNT_BALL):
                w, x, y, z = qs[a], qs[a + 1], qs[a + 2], qs[a + 3]
                inv = 1.0 / np.sqrt(w * w + x * x + y * y + z * z)
                quat = _qmul(quat, (w * inv, x * inv, y * inv, z * inv))
            else:
                raise ValueError(f"free joint below the root (body {b}) is not supported")
            if off_j:
                r = _qrot(quat, jp)
                pos = tuple(anchor[i] - r[i] for i in range(3))
        xpos.append(pos)
        xquat.append(quat)
    return xpos, xquat


def _body_ids(model, body_ids) -> tuple[KinematicTree, list[int]]:
    if isinstance(model, mujoco.MjModel):
        ids = robot.robot_spec(model).tracked_body_ids if body_ids is None else body_ids
        return KinematicTree.from_model(model), [int(b) for b in np.asarray(ids)]
    if body_ids is None:
        raise ValueError("body_ids are required with a KinematicTree")
    return model, [int(b) for b in np.asarray(body_ids)]


def host_forward_kinematics(
    model: mujoco.MjModel | KinematicTree,
    qpos: np.ndarray,
    body_ids: np.ndarray | None = None,
    *,
    dtype=np.float32,
    chunk: int = 8192,
) -> tuple[np.ndarray, np.ndarray]:
    """World positions (N, B, 3) and quaternions (N, B, 4) of `body_ids` (default: the tracked bodies) for
    qpos (N, nq), in numpy: walks the kinematic tree in chunks of `chunk` frames, no compile."""
    tree, ids = _body_ids(model, body_ids)
    qpos = np.asarray(qpos)
    n = len(qpos)
    pos = np.empty((n, len(ids), 3), dtype)
    quat = np.empty((n, len(ids), 4), dtype)
    for s in range(0, n, chunk):
        xp, xq = _fk_soa(tree, np.ascontiguousarray(qpos[s : s + chunk].T, dtype=dtype), max(ids))
        for i, b in enumerate(ids):
            for c in range(3):
                pos[s : s + chunk, i, c] = xp[b][c]
            for c in range(4):
                quat[s : s + chunk, i, c] = xq[b][c]
    return pos, quat
