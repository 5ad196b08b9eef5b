"""eval.plan_tracking's measures against hand-computed numpy values (no rollout: the distances are pure)."""

import numpy as np

from eval import plan_tracking as pt
from eval.observe import WIN
from eval.sets import ClipRef

J = WIN.slices()["joint_pos"][0]


def test_step_distances_and_offsets():
    rng = np.random.default_rng(0)
    n, W = 6, 10
    q = rng.normal(size=(n, 29))
    lib = rng.normal(size=(n, 29))
    windows = np.zeros((n, W, WIN.size))
    windows[:, 1, J] = rng.normal(size=(n, 29))  # the frame shown for t + 1
    d = pt.step_distances(q, windows, lib)
    for t in range(n - 1):
        assert np.isclose(d["to_shown"][t], np.linalg.norm(q[t + 1] - windows[t, 1, J]))
        assert np.isclose(d["to_library"][t], np.linalg.norm(q[t + 1] - lib[t + 1]))
        assert np.isclose(d["shown_step"][t], np.linalg.norm(windows[t, 1, J] - q[t]))
    # a tracker that follows the library exactly: zero distance to what it was shown
    windows[:, 1, J] = np.roll(q, -1, axis=0)
    assert np.allclose(pt.step_distances(q, windows, q)["to_shown"], 0.0)


def test_largest_offsets_and_clip_choice():
    off = np.zeros((4, 29))
    off[:, 3] = -0.4  # a steady bias on joint 3
    off[:, 7] = np.array([0.5, -0.5, 0.5, -0.5])  # noisy, no bias
    names = [f"j{i}" for i in range(29)]
    top = pt.largest_offsets(off, names, k=2)
    assert top[0][0] == "j3" and np.isclose(top[0][1], -0.4)
    assert np.isclose(top[0][2], 0.4)
    f = np.zeros((3, 4))
    clips = [ClipRef(f"{c}@{i}", c, f, f) for c in ("walk", "run") for i in range(3)]
    assert [c.name for c in pt.pick_clips(clips, ["run", "walk"], 2)] == ["run@0", "run@1", "walk@0", "walk@1"]
