"""Evaluation views: windows, the discretized variant, fall-and-recovery detection."""

import dataclasses

import numpy as np
import pytest

from heracles_jax import robot
from heracles_jax.motion import library as L
from heracles_jax.motion import synthetic_clips, views
from heracles_jax.motion.process import FRAME_FIELDS


@pytest.fixture(scope="module")
def model():
    return robot.load_mj_model()


@pytest.fixture(scope="module")
def lib_meta(model):
    """The synthetic clips, the first one stretched to 52 s (repeated) to need several 20-s windows."""
    clips = synthetic_clips(mj_model=model)
    long = dataclasses.replace(
        clips[1], name="long", qpos=np.concatenate([clips[1].qpos] * 5 + [clips[1].qpos[:100]])
    )
    return L.library_from_clips([long] + clips, bin_frames=50, fk="host", mj_model=model)


def test_eval_windows_cover_clips_in_pieces_of_at_most_20s(lib_meta):
    lib, meta = lib_meta
    assert int(lib.clip_length[0]) == 2600
    w, wm = views.eval_windows(lib, meta, max_seconds=20.0)
    lengths = np.asarray(w.clip_length)
    assert lengths.max() <= 1000 and wm.clip_names[:3] == ("long@0", "long@1", "long@2")
    np.testing.assert_array_equal(lengths[:3], [867, 866, 867])
    assert wm.clip_names[3:] == meta.clip_names[1:]  # short clips stay whole, names unchanged
    assert w.num_frames == lib.num_frames
    for k in FRAME_FIELDS:  # the same frames, in order, fields untouched
        np.testing.assert_array_equal(getattr(w, k), getattr(lib, k))
    assert wm.clip_categories[0] == meta.clip_categories[0] and w.num_bins >= w.num_clips


def test_discretize_holds_poses_and_zeroes_velocities(lib_meta):
    lib, meta = lib_meta
    d, dm = views.discretize(lib, meta, hold_seconds=0.5)
    assert dm.clip_names == meta.clip_names and d.num_frames == lib.num_frames
    starts, lengths = np.asarray(lib.clip_start), np.asarray(lib.clip_length)
    for c in (0, 3, 6):
        s, n = starts[c], lengths[c]
        src = s + (np.arange(n) // 25) * 25
        for k in ("qpos", "root_pos", "root_quat", "joint_pos", "body_pos", "body_quat"):
            np.testing.assert_array_equal(
                np.asarray(getattr(d, k))[s : s + n], np.asarray(getattr(lib, k))[src]
            )
        q = np.asarray(d.qpos)[s : s + n]
        jumps = np.flatnonzero(np.abs(np.diff(q, axis=0)).max(axis=1) > 0) + 1
        assert set(jumps) <= set(range(25, n, 25))  # constant inside each hold, changes only at hold edges
    for k in views.VELOCITY_FIELDS:
        assert not np.any(np.asarray(getattr(d, k))), k


def test_detect_fall_recovery_hysteresis():
    up, down = np.full(20, 0.75), np.full(10, 0.1)
    ramp_down, ramp_up = np.linspace(0.75, 0.1, 10), np.linspace(0.1, 0.75, 10)
    z = np.concatenate([up, ramp_down, down, ramp_up, up])
    (seg,) = views.detect_fall_recovery(z)
    assert seg == (
        int(np.flatnonzero(z > 0.65)[np.flatnonzero(z > 0.65) < 30].max()),
        int(np.argmax(z < 0.3)),
        40 + int(np.argmax(ramp_up > 0.65)),
    )
    assert views.detect_fall_recovery(np.concatenate([up, np.full(10, 0.4), up])) == []  # no ground phase
    assert views.detect_fall_recovery(np.concatenate([up, ramp_down, down])) == []  # never gets up
    assert views.detect_fall_recovery(np.concatenate([np.full(5, 0.5), up])) == []  # 0.5 is not < 0.3
    (s2,) = views.detect_fall_recovery(np.concatenate([down, ramp_up, up]))
    assert s2[0] == 0 and s2[1] == 0  # starts on the ground
    # oscillating around the low threshold counts once; two separate falls count twice
    wobble = np.concatenate([up, down, [0.35, 0.25, 0.4], down, ramp_up, up, ramp_down, down, ramp_up])
    assert len(views.detect_fall_recovery(wobble)) == 2


def test_fall_recovery_on_the_synthetic_corpus(lib_meta):
    lib, meta = lib_meta
    segs = views.fall_recovery_segments(lib, meta)
    assert [meta.clip_names[s.clip] for s in segs] == ["lie_down_get_up"]
    f, fm = views.fall_recovery_view(lib, meta, pad_seconds=1.0)
    assert fm.clip_names == ("lie_down_get_up@fall0",)
    z = np.asarray(f.root_pos[:, 2])
    assert z.min() < 0.3 and z[0] > 0.65 and z[-1] > 0.65 and f.num_frames <= 1000
    short, _ = views.fall_recovery_view(lib, meta, max_seconds=4.0)
    assert short.num_frames == 200 and np.asarray(short.root_pos[-1, 2]) > 0.65  # keeps the get-up end


def test_reorder_clips_keeps_each_clips_frames_bins_and_category(lib_meta):
    # a corpus rebuilt from the same files in another order: a learner's bin sampler indexes bins by clip
    # order, so --continue puts the clips back in the learner's order, each clip's frames untouched
    lib, meta = lib_meta
    order = list(reversed(meta.clip_names))
    r, rm = views.reorder_clips(lib, meta, order)
    assert list(rm.clip_names) == order and r.num_frames == lib.num_frames and r.num_bins == lib.num_bins
    bins = lambda m, lb, c: int(np.sum(np.asarray(lb.bin_clip) == c))  # noqa: E731
    for new_c, name in enumerate(order):
        c = meta.clip_id(name)
        s, n = int(lib.clip_start[c]), int(lib.clip_length[c])
        s2 = int(r.clip_start[new_c])
        assert int(r.clip_length[new_c]) == n and bins(meta, r, new_c) == bins(meta, lib, c)
        assert rm.category_names[int(r.clip_category[new_c])] == meta.clip_categories[c]
        for k in ("qpos", "body_pos", "root_linvel_w"):
            np.testing.assert_array_equal(np.asarray(getattr(r, k))[s2:s2 + n], np.asarray(getattr(lib, k))[s:s + n])
    assert views.reorder_clips(lib, meta, meta.clip_names)[0] is lib  # already in order: the same library
    with pytest.raises(ValueError, match=r"corpus.npz: other clips than expected.*missing \['nope'\]"):
        views.reorder_clips(lib, meta, order[:-1] + ["nope"], where="corpus.npz")
    # a grown corpus (--grow-corpus): the learner's clips first, in its order, then the added ones in the
    # library's order, so the old bins stay the first bins; a missing clip is still refused
    learned = [meta.clip_names[2], meta.clip_names[0]]
    g, gm = views.reorder_clips(lib, meta, learned, allow_extra=True)
    assert list(gm.clip_names) == learned + [n for n in meta.clip_names if n not in learned]
    assert g.num_bins == lib.num_bins and int(np.sum(np.asarray(g.bin_clip) < 2)) == sum(
        int(np.sum(np.asarray(lib.bin_clip) == meta.clip_id(n))) for n in learned)
    with pytest.raises(ValueError, match="extra"):
        views.reorder_clips(lib, meta, learned)
    with pytest.raises(ValueError, match="missing"):
        views.reorder_clips(lib, meta, learned + ["nope"], allow_extra=True)
