"""CPU evaluator metrics on constructed cases: perfect tracking (robot pinned to the reference) gives CR 100 %
and zero errors; a robot lying on the floor under a standing reference gives CR 0 % and the early stop;
frame alignment of the rollout; pushes and the report's aggregation."""

import math

import numpy as np
import pytest

from eval import policy, report
from eval.observe import FRAME
from eval.rollout import RolloutConfig, Runner
from eval.sets import ClipRef, PushConfig, clip_refs, stable_seed
from heracles_jax import rotations as rot
from heracles_jax.motion import library, synthetic


@pytest.fixture(scope="module")
def clips():
    cl = synthetic.synthetic_clips()
    lib, meta = library.library_from_clips([cl[0], cl[2]], fk="host")  # stand, squat
    return clip_refs(lib, meta)


@pytest.fixture(scope="module")
def runner(tmp_path_factory, clips):
    path = policy.export_untrained_tracker(tmp_path_factory.mktemp("trk"))
    r = Runner(policy.load_tracker(path))
    r.warmup(clips[0])
    return r


def _short(clip: ClipRef, n: int) -> ClipRef:
    return ClipRef(clip.name, clip.category, clip.frames[:n], clip.win[:n], clip.fps)


def test_perfect_tracking_gives_full_completion_and_zero_errors(runner, clips):
    clip = _short(clips[1], 120)  # squat: moving joints, moving root height
    res = runner.run(clip, RolloutConfig(kinematic=True))
    assert res["frames"] == 120 and res["simulated"] == 120 and not res["stopped"]
    assert res["cr"] == 1.0
    for k in ("joint_err", "height_err", "ori_err", "linvel_err"):
        assert res[k] == pytest.approx(0.0, abs=1e-6), k
    # the metric compares frame t with reference frame t: one frame of lag would show up as joint error
    q = FRAME.unpack(clip.frames)["joint_pos"]
    assert np.linalg.norm(q[1:] - q[:-1], axis=1).mean() > 1e-3


def test_one_compile_per_step_function(runner, clips):
    for clip in (_short(clips[0], 30), _short(clips[1], 45)):  # different clips and lengths
        runner.run(clip, RolloutConfig())
    assert runner._act[True]._cache_size() == 1 and runner._act[False]._cache_size() == 1


def test_fallen_robot_scores_zero_and_stops(runner, clips):
    clip = _short(clips[0], 200)  # standing reference, 4 s
    q = FRAME.unpack(clip.frames[0])["qpos"].astype(np.float64).copy()
    q[2] = 0.12  # pelvis on the floor, lying on the back
    q[3:7] = np.asarray(rot.quat_from_axis_angle(np.array([0.0, 1.0, 0.0]), -np.pi / 2))
    res = runner.run(clip, RolloutConfig(fall_seconds=0.5), init_qpos=q)
    assert res["cr"] == 0.0
    assert res["stopped"] and res["simulated"] == 26  # > 25 failing frames (0.5 s at 50 Hz) in a row
    assert res["height_err"] > 0.3 and res["frames"] == 200
    full = runner.run(clip, RolloutConfig(fall_seconds=math.inf), init_qpos=q)
    assert full["simulated"] == 200 and full["cr"] < 0.05  # no early stop: it stays down


def test_pushes_are_seeded_and_applied(runner, clips):
    push = PushConfig(magnitude=1.0, interval_s=0.5)
    k1 = push.kicks(100, 0.02, stable_seed(0, "full", "stand", 1.0))
    k2 = push.kicks(100, 0.02, stable_seed(0, "full", "stand", 1.0))
    assert sorted(k1) == [25, 50, 75]
    for s in k1:
        np.testing.assert_array_equal(k1[s], k2[s])
        assert np.linalg.norm(k1[s][:2]) == pytest.approx(1.0)
    assert stable_seed(0, "full", "stand", 1.0) != stable_seed(0, "full", "squat", 1.0)
    clip = _short(clips[0], 60)
    a = runner.run(clip, RolloutConfig(push=PushConfig(magnitude=1.5, interval_s=0.4)), seed=3)
    b = runner.run(clip, RolloutConfig(push=PushConfig(magnitude=1.5, interval_s=0.4)), seed=3)
    c = runner.run(clip, RolloutConfig(), seed=3)
    assert a["pushes"] >= 1 and c["pushes"] == 0
    np.testing.assert_array_equal(a["errors"], b["errors"])  # deterministic for a seed
    assert not np.array_equal(a["errors"][:a["simulated"]], c["errors"][:a["simulated"]])


def test_report_aggregates_frame_weighted():
    common = dict(set="full", push=0.0, method="A")
    rows = [dict(common, clip="x", cr=1.0, frames=100, joint_err=0.1, height_err=0.0, ori_err=0.0,
                 linvel_err=0.2, stopped=False, sim_s=2.0, wall_s=0.1),
            dict(common, clip="y", cr=0.0, frames=300, joint_err=0.5, height_err=0.4, ori_err=1.3,
                 linvel_err=1.0, stopped=True, sim_s=1.0, wall_s=0.2)]
    (agg,) = report.aggregates(rows)
    assert agg["cr"] == pytest.approx(0.25) and agg["joint_err"] == pytest.approx(0.4)
    assert agg["fell"] == 1 and agg["realtime"] == pytest.approx(10.0)
    base = dict(agg, method="B", cr=0.5, joint_err=0.8)
    md = report.method_table([agg, base], "full", ["B", "A"], baseline="B")
    assert "| B (baseline) | 50.0 |" in md and "25.0 (-50.0%)" in md and "0.400 (-50.0%)" in md
