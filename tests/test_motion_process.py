"""Resampling, forward kinematics (MJX and host vs CPU MuJoCo) and finite-difference velocities."""

import mujoco
import numpy as np
import pytest

from heracles_jax import robot
from heracles_jax import rotations as rot
from heracles_jax.motion import kinematics, process
from heracles_jax.motion.raw import RawMotion
from heracles_jax.motion.validate import JointLimits, MotionFormatError

AXIS = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
OMEGA = 1.7  # rad/s about AXIS
Q0 = rot.quat_from_axis_angle(np.array([0.0, 0.0, 1.0]), 0.4)


@pytest.fixture(scope="module")
def model():
    return robot.load_mj_model()


@pytest.fixture(scope="module")
def spec(model):
    return robot.robot_spec(model)


def _rotation(t):
    """Constant angular velocity OMEGA·AXIS (world frame) from Q0."""
    return rot.quat_mul(rot.quat_from_axis_angle(AXIS, OMEGA * t), Q0)


def _raw(fps, n, pos_fn, joint_fn):
    t = np.arange(n) / fps
    return RawMotion("m", "m.csv", fps, pos_fn(t), _rotation(t), joint_fn(t), "csv")


def test_output_times():
    assert len(process.output_times(31, 30.0, 50.0)) == 51  # 1 s -> 51 frames at 50 Hz
    assert len(process.output_times(30, 30.0, 50.0)) == 49  # 29/30 s -> floor(48.33) + 1
    assert process.output_times(3, 30.0, 50.0)[-1] <= 2 / 30


def test_linear_resampling_is_exact_on_linear_motion_and_slerp_on_constant_rotation():
    a, b = np.array([0.1, -0.2, 0.8]), np.array([0.9, 0.3, -0.05])
    c, d = np.linspace(-0.5, 0.5, 29), np.linspace(0.3, -0.2, 29)
    raw = _raw(30.0, 91, lambda t: a + b * t[:, None], lambda t: c + d * t[:, None])
    q = process.resample(raw, 50.0)
    t = np.arange(len(q)) / 50.0
    assert len(q) == 151 and q.shape[1] == 36
    np.testing.assert_allclose(q[:, :3], a + b * t[:, None], atol=1e-12)
    np.testing.assert_allclose(q[:, 7:], c + d * t[:, None], atol=1e-12)
    ref = _rotation(t)
    ref = ref * np.sign(np.sum(ref * q[:, 3:7], axis=1))[:, None]
    np.testing.assert_allclose(q[:, 3:7], ref, atol=1e-10)


def test_cubic_resampling_is_exact_on_quadratic_motion():
    a, b, c = np.array([0.0, 0.1, 0.7]), np.array([0.5, -0.4, 0.2]), np.array([-0.3, 0.6, 0.1])
    f = lambda t: a + b * t[:, None] + c * t[:, None] ** 2  # noqa: E731
    g = lambda t: 0.2 * t[:, None] ** 2 - 0.1 * t[:, None] + np.linspace(-1, 1, 29)  # noqa: E731
    raw = _raw(30.0, 40, f, g)
    q = process.resample(raw, 50.0, "cubic")
    t = np.arange(len(q)) / 50.0
    np.testing.assert_allclose(q[:, :3], f(t), atol=1e-12)
    np.testing.assert_allclose(q[:, 7:], g(t), atol=1e-12)
    lin = process.resample(raw, 50.0, "linear")
    assert np.abs(lin[:, :3] - f(t)).max() > 1e-4  # linear is not exact here: the test can tell them apart


def test_resample_keeps_sign_continuity_and_rejects_too_short():
    t = np.arange(20) / 30.0
    quats = _rotation(t)
    quats[1::2] *= -1  # same rotations, alternating signs
    raw = RawMotion("m", "m.csv", 30.0, np.zeros((20, 3)), quats, np.zeros((20, 29)), "csv")
    q = process.resample(raw, 50.0)
    assert np.all(np.sum(q[1:, 3:7] * q[:-1, 3:7], axis=1) > 0.99)
    short = RawMotion("s", "s.pkl", 60.0, np.zeros((2, 3)), quats[:2], np.zeros((2, 29)), "pkl")
    with pytest.raises(MotionFormatError, match="s.pkl: too short"):
        process.resample(short, 50.0)


# ---------------------------------------------------------------------------------------------------------
# forward kinematics


