"""heracles_jax.rotations vs MuJoCo's own quaternion functions (numpy float64) and the jitted jnp path."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from heracles_jax import rotations as rot

N = 100
TOL64 = 1e-6
TOL32 = 1e-5


def _random_quats(rng: np.random.Generator, n: int) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


@pytest.fixture(scope="module")
def data():
    rng = np.random.default_rng(0)
    q1 = _random_quats(rng, N)
    q2 = _random_quats(rng, N)
    v = rng.normal(size=(N, 3))
    axis = rng.normal(size=(N, 3))
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    angle = rng.uniform(-2 * np.pi, 2 * np.pi, size=N)
    t = rng.uniform(0, 1, size=N)
    return dict(q1=q1, q2=q2, v=v, axis=axis, angle=angle, t=t)


def _mj(fn, out_dim, *args):
    """Apply a MuJoCo mju_* function row by row."""
    out = np.zeros((len(args[0]), out_dim))
    for i in range(len(args[0])):
        fn(out[i], *[a[i] if isinstance(a, np.ndarray) else a for a in args])
    return out


def _same_rot(qa, qb):
    """|<qa, qb>| == 1 row-wise (same rotation up to sign)."""
    return np.abs(np.abs(np.sum(qa * qb, axis=-1)) - 1)


def _mj_sub(qa, qb):
    return _mj(mujoco.mju_subQuat, 3, qa, qb)


# ------------------------------------------------------------------------------------------ numpy vs MuJoCo


def test_mul_conj_rotate_vs_mujoco(data):
    q1, q2, v = data["q1"], data["q2"], data["v"]
    np.testing.assert_allclose(rot.quat_mul(q1, q2), _mj(mujoco.mju_mulQuat, 4, q1, q2), atol=TOL64)
    np.testing.assert_allclose(rot.quat_conj(q1), _mj(mujoco.mju_negQuat, 4, q1), atol=TOL64)
    np.testing.assert_allclose(rot.quat_inv(q1), _mj(mujoco.mju_negQuat, 4, q1), atol=TOL64)
    np.testing.assert_allclose(rot.quat_rotate(q1, v), _mj(mujoco.mju_rotVecQuat, 3, v, q1), atol=TOL64)
    neg = _mj(mujoco.mju_negQuat, 4, q1)
    np.testing.assert_allclose(rot.quat_rotate_inv(q1, v), _mj(mujoco.mju_rotVecQuat, 3, v, neg), atol=TOL64)
    # normalization
    np.testing.assert_allclose(rot.quat_normalize(3.0 * q1), q1, atol=TOL64)
    np.testing.assert_allclose(rot.quat_normalize(np.zeros(4)), [1, 0, 0, 0])


def test_broadcasting_and_dtype(data):
    q1, v = data["q1"], data["v"]
    # one quaternion against a batch of vectors, and (2, 50) batches
    out = rot.quat_rotate(q1[0], v)
    assert out.shape == (N, 3)
    np.testing.assert_allclose(out[7], rot.quat_rotate(q1[0], v[7]), atol=1e-12)
    qq = rot.quat_mul(q1.reshape(2, 50, 4), q1[:1])
    assert qq.shape == (2, 50, 4)
    np.testing.assert_allclose(qq.reshape(N, 4)[13], rot.quat_mul(q1[13], q1[0]), atol=1e-12)
    # numpy in -> numpy out with the same float dtype; ints become float64
    out32 = rot.quat_to_mat(q1.astype(np.float32))
    assert isinstance(out32, np.ndarray) and out32.dtype == np.float32
    assert rot.quat_conj(np.array([1, 0, 0, 0])).dtype == np.float64
    assert rot.quat_from_axis_angle(np.array([0, 0, 1.0], np.float32), 0.3).dtype == np.float32
    # jax in -> jax out
    assert isinstance(rot.quat_mul(jnp.asarray(q1[0]), q1[1]), jax.Array)


def test_mat_conversions_vs_mujoco(data):
    q1 = data["q1"]
    R = rot.quat_to_mat(q1)
    R_mj = _mj(mujoco.mju_quat2Mat, 9, q1).reshape(N, 3, 3)
    np.testing.assert_allclose(R, R_mj, atol=TOL64)
    np.testing.assert_allclose((R @ data["v"][..., None])[..., 0], rot.quat_rotate(q1, data["v"]), atol=TOL64)
    q_back = rot.mat_to_quat(R_mj)
    q_mj = _mj(mujoco.mju_mat2Quat, 4, R_mj.reshape(N, 9))
    assert np.all(_same_rot(q_back, q_mj) < TOL64)
    assert np.all(_same_rot(q_back, q1) < TOL64)
    assert np.all(q_back[:, 0] >= 0)
    np.testing.assert_allclose(np.linalg.norm(q_back, axis=-1), 1, atol=1e-12)


def test_mat_to_quat_edge_cases():
    # 180-degree rotations about axes and diagonals, identity, tiny angles: each Shepperd branch is used.
    axes = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [1, -1, 1], [0, 1, -1]], float)
    axes /= np.linalg.norm(axes, axis=-1, keepdims=True)
    ang = np.array([np.pi, np.pi, np.pi, np.pi - 1e-7, np.pi, 1e-9])
    q = rot.quat_from_axis_angle(axes, ang)
    R = rot.quat_to_mat(q)
    q_back = rot.mat_to_quat(R)
    assert np.all(_same_rot(q_back, q) < 1e-9)
    np.testing.assert_allclose(rot.quat_to_mat(q_back), R, atol=1e-12)
    np.testing.assert_allclose(rot.mat_to_quat(np.eye(3)), [1, 0, 0, 0], atol=1e-15)


def test_axis_angle_vs_mujoco(data):
    axis, angle = data["axis"], data["angle"]
    q = rot.quat_from_axis_angle(axis, angle)
    np.testing.assert_allclose(q, _mj(mujoco.mju_axisAngle2Quat, 4, axis, angle), atol=TOL64)
    # unnormalized axis is normalized
    np.testing.assert_allclose(rot.quat_from_axis_angle(5 * axis, angle), q, atol=TOL64)
    ax, an = rot.quat_to_axis_angle(q)
    assert np.all((an >= 0) & (an <= np.pi + 1e-12))
    np.testing.assert_allclose(rot.quat_angle(q), an, atol=TOL64)
    assert np.all(_same_rot(rot.quat_from_axis_angle(ax, an), q) < TOL64)
    ax0, an0 = rot.quat_to_axis_angle(np.array([1.0, 0, 0, 0]))
    np.testing.assert_allclose(ax0, [1, 0, 0])
    assert an0 == 0


def test_rotvec_vs_mujoco(data):
    q1, q2 = data["q1"], data["q2"]
    rv = rot.quat_to_rotvec(q1)
    np.testing.assert_allclose(rv, _mj(mujoco.mju_quat2Vel, 3, q1, 1.0), atol=TOL64)
    assert np.all(np.linalg.norm(rv, axis=-1) <= np.pi + 1e-12)
    assert np.all(_same_rot(rot.rotvec_to_quat(rv), q1) < TOL64)
    # relative rotation: log(q2^{-1} q1) == mju_subQuat(q1, q2)
    rel = rot.quat_mul(rot.quat_conj(q2), q1)
    np.testing.assert_allclose(rot.quat_to_rotvec(rel), _mj_sub(q1, q2), atol=TOL64)
    np.testing.assert_allclose(
        rot.quat_angle_error(q2, q1), np.linalg.norm(_mj_sub(q1, q2), axis=-1), atol=TOL64
    )


def test_rotvec_small_angles():
    rng = np.random.default_rng(1)
    d = rng.normal(size=(8, 3))
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    mags = np.array([0.0, 1e-12, 1e-8, 1e-5, 9e-4, 1.1e-3, 1e-2, 0.5])
    v = d * mags[:, None]
    q = rot.rotvec_to_quat(v)
    # exact float64 reference, written out without the library
    th = mags[:, None]
    with np.errstate(invalid="ignore", divide="ignore"):
        ref = np.concatenate([np.cos(th / 2), np.where(th > 0, np.sin(th / 2) / th, 0.5) * v], axis=-1)
    np.testing.assert_allclose(q, ref, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(rot.quat_to_rotvec(q), v, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(rot.quat_to_rotvec(-q), v, rtol=1e-9, atol=1e-15)  # sign-invariant


def test_angvel_vs_mujoco(data):
    q0 = data["q1"]
    # q1 = q0 rotated by a moderate body-frame increment so finite differences are well defined
    inc = rot.rotvec_to_quat(0.3 * data["v"])
    q1 = rot.quat_mul(q0, inc)
    dt = 0.02
    w_body = rot.angvel_from_quats(q0, q1, dt, frame="body")
    np.testing.assert_allclose(w_body, _mj_sub(q1, q0) / dt, atol=TOL64 / dt)
    np.testing.assert_allclose(w_body, 0.3 * data["v"] / dt, atol=1e-6)  # |0.3 v| < pi here
    w_world = rot.angvel_from_quats(q0, q1, dt, frame="world")
    np.testing.assert_allclose(w_world, rot.quat_rotate(q0, w_body), atol=1e-6)
    np.testing.assert_allclose(rot.angvel_from_quats(q0, q1, dt), w_world)
    with pytest.raises(ValueError, match="frame must be 'world' or 'body'"):
        rot.angvel_from_quats(q0, q1, dt, frame="local")


# ------------------------------------------------------------------------------------------ Rot6D


def test_rot6d(data):
    q1 = data["q1"]
    R = rot.quat_to_mat(q1)
    x = rot.mat_to_rot6d(R)
    assert x.shape == (N, 6)
    np.testing.assert_allclose(x[:, :3], R[:, :, 0])
    np.testing.assert_allclose(x[:, 3:], R[:, :, 1])
    np.testing.assert_allclose(rot.rot6d_to_mat(x), R, atol=1e-12)
    assert np.all(_same_rot(rot.rot6d_to_quat(rot.quat_to_rot6d(q1)), q1) < 1e-12)
    # perturbed / scaled 6D -> proper rotation whose first column is the normalized first vector
    rng = np.random.default_rng(2)
    xn = 2.0 * x + 0.2 * rng.normal(size=x.shape)
    Rn = rot.rot6d_to_mat(xn)
    np.testing.assert_allclose(Rn.transpose(0, 2, 1) @ Rn, np.broadcast_to(np.eye(3), Rn.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(Rn), 1, atol=1e-12)
    np.testing.assert_allclose(Rn[:, :, 0], xn[:, :3] / np.linalg.norm(xn[:, :3], axis=-1, keepdims=True))


# ------------------------------------------------------------------------------------------ slerp


def _mj_slerp(q0, q1, t):
    """Reference: q0 * exp(t * log(q0^{-1} q1)) via MuJoCo (shortest path)."""
    out = np.zeros((len(q0), 4))
    for i in range(len(q0)):
        r = np.zeros(3)
        mujoco.mju_subQuat(r, q1[i], q0[i])
        ang = np.linalg.norm(r)
        dq = np.array([1.0, 0, 0, 0])
        if ang > 0:
            mujoco.mju_axisAngle2Quat(dq, r / ang, t[i] * ang)
        mujoco.mju_mulQuat(out[i], q0[i], dq)
    return out


def test_slerp(data):
    q0, q1, t = data["q1"], data["q2"], data["t"]
    np.testing.assert_allclose(rot.slerp(q0, q1, 0.0), q0, atol=1e-12)
    assert np.all(_same_rot(rot.slerp(q0, q1, 1.0), q1) < 1e-12)
    mid = rot.slerp(q0, q1, 0.5)
    assert np.all(_same_rot(mid, _mj_slerp(q0, q1, np.full(N, 0.5))) < TOL64)
    # equal angular steps both sides of the midpoint
    np.testing.assert_allclose(rot.quat_angle_error(q0, mid), rot.quat_angle_error(mid, q1), atol=TOL64)
    out = rot.slerp(q0, q1, t)
    assert np.all(_same_rot(out, _mj_slerp(q0, q1, t)) < TOL64)
    np.testing.assert_allclose(np.linalg.norm(out, axis=-1), 1, atol=1e-12)
    # shortest path: flipping the sign of q1 changes nothing
    np.testing.assert_allclose(rot.slerp(q0, -q1, t), out, atol=1e-12)
    # t broadcasting: (5,) times against one pair
    ts = np.linspace(0, 1, 5)
    assert rot.slerp(q0[0], q1[0], ts).shape == (5, 4)
    # the t-grid over one pair gives equally spaced angles
    qs = rot.slerp(q0[0], q1[0], ts)
    steps = rot.quat_angle_error(qs[:-1], qs[1:])
    np.testing.assert_allclose(steps, steps[0], atol=1e-9)


def test_slerp_near_identical(data):
    q0 = data["q1"]
    for eps in (0.0, 1e-12, 1e-7, 5e-4, 2e-3):
        q1 = rot.quat_mul(q0, rot.rotvec_to_quat(eps * data["axis"]))
        out = rot.slerp(q0, q1, data["t"])
        assert np.all(np.isfinite(out))
        np.testing.assert_allclose(np.linalg.norm(out, axis=-1), 1, atol=1e-12)
        np.testing.assert_allclose(rot.quat_angle_error(q0, out), data["t"] * eps, atol=1e-9)
    # antipodal representation of the same rotation
    np.testing.assert_allclose(rot.slerp(q0, -q0, 0.3), q0, atol=1e-12)


# ------------------------------------------------------------------------------------------ yaw / tilt


def test_yaw_decomposition(data):
    q = data["q1"]
    yaw_q, tilt = rot.quat_yaw_only(q), rot.quat_remove_yaw(q)
    np.testing.assert_allclose(rot.quat_mul(yaw_q, tilt), q, atol=1e-12)
    np.testing.assert_allclose(yaw_q[:, 1:3], 0)
    np.testing.assert_allclose(rot.quat_yaw(tilt), 0, atol=1e-9)
    # yaw = heading of the body x-axis on the ground plane
    xb = rot.quat_rotate(q, np.array([1.0, 0, 0]))
    np.testing.assert_allclose(rot.quat_yaw(q), np.arctan2(xb[:, 1], xb[:, 0]), atol=1e-12)
    # a pure z rotation of angle a (|a| < pi) has yaw a; pre-multiplying by it adds to the yaw
    a = np.linspace(-3.0, 3.0, N)
    qz = rot.quat_from_axis_angle(np.array([0, 0, 1.0]), a)
    np.testing.assert_allclose(rot.quat_yaw(qz), a, atol=1e-12)
    # the tilt is unchanged by a world yaw (up to the quaternion sign: the half yaw angle may wrap)
    assert np.all(_same_rot(rot.quat_remove_yaw(rot.quat_mul(qz, q)), tilt) < 1e-9)
    dyaw = np.angle(np.exp(1j * (rot.quat_yaw(rot.quat_mul(qz, q)) - rot.quat_yaw(q) - a)))
    np.testing.assert_allclose(dyaw, 0, atol=1e-9)


def test_tilt_angle_error(data):
    q1, q2 = data["q1"], data["q2"]
    err = rot.tilt_angle_error(q1, q2)
    assert np.all((err >= 0) & (err <= np.pi))
    # == angle between projected gravities
    g1, g2 = rot.projected_gravity(q1), rot.projected_gravity(q2)
    np.testing.assert_allclose(err, np.arccos(np.clip(np.sum(g1 * g2, -1), -1, 1)), atol=1e-6)
    # == min over world yaw offsets of the full angle error (brute force on a fine grid)
    psi = np.linspace(-np.pi, np.pi, 4001)
    qz = rot.quat_from_axis_angle(np.array([0, 0, 1.0]), psi)  # (P, 4)
    full = rot.quat_angle_error(q1[:, None], rot.quat_mul(qz[None], q2[:, None]))  # (N, P)
    np.testing.assert_allclose(full.min(axis=1), err, atol=1e-5)
    assert np.all(full.min(axis=1) >= err - 1e-12)
    # invariant to independent world yaws; a pure yaw difference is zero error; a pure pitch difference counts
    za = rot.quat_from_axis_angle(np.array([0, 0, 1.0]), data["angle"])
    zb = rot.quat_from_axis_angle(np.array([0, 0, 1.0]), data["t"] * 5)
    err_yawed = rot.tilt_angle_error(rot.quat_mul(za, q1), rot.quat_mul(zb, q2))
    np.testing.assert_allclose(err_yawed, err, atol=1e-9)
    np.testing.assert_allclose(rot.tilt_angle_error(q1, rot.quat_mul(za, q1)), 0, atol=1e-7)
    py = rot.quat_from_axis_angle(np.array([0, 1.0, 0]), np.array([0.2, 0.7]))
    np.testing.assert_allclose(rot.tilt_angle_error(py[0], py[1]), 0.5, atol=1e-12)
    # the full angle error is >= the tilt error
    assert np.all(rot.quat_angle_error(q1, q2) >= err - 1e-12)


def test_projected_gravity_and_layout_conversions(data):
    np.testing.assert_allclose(rot.projected_gravity(np.array([1.0, 0, 0, 0])), [0, 0, -1])
    q = data["q1"]
    R = rot.quat_to_mat(q)
    np.testing.assert_allclose(rot.projected_gravity(q), -R[:, 2, :], atol=1e-12)  # R^T (0,0,-1)
    # 90 deg pitch about y: body x points down, so gravity in body is +x
    qp = rot.quat_from_axis_angle(np.array([0, 1.0, 0]), np.pi / 2)
    np.testing.assert_allclose(rot.projected_gravity(qp), [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(rot.xyzw_to_wxyz(np.array([1, 2, 3, 4.0])), [4, 1, 2, 3])
    np.testing.assert_allclose(rot.wxyz_to_xyzw(np.array([4, 1, 2, 3.0])), [1, 2, 3, 4])
    np.testing.assert_allclose(rot.xyzw_to_wxyz(rot.wxyz_to_xyzw(q)), q)


# ------------------------------------------------------------------------------------------ gradients


def test_grads_finite_at_identity():
    z = jnp.zeros(3)
    J = jax.jacfwd(rot.rotvec_to_quat)(z)
    np.testing.assert_allclose(J, np.vstack([np.zeros((1, 3)), 0.5 * np.eye(3)]), atol=1e-7)
    g = jax.grad(lambda v: rot.rotvec_to_quat(v).sum())(z)
    np.testing.assert_allclose(g, [0.5, 0.5, 0.5], atol=1e-7)
    Jl = jax.jacrev(rot.quat_to_rotvec)(jnp.array([1.0, 0, 0, 0]))
    np.testing.assert_allclose(Jl, np.hstack([np.zeros((3, 1)), 2 * np.eye(3)]), atol=1e-6)
    ident = jnp.array([1.0, 0, 0, 0])
    fns = (
        lambda q: rot.quat_angle(q),
        lambda q: rot.quat_angle_error(ident, q),
        lambda q: rot.tilt_angle_error(ident, q),
        lambda q: rot.slerp(ident, q, 0.3).sum(),
        lambda q: rot.mat_to_quat(rot.quat_to_mat(q)).sum(),
        lambda q: rot.quat_to_axis_angle(q)[1],
    )
    grads = jax.jit(lambda q: [jax.grad(f)(q) for f in fns])(ident)
    for i, g in enumerate(grads):
        assert np.all(np.isfinite(np.asarray(g))), i


# ------------------------------------------------------------------------------------------ jitted jnp path


def _all_outputs(q1, q2, v, axis, angle, t):
    return dict(
        mul=rot.quat_mul(q1, q2),
        conj=rot.quat_conj(q1),
        rotate=rot.quat_rotate(q1, v),
        rotate_inv=rot.quat_rotate_inv(q1, v),
        mat=rot.quat_to_mat(q1),
        mat_to_quat=rot.mat_to_quat(rot.quat_to_mat(q1)),
        axis_angle=rot.quat_from_axis_angle(axis, angle),
        to_axis=rot.quat_to_axis_angle(q1)[0],
        to_angle=rot.quat_to_axis_angle(q1)[1],
        rotvec=rot.quat_to_rotvec(q1),
        from_rotvec=rot.rotvec_to_quat(v),
        rot6d=rot.quat_to_rot6d(q1),
        rot6d_quat=rot.rot6d_to_quat(rot.quat_to_rot6d(q1)),
        slerp=rot.slerp(q1, q2, t),
        yaw=rot.quat_yaw(q1),
        yaw_only=rot.quat_yaw_only(q1),
        remove_yaw=rot.quat_remove_yaw(q1),
        angle=rot.quat_angle(q1),
        angle_err=rot.quat_angle_error(q1, q2),
        tilt_err=rot.tilt_angle_error(q1, q2),
        grav=rot.projected_gravity(q1),
        angvel_w=rot.angvel_from_quats(q1, q2, 0.02, frame="world") * 0.02,
        angvel_b=rot.angvel_from_quats(q1, q2, 0.02, frame="body") * 0.02,
        xyzw=rot.wxyz_to_xyzw(q1),
    )


@pytest.fixture(scope="module")
def jitted_outputs(data):
    args = [data[k] for k in ("q1", "q2", "v", "axis", "angle", "t")]
    f = jax.jit(jax.vmap(_all_outputs))  # per-sample vmap over rank-1 inputs, like env code does
    out32 = f(*[jnp.asarray(a, jnp.float32) for a in args])
    ref64 = _all_outputs(*args)
    return out32, ref64


ANGLE_KEYS = ("yaw", "rotvec", "angvel_w", "angvel_b", "tilt_err", "angle_err", "to_angle")


def test_jnp_jit_path_matches_numpy(jitted_outputs):
    out32, ref64 = jitted_outputs
    assert set(out32) == set(ref64)
    for k in ref64:
        o = out32[k]
        assert isinstance(o, jax.Array) and o.dtype == jnp.float32, k
        assert isinstance(ref64[k], np.ndarray) and ref64[k].dtype == np.float64, k
        assert o.shape == ref64[k].shape, k
        # angle-valued outputs near +-pi and arccos-style quantities lose a little more in float32
        tol = 5e-5 if k in ANGLE_KEYS else TOL32
        np.testing.assert_allclose(np.asarray(o), ref64[k], atol=tol, err_msg=k)
