"""heracles_jax/motion/floor.py: the lowest point of the collision geoms against MuJoCo's own contact distance,
the lift of a sunk clip onto the floor, the smoothing's guarantees, and the build option that applies it."""

import mujoco
import numpy as np
import pytest

from heracles_jax import robot
from heracles_jax.motion import floor, synthetic_clips


@pytest.fixture(scope="module")
def model():
    return robot.load_mj_model()


@pytest.fixture(scope="module")
def stand(model):
    return np.asarray(next(c for c in synthetic_clips(mj_model=model) if c.name == "stand").qpos, np.float64)


def _mujoco_floor_distance(model, qpos):
    """MuJoCo's signed distance of the nearest robot geom to the floor plane (mj_collision, wide margin)."""
    m = robot.load_mj_model()
    m.geom_margin[:] = 1.0
    d = mujoco.MjData(m)
    d.qpos[:] = qpos
    mujoco.mj_forward(m, d)
    return min(d.contact[i].dist for i in range(d.ncon))


def test_lowest_point_equals_mujocos_floor_distance(model, stand):
    # a tilted, crouched pose: capsules and spheres at odd angles; MuJoCo's plane distances are the reference
    q = stand[0].copy()
    q[3:7] = [np.cos(0.4), np.sin(0.4), 0.0, 0.0]  # rolled 0.8 rad
    q[7:] += np.linspace(-0.4, 0.4, model.nq - 7)
    q[2] = 0.3
    assert floor.lowest_point(model, q) == pytest.approx(_mujoco_floor_distance(model, q), abs=1e-6)
    assert floor.lowest_point(model, stand[0]) == pytest.approx(_mujoco_floor_distance(model, stand[0]), abs=1e-6)


def test_lift_puts_a_sunk_stretch_on_the_floor_and_leaves_the_rest(model, stand):
    q = stand[:60].copy()
    z0 = floor.lowest_points(model, q)
    q[20:30, 2] -= 0.05  # ten frames sunk 5 cm (minus whatever clearance the stand has)
    lifted, off = floor.lift(q, model, smooth=3)
    low = floor.lowest_points(model, lifted)
    assert low.min() >= -1e-6  # nothing below the floor any more
    assert off.max() == pytest.approx(max(0.0, 0.05 - z0[20:30].min()), abs=1e-6)
    np.testing.assert_array_equal(lifted[:, 3:], q[:, 3:])  # only the root height moves
    np.testing.assert_array_equal(lifted[:14, 2], q[:14, 2])  # farther than 2·smooth frames: untouched
    np.testing.assert_array_equal(lifted[36:, 2], q[36:, 2])
    assert np.abs(np.diff(off)).max() <= off.max() / 7 + 1e-12  # no step larger than max/(2·smooth+1)
    same, zero = floor.lift(stand[:20], model)
    assert not zero.any() and np.array_equal(same, stand[:20])


def test_smoothed_need_bounds():
    rng = np.random.default_rng(0)
    need = np.maximum(0, rng.normal(size=200)) * (rng.random(200) < 0.1)
    for s in (0, 1, 4):
        out = floor.smoothed_need(need, s)
        assert out.shape == need.shape and np.all(out >= need - 1e-12)
        assert np.abs(np.diff(out)).max() <= need.max() / (2 * s + 1) + 1e-12


def test_build_lifts_only_matching_clips_and_reports_it(tmp_path, model, stand):
    # BuildConfig.floor: clips matching a pattern are lifted (a report line says how much), others kept as read
    from heracles_jax.motion.build import BuildConfig, load_clips

    q = stand[:40].copy()
    q[:, 2] -= 0.04  # the whole clip 4 cm into the floor
    quat_xyzw = q[:, [4, 5, 6, 3]]
    for name in ("fallAndGetUp9_subject9", "walk9_subject9"):
        np.savetxt(tmp_path / f"{name}.csv", np.concatenate([q[:, :3], quat_xyzw, q[:, 7:]], 1), delimiter=",",
                   fmt="%.9f")
    clips, report = load_clips([tmp_path], BuildConfig(floor=("fallAndGetUp*",), source_fps=50.0))
    by = {c.name: np.asarray(c.qpos) for c in clips}
    assert floor.lowest_points(model, by["fallAndGetUp9_subject9"]).min() >= -1e-5
    assert floor.lowest_points(model, by["walk9_subject9"]).min() < -0.03
    lines = [w for w in report.warnings if "lifted to the floor" in w]
    assert len(lines) == 1 and lines[0].startswith("fallAndGetUp9_subject9: 40 of 40 frames")