@pytest.fixture(scope="module")
def random_qpos(spec):
    rng = np.random.default_rng(0)
    n = 1100  # two MJX FK chunks of 1024, the second padded
    lim = JointLimits.from_model()
    q = np.zeros((n, 36))
    q[:, :3] = rng.uniform(-3, 3, size=(n, 3))
    quat = rng.normal(size=(n, 4))
    q[:, 3:7] = quat / np.linalg.norm(quat, axis=1, keepdims=True)
    q[:, 7:] = rng.uniform(lim.lower, lim.upper, size=(n, 29))
    return q


def _mujoco_fk(model, qpos, ids):
    d = mujoco.MjData(model)
    pos, quat = [], []
    for q in qpos:
        d.qpos[:] = q
        mujoco.mj_kinematics(model, d)
        pos.append(d.xpos[ids].copy())
        quat.append(d.xquat[ids].copy())
    return np.array(pos), np.array(quat)


def _same_rotation(a, b, atol):
    sign = np.sign(np.sum(a * b, axis=-1, keepdims=True))
    np.testing.assert_allclose(a * sign, b, atol=atol)


def test_mjx_fk_matches_mujoco(model, spec, random_qpos):
    ids = spec.tracked_body_ids
    ref_pos, ref_quat = _mujoco_fk(model, random_qpos, ids)
    pos, quat = kinematics.mjx_forward_kinematics(model, random_qpos, ids)
    assert pos.dtype == np.float32 and pos.shape == (1100, 14, 3) and quat.shape == (1100, 14, 4)
    np.testing.assert_allclose(pos, ref_pos, atol=1e-5)
    _same_rotation(quat, ref_quat, 1e-5)


def test_host_fk_matches_mujoco(model, spec, random_qpos):
    ids = np.arange(model.nbody)  # every body, not only the tracked ones
    ref_pos, ref_quat = _mujoco_fk(model, random_qpos, ids)
    pos, quat = kinematics.host_forward_kinematics(model, random_qpos, ids, chunk=64)
    np.testing.assert_allclose(pos, ref_pos, atol=1e-5)
    _same_rotation(quat, ref_quat, 1e-5)
    pos64, quat64 = kinematics.host_forward_kinematics(model, random_qpos, ids, dtype=np.float64)
    np.testing.assert_allclose(pos64, ref_pos, atol=1e-12)
    _same_rotation(quat64, ref_quat, 1e-12)


def test_host_fk_handles_joint_offsets_and_non_axis_hinges():
    xml = """<mujoco><worldbody><body name="a"><freejoint/><geom size="0.1"/>
      <body name="b" pos="0.1 0.2 0.3" quat="0.9 0.1 0.3 0.2">
        <joint type="hinge" axis="0.3 0.4 0.5" pos="0.05 0 0.1" ref="0.2"/><geom size="0.1"/>
        <body name="c" pos="0 0 0.4"><joint type="slide" axis="1 1 0"/><joint type="ball" pos="0 0.1 0"/>
          <geom size="0.1"/></body></body></body></worldbody></mujoco>"""
    m = mujoco.MjModel.from_xml_string(xml)
    rng = np.random.default_rng(1)
    q = rng.normal(size=(20, m.nq))
    ids = np.arange(m.nbody)
    ref_pos, ref_quat = _mujoco_fk(m, q, ids)
    pos, quat = kinematics.host_forward_kinematics(m, q, ids, dtype=np.float64)
    np.testing.assert_allclose(pos, ref_pos, atol=1e-12)
    _same_rotation(quat, ref_quat, 1e-12)


# ---------------------------------------------------------------------------------------------------------
# velocities


def _analytic_clip(n=200, fps=50.0):
    t = np.arange(n) / fps
    pos = np.stack([0.3 * t + 0.2 * t**2, -0.1 * t**2, 0.75 + 0.05 * t], axis=1)
    joints = 0.1 * t[:, None] ** 2 * np.linspace(-1, 1, 29) + np.linspace(-0.2, 0.2, 29)
    q = np.concatenate([pos, _rotation(t), joints], axis=1)
    vel = np.stack([0.3 + 0.4 * t, -0.2 * t, 0.05 * np.ones_like(t)], axis=1)
    jvel = 0.2 * t[:, None] * np.linspace(-1, 1, 29)
    return q, vel, jvel


