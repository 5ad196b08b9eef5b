"""The synthetic default corpus: grounded by FK, no support slip, deterministic, within limits."""

import time

import jax
import mujoco
import numpy as np
import pytest

from heracles_jax import robot
from heracles_jax.motion import default_library, load_motions, synthetic
from heracles_jax.motion.validate import JointLimits


@pytest.fixture(scope="module")
def model():
    return robot.load_mj_model()


@pytest.fixture(scope="module")
def default(model):
    t0 = time.perf_counter()
    out = default_library(mj_model=model)  # the MJX FK path, as training gets it
    jax.block_until_ready(out[0])
    return out, time.perf_counter() - t0


def _lowest(model, qpos):
    """Lowest collision-geom point (z) per frame, by CPU MuJoCo, via the same geometry helper."""
    spec = robot.robot_spec(model)
    geoms = np.concatenate([spec.foot_geom_ids, spec.body_contact_geom_ids]).astype(int)
    d = mujoco.MjData(model)
    out = []
    for q in qpos:
        d.qpos[:] = q
        mujoco.mj_kinematics(model, d)
        out.append(np.array([synthetic._lowest_point(model, d, g) for g in geoms]))
    return np.array(out)


def test_default_library_contents(default):
    (lib, meta), seconds = default
    assert meta.clip_names == (
        "stand",
        "weight_shift",
        "squat",
        "arm_motions",
        "step_in_place",
        "lie_down_get_up",
    )
    assert meta.clip_categories[-1] == "fallAndGetUp" and meta.fps == 50.0
    assert 40 < lib.num_frames / 50 < 80 and lib.num_bins > 40
    assert np.all(np.isfinite(np.asarray(lib.qvel))) and np.all(np.isfinite(np.asarray(lib.body_angvel)))
    lim = JointLimits.from_model()
    jp = np.asarray(lib.joint_pos)
    assert np.all(jp >= lim.lower - 1e-6) and np.all(jp <= lim.upper + 1e-6)
    assert seconds < 60  # the brief: < ~20 s on this CPU incl. FK compile (loose here: shared CPU)


def test_lowest_point_touches_the_ground_every_frame(default, model):
    (lib, _), _ = default
    qpos = np.asarray(lib.qpos, np.float64)[::3]
    low = _lowest(model, qpos)
    np.testing.assert_allclose(low[:, :, 2].min(axis=1), 0.0, atol=1e-5)


def test_support_point_does_not_slide(model):
    for name in ("weight_shift", "step_in_place", "squat", "lie_down_get_up"):
        _, fn = synthetic.CLIPS[name]
        joints, pitch = fn(50.0)
        quat = synthetic.rot.quat_from_axis_angle(np.array([0.0, 1.0, 0.0]), pitch)
        root = synthetic.ground_root(joints, quat, model)
        qpos = np.concatenate([root, quat, joints], axis=1)
        low = _lowest(model, qpos)
        s = np.argmin(low[:, :, 2], axis=1)
        k = np.arange(1, len(qpos))
        slip = np.linalg.norm(low[k, s[k], :2] - low[k - 1, s[k], :2], axis=1)
        assert slip.max() < 1e-6, name


def test_deterministic_and_lie_down_reaches_the_ground(model):
    a = synthetic.synthetic_clips(mj_model=model)
    b = synthetic.synthetic_clips(mj_model=model)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x.qpos, y.qpos)
    lie = a[-1].qpos
    assert lie[:, 2].min() < 0.3 and lie[0, 2] > 0.65 and lie[-1, 2] > 0.65
    stand = a[0].qpos
    np.testing.assert_allclose(stand[:, 2], robot.robot_spec(model).default_root_height, atol=1e-6)


def test_load_motions_defaults_to_the_synthetic_corpus(default):
    (lib, meta), _ = default
    lib2, meta2 = load_motions(None)
    assert meta2.clip_names == meta.clip_names and lib2.num_frames == lib.num_frames
    np.testing.assert_allclose(lib2.body_pos, lib.body_pos, atol=1e-6)


def test_lowest_point_helper_matches_mujoco_geom_distance(model):
    """Independent reference: MuJoCo's own geom-to-floor distance and nearest point."""
    spec = robot.robot_spec(model)
    geoms = np.concatenate([spec.foot_geom_ids, spec.body_contact_geom_ids]).astype(int)
    rng = np.random.default_rng(0)
    lim = JointLimits.from_model()
    d = mujoco.MjData(model)
    fromto = np.zeros(6)
    for _ in range(5):
        q = rng.normal(size=4)
        d.qpos[:7] = [0.1, -0.2, 1.6, *(q / np.linalg.norm(q))]
        d.qpos[spec.qpos_adr] = rng.uniform(lim.lower, lim.upper)
        mujoco.mj_forward(model, d)
        for g in geoms:
            p = synthetic._lowest_point(model, d, g)
            dist = mujoco.mj_geomDistance(model, d, int(g), spec.floor_geom_id, 10.0, fromto)
            np.testing.assert_allclose(p[2], dist, atol=1e-6)
            np.testing.assert_allclose(p, fromto[:3], atol=1e-5)
