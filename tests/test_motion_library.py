"""The on-device motion library: bins, jit-friendly lookups, sampling, the cache file and the CLI."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from heracles_jax import robot
from heracles_jax import rotations as rot
from heracles_jax.motion import (
    BuildConfig,
    MotionFormatError,
    build_library,
    frame_index,
    frames_remaining,
    future_window_indices,
    get_frame,
    load_library,
    load_motions,
    read_motion,
    sample_start,
    save_library,
    synthetic_clips,
)
from heracles_jax.motion import library as L
from heracles_jax.motion.__main__ import main as cli
from heracles_jax.motion.process import FRAME_FIELDS

# the library's integer index arrays (everything that is not a per-frame field)
INDEX_FIELDS = ("frame_clip", "clip_start", "clip_length", "clip_category", "bin_start", "bin_length", "bin_clip")


@pytest.fixture(scope="module")
def model():
    return robot.load_mj_model()


@pytest.fixture(scope="module")
def small(model):
    """Three synthetic clips cut to lengths 120, 37, 76 (bins of 50 frames)."""
    clips = synthetic_clips(mj_model=model)
    cut = [dataclasses.replace(clips[i], qpos=clips[i].qpos[:n]) for i, n in ((2, 120), (3, 37), (5, 76))]
    return L.library_from_clips(cut, bin_frames=50, fk="host", mj_model=model)


def test_field_names_shapes_dtypes(small):
    lib, meta = small
    n = 120 + 37 + 76
    shapes = dict(
        qpos=(n, 36),
        qvel=(n, 35),
        joint_pos=(n, 29),
        joint_vel=(n, 29),
        root_pos=(n, 3),
        root_quat=(n, 4),
        root_linvel_w=(n, 3),
        root_angvel_w=(n, 3),
        root_linvel_b=(n, 3),
        root_angvel_b=(n, 3),
        body_pos=(n, 14, 3),
        body_quat=(n, 14, 4),
        body_linvel=(n, 14, 3),
        body_angvel=(n, 14, 3),
        frame_clip=(n,),
        clip_start=(3,),
        clip_length=(3,),
        clip_category=(3,),
    )
    for k, s in shapes.items():
        a = getattr(lib, k)
        assert isinstance(a, jax.Array) and a.shape == s, k
        assert a.dtype == (jnp.int32 if k.startswith(("frame_", "clip_", "bin_")) else jnp.float32), k
    assert set(FRAME_FIELDS) | set(INDEX_FIELDS) == {f.name for f in dataclasses.fields(lib)}
    np.testing.assert_array_equal(lib.clip_start, [0, 120, 157])
    np.testing.assert_array_equal(
        np.asarray(lib.frame_clip)[[0, 119, 120, 156, 157, n - 1]], [0, 0, 1, 1, 2, 2]
    )
    assert meta.clip_names == ("squat", "arm_motions", "lie_down_get_up") and meta.fps == 50.0
    assert [meta.category_names[c] for c in np.asarray(lib.clip_category)] == list(meta.clip_categories)
    # the pytree is all arrays (jit/vmap with in_axes=None); the metadata is not in it
    assert all(isinstance(x, jax.Array) for x in jax.tree_util.tree_leaves(lib))
    np.testing.assert_array_equal(lib.qpos[:, 7:], lib.joint_pos)
    np.testing.assert_array_equal(lib.body_pos[:, 0], lib.root_pos)  # tracked body 0 is the pelvis = root


def test_bins_never_straddle_clips():
    start, length, clip = L.make_bins([120, 50, 20, 76, 101], 50)
    # 120 = 50 + 70 (a 20-frame remainder merged); 20 < half a bin: one short bin; 76 = 50 + 26; 101 = 50 + 51
    np.testing.assert_array_equal(length, [50, 70, 50, 20, 50, 26, 50, 51])
    np.testing.assert_array_equal(clip, [0, 0, 1, 2, 3, 3, 4, 4])
    np.testing.assert_array_equal(start, np.concatenate([[0], np.cumsum(length)[:-1]]))
    clip_start = np.array([0, 120, 170, 190, 266])
    clip_end = clip_start + [120, 50, 20, 76, 101]
    assert np.all(start >= clip_start[clip]) and np.all(start + length <= clip_end[clip])


def test_library_bins(small):
    lib, _ = small
    assert lib.num_bins == 5  # 120 -> 50 + 70, 37 -> 37, 76 -> 50 + 26
    np.testing.assert_array_equal(lib.bin_length, [50, 70, 37, 50, 26])
    np.testing.assert_array_equal(lib.bin_start, [0, 50, 120, 157, 207])
    np.testing.assert_array_equal(lib.bin_clip, [0, 0, 1, 2, 2])


def test_lookups_clamp_at_clip_ends(small):
    lib, _ = small
    f = jax.jit(frame_index)
    assert int(f(lib, 1, 0)) == 120 and int(f(lib, 1, 36)) == 156 and int(f(lib, 1, 99)) == 156
    assert int(f(lib, 2, -5)) == 157
    w = jax.jit(future_window_indices, static_argnums=(2,))(lib, jnp.array([0, 115, 150, 232]), 10)
    assert w.shape == (4, 10)
    np.testing.assert_array_equal(w[0], np.arange(10))
    np.testing.assert_array_equal(w[1], [115, 116, 117, 118, 119, 119, 119, 119, 119, 119])  # not into clip 1
    np.testing.assert_array_equal(w[2], [150, 151, 152, 153, 154, 155, 156, 156, 156, 156])
    np.testing.assert_array_equal(w[3], [232] * 10)
    np.testing.assert_array_equal(
        future_window_indices(lib, jnp.array(100), 4, stride=5), [100, 105, 110, 115]
    )
    np.testing.assert_array_equal(frames_remaining(lib, jnp.array([0, 119, 120])), [119, 0, 36])


def test_get_frame_gathers_every_field(small):
    lib, _ = small
    idx = jnp.array([[3, 140], [200, 0]])
    fr = jax.jit(get_frame)(lib, idx)
    for k in FRAME_FIELDS:
        np.testing.assert_array_equal(getattr(fr, k), np.asarray(getattr(lib, k))[np.asarray(idx)])
    np.testing.assert_array_equal(fr.clip, [[0, 1], [2, 0]])
    one = get_frame(lib, 5)
    assert one.qpos.shape == (36,) and one.body_pos.shape == (14, 3)


def test_sample_start_respects_bin_probabilities(small):
    lib, _ = small
    probs = jnp.array([0.1, 0.0, 0.5, 0.1, 0.3])
    b, idx = jax.jit(sample_start, static_argnums=(3,))(lib, jax.random.PRNGKey(0), probs, (20000,))
    counts = np.bincount(np.asarray(b), minlength=5) / 20000
    np.testing.assert_allclose(counts, probs, atol=0.015)
    bs, bl = np.asarray(lib.bin_start)[np.asarray(b)], np.asarray(lib.bin_length)[np.asarray(b)]
    assert np.all((np.asarray(idx) >= bs) & (np.asarray(idx) < bs + bl))
    # uniform inside a bin: every frame of bin 2 (37 frames) appears, with similar frequency
    sel = np.asarray(idx)[np.asarray(b) == 2] - int(lib.bin_start[2])
    freq = np.bincount(sel, minlength=37)
    assert freq.min() > 0.6 * freq.mean() and freq.max() < 1.4 * freq.mean()
    # vmap over keys, one sample each
    keys = jax.random.split(jax.random.PRNGKey(1), 8)
    bb, ii = jax.vmap(lambda k: sample_start(lib, k, probs))(keys)
    assert bb.shape == (8,) and ii.shape == (8,)


def test_cache_roundtrip_reconstruction_error(small, tmp_path):
    lib, meta = small
    p = save_library(tmp_path / "lib.npz", lib, meta)
    lib2, meta2 = load_library(p)
    assert meta2 == meta
    for k in INDEX_FIELDS:
        np.testing.assert_array_equal(getattr(lib2, k), getattr(lib, k))
    tol = dict(
        qpos=6e-5,
        joint_pos=6e-5,
        root_pos=6e-6,
        root_quat=3e-5,
        body_pos=2e-4,
        body_quat=2e-4,
        qvel=1e-2,
        joint_vel=1e-2,
        root_linvel_w=1e-3,
        root_linvel_b=1e-3,
        root_angvel_w=1e-2,
        root_angvel_b=1e-2,
        body_linvel=1e-2,
        body_angvel=2e-2,
    )
    for k in FRAME_FIELDS:
        err = np.abs(np.asarray(getattr(lib2, k)) - np.asarray(getattr(lib, k))).max()
        assert err <= tol[k], (k, err)
    # a different bin length on load
    lib3, meta3 = load_library(p, bin_frames=25)
    assert meta3.bin_frames == 25 and lib3.num_bins == 5 + 1 + 3


def test_cache_is_a_motion_source(small, tmp_path, model):
    lib, meta = small
    p = save_library(tmp_path / "lib.npz", lib, meta)
    raws = read_motion(p)
    assert [r.name for r in raws] == list(meta.clip_names) and all(r.fps == 50.0 for r in raws)
    assert [r.category for r in raws] == list(meta.clip_categories)
    lib2, meta2, rep = build_library([p], BuildConfig(fk="host"), mj_model=model)
    assert meta2.clip_names == meta.clip_names and rep.clips == 3
    np.testing.assert_allclose(lib2.qpos, lib.qpos, atol=6e-5)
    lib3, meta3 = load_motions(p)
    assert lib3.num_frames == lib.num_frames


def test_corrupt_cache_is_reported(tmp_path, small):
    lib, meta = small
    p = save_library(tmp_path / "lib.npz", lib, meta)
    data = dict(np.load(p))
    data["joint_pos"] = data["joint_pos"][:100]
    bad = tmp_path / "bad.npz"
    np.savez(bad, **data)
    with pytest.raises(MotionFormatError, match="bad.npz: unreadable cache file"):
        load_library(bad)


def _csv(path, n, seed):
    rng = np.random.default_rng(seed)
    t = np.arange(n) / 30.0
    q = rot.quat_from_axis_angle(np.array([0.0, 0.0, 1.0]), 0.3 * t)
    j0 = np.asarray(robot.robot_spec(robot.load_mj_model()).default_joint_pos)
    j = j0 + 0.1 * np.sin(t[:, None] + rng.uniform(0, 6, 29))
    a = np.concatenate([np.stack([0.5 * t, 0 * t, 0.75 + 0 * t], 1), rot.wxyz_to_xyzw(q), j], axis=1)
    np.savetxt(path, a, delimiter=",", fmt="%.7f")


def test_cli_build_and_info(tmp_path, capsys):
    src = tmp_path / "src"
    src.mkdir()
    _csv(src / "walk1_subject1.csv", 90, 0)
    _csv(src / "jumps1_subject2.csv", 61, 1)
    out = tmp_path / "cache" / "lib.npz"
    assert cli(["build", str(src), "--out", str(out), "--bin-seconds", "0.5"]) == 0
    text = capsys.readouterr().out
    assert "read 2 files, 2 clips; skipped 0" in text and "walk" in text and "jumps" in text
    lib, meta = load_library(out)
    assert lib.num_clips == 2 and meta.bin_frames == 25
    np.testing.assert_array_equal(lib.clip_length, [101, 149])  # (61-1)/30 s and (90-1)/30 s at 50 Hz
    assert cli(["info", str(out)]) == 0
    info = capsys.readouterr().out
    assert "total                2       250       5.0     10" in info
    # a bad file: non-zero exit, message names it; --skip-bad lists it and succeeds
    (src / "zz_bad.csv").write_text("1,2\n")
    assert cli(["build", str(src), "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert "zz_bad.csv: 2 columns, expected 36" in err
    assert cli(["build", str(src), "--out", str(out), "--skip-bad"]) == 0
    assert f"skipped {src / 'zz_bad.csv'}: 2 columns" in capsys.readouterr().out
    assert cli(["info", str(tmp_path / "missing.npz")]) == 1
