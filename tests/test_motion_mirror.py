"""Left-right mirroring of G1 motions against MuJoCo's forward kinematics of our model."""

import mujoco
import numpy as np
import pytest

from heracles_jax import robot
from heracles_jax.motion import mirror
from heracles_jax.motion.raw import RawMotion


@pytest.fixture(scope="module")
def model():
    return robot.load_mj_model()


def _joint_ranges(m):
    ids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n) for n in robot.JOINT_NAMES]
    return np.array([m.jnt_range[j] for j in ids])


def test_mirrored_ranges_are_the_counterparts(model):
    # a mirrored motion stays within the joint limits only if the model is symmetric: joint i's range is its
    # counterpart's range under the mirror sign
    perm, sign = mirror.joint_map()
    r = _joint_ranges(model)
    mirrored = np.sort(sign[:, None] * r[perm], axis=1)
    np.testing.assert_allclose(mirrored, r, atol=1e-6)
    assert sorted(perm) == list(range(robot.NUM_JOINTS)) and np.all(perm[perm] == np.arange(robot.NUM_JOINTS))


def test_bodies_of_the_mirrored_pose_are_the_reflected_counterparts(model):
    rng = np.random.default_rng(0)
    r = _joint_ranges(model)
    d, dm = mujoco.MjData(model), mujoco.MjData(model)
    body_names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, b) for b in range(1, model.nbody)]
    other = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, mirror.counterpart(n)) for n in body_names]
    assert min(other) > 0 and sum(n.startswith("left_") for n in body_names) > 10
    for _ in range(5):
        q = np.concatenate([rng.normal(size=3), rng.normal(size=4), rng.uniform(r[:, 0], r[:, 1])])
        q[3:7] /= np.linalg.norm(q[3:7])
        d.qpos[:], dm.qpos[:] = q, mirror.mirror_qpos(q)
        mujoco.mj_kinematics(model, d)
        mujoco.mj_kinematics(model, dm)
        for b, o in zip(range(1, model.nbody), other):
            # 1e-4 m: the G1's shoulders sit 10 µm off symmetric (y = 0.10022 left, -0.10021 right, as in
            # Unitree's model); every other offset is exactly mirrored
            np.testing.assert_allclose(dm.xpos[o], mirror.REFLECT * d.xpos[b], atol=1e-4,
                                       err_msg=body_names[b - 1])
            qm, qr = dm.xquat[o], mirror.mirror_quat(d.xquat[b])
            assert min(np.abs(qm - qr).max(), np.abs(qm + qr).max()) < 1e-9, body_names[b - 1]
    np.testing.assert_allclose(mirror.mirror_qpos(mirror.mirror_qpos(q)), q)  # an involution


def test_mirror_motion_and_bad_joint_names():
    T = 4
    raw = RawMotion(name="fallAndGetUp1_subject1", path="x.csv", fps=30.0, root_pos=np.ones((T, 3)),
                    root_quat=np.tile([1.0, 0.0, 0.0, 0.0], (T, 1)), joint_pos=np.arange(T * 29.0).reshape(T, 29),
                    fmt="csv")
    m = mirror.mirror_motion(raw)
    assert m.name == "fallAndGetUp1_subject1_mirror" and m.notes == ("mirrored left-right",)
    np.testing.assert_array_equal(m.root_pos[:, 1], -1.0)
    q = np.concatenate([m.root_pos, m.root_quat, m.joint_pos], 1)
    np.testing.assert_allclose(q, mirror.mirror_qpos(np.concatenate([raw.root_pos, raw.root_quat, raw.joint_pos], 1)))
    with pytest.raises(ValueError, match="no counterpart"):
        mirror.joint_map(("left_knee_joint",))
    with pytest.raises(ValueError, match="mirror sign"):
        mirror.joint_map(("left_twist_joint", "right_twist_joint"))


def test_build_adds_mirrored_copies_of_matching_clips(tmp_path):
    # BuildConfig.mirror: matching clips enter twice, the copy named NAME_mirror and equal to mirror_qpos of the
    # original frames (resampling commutes with the mirror: linear in positions and joints, slerp of mirrored
    # quaternions); other clips once
    from heracles_jax.motion import formats
    from heracles_jax.motion.build import BuildConfig, load_clips
    from heracles_jax.motion.validate import JointLimits

    rng = np.random.default_rng(1)
    lim = JointLimits.from_model()
    t = 40
    for name in ("fallAndGetUp9_subject9", "walk9_subject9"):
        pos = np.c_[np.linspace(0, 1, t), rng.normal(0, 0.1, t), np.full(t, 0.7)]
        joints = lim.lower + (lim.upper - lim.lower) * rng.uniform(0.2, 0.8, size=(t, robot.NUM_JOINTS))
        quat_xyzw = np.tile([0.0, 0.0, np.sin(0.2), np.cos(0.2)], (t, 1))
        np.savetxt(tmp_path / f"{name}.csv", np.concatenate([pos, quat_xyzw, joints], 1), delimiter=",", fmt="%.9f")
    clips, report = load_clips([tmp_path], BuildConfig(mirror=("fallAndGetUp*", "nope*")))
    assert [w for w in report.warnings if w.startswith("mirror pattern")] == ["mirror pattern 'nope*' matched no clip"]
    by = {c.name: c for c in clips}
    assert sorted(by) == ["fallAndGetUp9_subject9", "fallAndGetUp9_subject9_mirror", "walk9_subject9"]
    assert by["fallAndGetUp9_subject9_mirror"].category == by["fallAndGetUp9_subject9"].category
    np.testing.assert_allclose(by["fallAndGetUp9_subject9_mirror"].qpos,
                               mirror.mirror_qpos(by["fallAndGetUp9_subject9"].qpos), atol=1e-9)
    assert len(load_clips([tmp_path])[0]) == 2 and formats.discover([tmp_path])
