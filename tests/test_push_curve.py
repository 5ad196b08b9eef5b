"""eval.push_curve: pooling results files that differ only in push directions, against metrics.aggregate on
the pooled rollouts; pushes counted; the per-file range; bad input as one clear error."""

import json

import numpy as np
import pytest

from eval import push_curve
from heracles_jax import metrics


def _clip(method, push, cr, frames, pushes, name):
    return dict(method=method, push=push, set="full", cr=cr, frames=frames, pushes=pushes, clip=name,
                joint_err=1.0, height_err=0.1, ori_err=0.2, linvel_err=0.3)


def _write(path, clips):
    path.write_text(json.dumps({"meta": {}, "clips": clips + [dict(clips[0], set="fall_recovery")]}))
    return path


def test_pools_files_frame_weighted(tmp_path):
    a = _write(tmp_path / "a.json", [_clip("iFSQ", 1.0, 1.0, 100, 5, "x"), _clip("iFSQ", 1.0, 0.5, 300, 7, "y"),
                                     _clip("iFSQ", 0.0, 0.9, 400, 0, "x")])
    b = _write(tmp_path / "b.json", [_clip("iFSQ", 1.0, 0.0, 100, 2, "x"), _clip("iFSQ", 1.0, 0.5, 300, 9, "y"),
                                     _clip("iFSQ", 0.0, 0.9, 400, 0, "x")])
    clips = push_curve.load_clips(a, "full") + push_curve.load_clips(b, "full")
    rows = {(r["method"], r["push"]): r for r in push_curve.curve(clips)}
    pushed = rows[("iFSQ", 1.0)]
    assert pushed["cr"] == pytest.approx(metrics.aggregate([c for c in clips if c["push"] == 1.0])["cr"])
    assert pushed["cr"] == pytest.approx((100 * 1.0 + 300 * 0.5 + 100 * 0.0 + 300 * 0.5) / 800)
    assert (pushed["rollouts"], pushed["pushes"], pushed["files"]) == (4, 23, 2)
    assert (pushed["cr_min"], pushed["cr_max"]) == (pytest.approx(0.375), pytest.approx(0.625))
    assert rows[("iFSQ", 0.0)]["cr"] == pytest.approx(0.9)  # the unpushed column, the same in both files
    text = push_curve.table(list(rows.values()))
    assert "50.0 (37.5–62.5)" in text and "| iFSQ | 0 | 23 |" in text
    push_curve.main([str(a), str(b), "--out", str(tmp_path / "out")])
    saved = json.loads((tmp_path / "out" / "push_curve.json").read_text())
    assert np.isclose(saved["rows"][0]["cr"], rows[("iFSQ", 1.0)]["cr"])
    assert (tmp_path / "out" / "push_curve.png").stat().st_size > 1000


def test_bad_input(tmp_path):
    (tmp_path / "x.json").write_text(json.dumps({"meta": {}}))
    with pytest.raises(SystemExit, match="error:.*x.json.*no 'clips'"):
        push_curve.cli.run(push_curve.main, [str(tmp_path / "x.json")])
    a = _write(tmp_path / "a.json", [_clip("iFSQ", 1.0, 1.0, 100, 5, "x")])
    with pytest.raises(SystemExit, match="no rollouts of the 'discretized' set"):
        push_curve.cli.run(push_curve.main, [str(a), "--set", "discretized"])
    with pytest.raises(SystemExit, match="error:.*missing.json"):
        push_curve.cli.run(push_curve.main, [str(tmp_path / "missing.json")])
    (tmp_path / "bad.json.gz").write_bytes(b"junk")  # a --save-clips pool that is not gzip
    with pytest.raises(SystemExit, match="error:.*bad.json.gz: cannot read it"):
        push_curve.cli.run(push_curve.main, [str(tmp_path / "bad.json.gz")])