def test_root_and_joint_velocities_match_analytic(model):
    q, vel, jvel = _analytic_clip()
    f = process.fields_from_qpos(q, [len(q)], fk="host", mj_model=model)
    inner = slice(1, -1)  # central differences: exact for quadratic positions / constant angular velocity
    np.testing.assert_allclose(f["root_linvel_w"][inner], vel[inner], atol=1e-4)
    np.testing.assert_allclose(f["joint_vel"][inner], jvel[inner], atol=1e-4)
    w = OMEGA * AXIS
    np.testing.assert_allclose(f["root_angvel_w"], np.broadcast_to(w, (len(q), 3)), atol=2e-4)
    quats = f["root_quat"].astype(np.float64)
    np.testing.assert_allclose(f["root_angvel_b"], rot.quat_rotate_inv(quats, w), atol=2e-4)
    np.testing.assert_allclose(f["root_linvel_b"][inner], rot.quat_rotate_inv(quats, vel)[inner], atol=2e-4)
    np.testing.assert_array_equal(f["qvel"][:, :3], f["root_linvel_w"])
    np.testing.assert_array_equal(f["qvel"][:, 3:6], f["root_angvel_b"])
    np.testing.assert_array_equal(f["qvel"][:, 6:], f["joint_vel"])
    # one-sided at the clip ends: (x1 - x0) / dt
    np.testing.assert_allclose(f["root_linvel_w"][0], (q[1, :3] - q[0, :3]) * 50, atol=1e-4)
    assert all(v.dtype == np.float32 for v in f.values())


def test_velocities_never_cross_clip_boundaries(model):
    q, _, _ = _analytic_clip(60)
    q2 = q.copy()
    q2[:, :3] += 10.0  # a jump between the clips
    f = process.fields_from_qpos(np.concatenate([q, q2]), [60, 60], fk="host", mj_model=model, chunk=16)
    g = process.fields_from_qpos(q, [60], fk="host", mj_model=model)
    for k in ("root_linvel_w", "joint_vel", "body_linvel", "body_angvel"):
        np.testing.assert_allclose(f[k][:60], g[k], atol=1e-4)
        np.testing.assert_allclose(f[k][60:], g[k], atol=1e-4)


def test_body_velocities_match_mujoco_on_smooth_motion(model, spec):
    """Central differences vs MuJoCo's analytic body velocities for a slow sinusoidal motion."""
    fps, n = 50.0, 100
    t = np.arange(n) / fps
    rng = np.random.default_rng(3)
    amp, ph = rng.uniform(-0.3, 0.3, 29), rng.uniform(0, 2 * np.pi, 29)
    q0 = spec.default_qpos
    joints = q0[7:] + amp * np.sin(1.0 * t[:, None] + ph)
    jvel = amp * np.cos(1.0 * t[:, None] + ph)
    w = 0.5 * AXIS
    quat = rot.quat_mul(rot.quat_from_axis_angle(AXIS, 0.5 * t), Q0)
    pos = np.stack([0.2 * np.sin(t), 0.1 * t, 0.75 + 0.02 * np.cos(t)], axis=1)
    v = np.stack([0.2 * np.cos(t), 0.1 * np.ones(n), -0.02 * np.sin(t)], axis=1)
    qpos = np.concatenate([pos, quat, joints], axis=1)
    f = process.fields_from_qpos(qpos, [n], fk="mjx", mj_model=model)
    d = mujoco.MjData(model)
    res = np.zeros(6)
    for k in range(1, n - 1, 7):
        d.qpos[:] = qpos[k]
        d.qvel[:3] = v[k]
        d.qvel[3:6] = rot.quat_rotate_inv(quat[k], w)  # free joint: angular velocity in the body frame
        d.qvel[6:] = jvel[k]
        mujoco.mj_forward(model, d)
        np.testing.assert_allclose(f["qvel"][k], d.qvel, atol=2e-3)
        for i, b in enumerate(spec.tracked_body_ids):
            mujoco.mj_objectVelocity(model, d, mujoco.mjtObj.mjOBJ_XBODY, b, res, 0)  # world frame, at xpos
            np.testing.assert_allclose(f["body_angvel"][k, i], res[:3], atol=2e-3)
            np.testing.assert_allclose(f["body_linvel"][k, i], res[3:], atol=2e-3)
            np.testing.assert_allclose(f["body_pos"][k, i], d.xpos[b], atol=1e-5)


def test_angular_velocity_kernel_matches_rotations():
    rng = np.random.default_rng(4)
    a = rot.quat_normalize(rng.normal(size=(500, 4)))
    b = rot.quat_normalize(a + 0.3 * rng.normal(size=(500, 4)))
    b[::3] *= -1  # sign flips must not matter
    h = rng.uniform(0.01, 0.1, 500)
    np.testing.assert_allclose(
        process.angular_velocity(a, b, h), rot.angvel_from_quats(a, b, h, "world"), rtol=1e-9, atol=1e-9
    )
    v = rng.normal(size=(500, 3))
    np.testing.assert_allclose(process.rotate_inv(a, v), rot.quat_rotate_inv(a, v), atol=1e-12)
