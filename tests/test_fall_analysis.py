"""eval.fall_analysis: the phase labels, the two training tilt tests against the evaluator's orientation test,
the per-segment accounting, and the CLI on the synthetic corpus's lie-down / get-up clip."""

import json

import numpy as np

from eval import fall_analysis as fa
from heracles_jax import rotations as rot


def test_phase_labels_follow_the_reference_pelvis():
    z = np.array([0.8, 0.8, 0.5, 0.2, 0.1, 0.35, 0.2, 0.4, 0.7, 0.8])
    assert list(fa.phase_labels(z)) == ["pre", "pre", "pre", "down", "down", "pre", "down", "rise", "up", "up"]
    assert set(fa.phase_labels(np.full(5, 0.8))) == {"pre"}
    assert list(fa.phase_labels(np.array([0.8, 0.2, 0.4])))[-1] == "rise"  # never up again: rising to the end


def test_gravity_z_test_is_blind_to_the_wrong_side_the_angle_test_is_not():
    y = np.array([0.0, 1.0, 0.0])
    back = np.asarray(rot.quat_from_axis_angle(y, -np.pi / 2))
    belly = np.asarray(rot.quat_from_axis_angle(y, np.pi / 2))
    upright = np.array([1.0, 0.0, 0.0, 0.0])
    t = fa.tilt_tests(np.stack([belly, back, upright]), np.stack([back, back, back]))
    assert list(t["ori_failed"]) == [True, False, True]
    assert list(t["gravity_z"]) == [False, False, True]  # upright against lying: g_z -1 vs 0
    assert list(t["gravity_angle"]) == [True, False, True]


def test_segment_row_counts_lost_frames_by_phase_and_names_the_first_failed_test():
    z = np.array([0.8, 0.6, 0.2, 0.1, 0.2, 0.5, 0.7, 0.8])
    err = np.zeros((6, 5))
    err[:, 4] = [1, 1, 1, 0, 0, 1]  # frames 3, 4 lost (on the ground), the early stop after frame 5
    err[3, 2], err[4, 1] = 1.5, 0.4
    r = fa.segment_row("clip@fall0", z, err, stopped=True)
    assert (r["frames"], r["simulated"], r["first_lost"], r["first_lost_phase"]) == (8, 6, 3, "down")
    assert r["first_lost_test"] == "orientation" and r["first_lost_z_ref"] == 0.1
    assert r["lost_by_phase"] == {"pre": 0, "down": 2, "rise": 0, "up": 0}
    assert r["cr"] == 4 / 8  # unsimulated frames count as lost, as in metrics.summarize
    assert fa.segment_row("ok", z, np.ones((8, 5)), stopped=False)["first_lost"] is None


def test_cli_on_the_synthetic_get_up(tmp_path):
    fa.main(["--tracker", "checkpoints/tracker", "--out", str(tmp_path)])
    s = json.loads((tmp_path / "results.json").read_text())
    (r,) = s["segments"]
    assert r["segment"].startswith("lie_down_get_up")
    assert sum(r["frames_by_phase"].values()) == r["frames"] and r["frames_by_phase"]["down"] > 0
    assert sum(r["lost_by_phase"].values()) <= r["simulated"] <= r["frames"]
    assert r["stopped"] == (r["simulated"] < r["frames"])
    assert r["cr"] <= r["cr_no_stop"] + 1e-9  # the early stop can only cost frames
    assert r["ended_by_gravity_z"] <= r["ori_failed_no_stop"] == r["ended_by_gravity_angle"]
    assert s["totals"]["unsimulated"] == r["frames"] - r["simulated"]
    assert "Fall-and-recovery analysis" in (tmp_path / "results.md").read_text()