def test_paired_delta_resamples_whole_windows(tmp_path):
    """Δ CR against the baseline over the windows both ran, every rollout of a window (both files) kept
    together: with windows x (2 × 100 frames) and y (2 × 300), where B completes half of y, each resample holds
    k copies of y, so Δ is 0, -0.375 or -0.5 (k = 0, 1, 2) and the 95 % interval spans exactly [-0.5, 0]."""
    a = [_clip("A", 1.0, 1.0, 100, 1, "x"), _clip("A", 1.0, 1.0, 300, 1, "y"), _clip("A", 1.0, 1.0, 50, 1, "z")]
    b = [_clip("B", 1.0, 1.0, 100, 1, "x"), _clip("B", 1.0, 0.5, 300, 1, "y")]
    clips = [dict(c, source=f) for f in ("f0", "f1") for c in a + b]  # two direction draws per window
    (row,) = push_curve.paired_delta(clips, "A", samples=4000, seed=1)
    assert (row["method"], row["baseline"], row["windows"]) == ("B", "A", 2)  # z: only A ran it
    assert row["delta"] == pytest.approx(-0.375)
    assert (row["lo"], row["hi"]) == (pytest.approx(-0.5), pytest.approx(0.0))
    same = push_curve.paired_delta([dict(c, method="C") for c in clips if c["method"] == "A"] + clips, "A", 500)
    c_row = next(r for r in same if r["method"] == "C")
    assert c_row["delta"] == c_row["lo"] == c_row["hi"] == 0.0
    (none,) = push_curve.paired_delta(clips, "A", samples=0)
    assert none["delta"] == pytest.approx(-0.375) and np.isnan(none["lo"])
    assert "| B | -37.5 [-50.0, +0.0] |" in push_curve.delta_table([row])


def test_main_writes_deltas_and_refuses_a_bad_baseline(tmp_path):
    f = _write(tmp_path / "a.json", [_clip("iFSQ", 1.0, 1.0, 100, 5, "x"), _clip("Heracles", 1.0, 0.5, 100, 5, "x")])
    push_curve.main([str(f), "--out", str(tmp_path / "out"), "--bootstrap", "100"])
    saved = json.loads((tmp_path / "out" / "push_curve.json").read_text())
    assert saved["baseline"] == "iFSQ" and saved["deltas"][0]["delta"] == pytest.approx(-0.5)
    assert "CR difference from iFSQ" in (tmp_path / "out" / "push_curve.md").read_text()
    with pytest.raises(SystemExit):
        push_curve.main([str(f), "--baseline", "nope", "--out", str(tmp_path / "o2")])
    with pytest.raises(SystemExit):
        push_curve.main([str(f), "--bootstrap", "-1", "--out", str(tmp_path / "o3")])


def test_saved_pool_reads_back_to_the_same_curve(tmp_path):
    """--save-clips keeps the pooled rollouts (with the files they came from) in a .json.gz that push_curve
    reads back to the same rows, per-file ranges and intervals; another suffix is refused."""
    a = _write(tmp_path / "a.json", [_clip("iFSQ", 1.0, 1.0, 100, 5, "x"), _clip("H", 1.0, 0.5, 100, 5, "x"),
                                     _clip("iFSQ", 1.0, 0.2, 300, 5, "y"), _clip("H", 1.0, 0.9, 300, 5, "y")])
    b = _write(tmp_path / "b.json", [_clip("iFSQ", 1.0, 0.0, 100, 2, "x"), _clip("H", 1.0, 1.0, 100, 2, "x")])
    pool = tmp_path / "pool.json.gz"
    push_curve.main([str(a), str(b), "--out", str(tmp_path / "o1"), "--bootstrap", "300", "--save-clips", str(pool)])
    push_curve.main([str(pool), "--out", str(tmp_path / "o2"), "--bootstrap", "300"])
    one, two = (json.loads((tmp_path / o / "push_curve.json").read_text()) for o in ("o1", "o2"))
    assert one["rows"] == two["rows"] and one["deltas"] == two["deltas"] and two["rows"][0]["files"] == 2
    assert "pooled over 2 file(s)" in (tmp_path / "o2" / "push_curve.md").read_text()
    with pytest.raises(SystemExit):
        push_curve.main([str(a), "--save-clips", str(tmp_path / "pool.json"), "--out", str(tmp_path / "o3")])
