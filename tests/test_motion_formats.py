"""Motion readers (fixtures written in the real layouts) and validation errors (heracles_jax.motion)."""

import io
import json
import pickle
import sys
import types

import numpy as np
import pytest

from heracles_jax import robot
from heracles_jax import rotations as rot
from heracles_jax.motion import formats
from heracles_jax.motion.build import BuildConfig, load_clips
from heracles_jax.motion.formats import read_motion
from heracles_jax.motion.pickles import JOINT_NAMES_23DOF
from heracles_jax.motion.raw import category_from_name
from heracles_jax.motion.validate import JointLimits, MotionFormatError, validate_motion

T = 12


def _motion(t: int = T, seed: int = 0):
    """Root position (t, 3), unit quaternions wxyz (t, 4), joints (t, 29) within the model's limits."""
    rng = np.random.default_rng(seed)
    pos = rng.normal(size=(t, 3)) * 0.1 + [0, 0, 0.75]
    q = rng.normal(size=(t, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    lim = JointLimits.from_model()
    joints = lim.lower + (lim.upper - lim.lower) * rng.uniform(0.1, 0.9, size=(t, robot.NUM_JOINTS))
    return pos, q, joints


def _write_csv(path, pos, quat_wxyz, joints, fmt="%.9f"):
    a = np.concatenate([pos, rot.wxyz_to_xyzw(quat_wxyz), joints], axis=1)
    np.savetxt(path, a, delimiter=",", fmt=fmt)
    return path


@pytest.fixture(scope="module")
def limits():
    return JointLimits.from_model()


# ---------------------------------------------------------------------------------------------------------
# readers


def test_csv_reader_converts_xyzw_and_defaults_to_30fps(tmp_path):
    pos, q, j = _motion()
    p = _write_csv(tmp_path / "walk1_subject9.csv", pos, q, j)
    (m,) = read_motion(p)
    assert m.fps == 30.0 and m.name == "walk1_subject9" and m.fmt == "csv"
    np.testing.assert_allclose(m.root_pos, pos, atol=1e-8)
    np.testing.assert_allclose(m.root_quat, q, atol=1e-8)  # wxyz inside
    np.testing.assert_allclose(m.joint_pos, j, atol=1e-8)
    assert read_motion(p, source_fps=60.0)[0].fps == 60.0


def test_npz_hdmi_layout_reorders_joints_by_name_and_ignores_object_bodies(tmp_path):
    pos, q, j = _motion()
    rng = np.random.default_rng(1)
    perm = rng.permutation(robot.NUM_JOINTS)
    names = [robot.JOINT_NAMES[i] for i in perm]
    bodies = ["pelvis", "left_hip_pitch_link", "torso_link", "bread_box", "support0"]
    bp = rng.normal(size=(T, len(bodies), 3))
    bq = rng.normal(size=(T, len(bodies), 4))
    bp[:, 0], bq[:, 0] = pos, q
    d = tmp_path / "carry_box-0829"
    d.mkdir()
    np.savez(
        d / "motion.npz",
        body_pos_w=bp,
        body_quat_w=bq,
        joint_pos=j[:, perm],
        joint_vel=np.zeros((T, 29)),
        body_lin_vel_w=np.zeros_like(bp),
        body_ang_vel_w=np.zeros_like(bp),
        object_contact=np.zeros((T, 1), bool),
    )
    (d / "meta.json").write_text(json.dumps({"body_names": bodies, "joint_names": names, "fps": 50.0}))
    (m,) = read_motion(d / "motion.npz")
    assert m.name == "carry_box-0829" and m.fps == 50.0
    np.testing.assert_allclose(m.joint_pos, j)
    np.testing.assert_allclose(m.root_pos, pos)
    np.testing.assert_allclose(m.root_quat, q)


def test_npz_qpos_layout_with_names_and_fps_in_file(tmp_path):
    pos, q, j = _motion()
    perm = np.random.default_rng(2).permutation(29)
    qpos = np.concatenate([pos, q, j[:, perm]], axis=1)
    p = tmp_path / "holosoma_sub3_largebox_003.npz"
    np.savez(
        p,
        fps=np.array([30]),
        joint_pos=qpos,
        joint_vel=np.zeros((T, 35)),
        joint_names=np.array([robot.JOINT_NAMES[i] for i in perm]),
        body_names=np.array(["world", "pelvis"]),
    )
    (m,) = read_motion(p)
    assert m.fps == 30.0 and m.name == "holosoma_sub3_largebox_003"
    np.testing.assert_allclose(m.joint_pos, j)
    np.testing.assert_allclose(m.root_quat, q)
    # plain 36-column qpos without names: spec order
    p2 = tmp_path / "plain.npz"
    np.savez(p2, qpos=np.concatenate([pos, q, j], axis=1), fps=50)
    np.testing.assert_allclose(read_motion(p2)[0].joint_pos, j)


def test_pkl_23dof_plain_layout_maps_onto_29_joints(tmp_path):
    pos, q, j = _motion()
    dof23 = j[:, [robot.JOINT_NAMES.index(n) for n in JOINT_NAMES_23DOF]]
    d = dict(
        fps=33.25,
        root_pos=pos.astype(np.float32),
        root_rot=rot.wxyz_to_xyzw(q).astype(np.float32),
        dof_pos=dof23.astype(np.float32),
        local_body_pos=np.zeros((T, 3, 3), np.float32),
        link_body_list=["pelvis", "a", "b"],
    )
    p = tmp_path / "dance_waltz.pkl"
    p.write_bytes(pickle.dumps(d))
    (m,) = read_motion(p)
    assert m.fps == 33.25 and m.fmt == "pkl"
    wrist = [i for i, n in enumerate(robot.JOINT_NAMES) if "wrist" in n]
    assert len(wrist) == 6 and np.all(m.joint_pos[:, wrist] == 0)
    keep = [i for i in range(29) if i not in wrist]
    np.testing.assert_allclose(m.joint_pos[:, keep], j[:, keep], atol=1e-6)
    np.testing.assert_allclose(m.root_quat, q, atol=1e-6)


class NumpyArrayWrapper:
    """Stand-in with joblib's qualified name, so the test can write joblib's on-disk layout."""

    def __init__(self, a: np.ndarray):
        self.subclass, self.shape, self.order, self.dtype = np.ndarray, a.shape, "C", a.dtype
        self.allow_mmap, self.numpy_array_alignment_bytes = True, 16


def _joblib_dumps(obj, monkeypatch) -> bytes:
    """Write `obj` the way joblib.dump does: each array as a NumpyArrayWrapper record, its raw bytes after it
    (after a padding byte and padding to 16-byte alignment), frames committed before the raw data."""
    fake = types.ModuleType("joblib.numpy_pickle")
    NumpyArrayWrapper.__module__ = "joblib.numpy_pickle"
    fake.NumpyArrayWrapper = NumpyArrayWrapper
    monkeypatch.setitem(sys.modules, "joblib", types.ModuleType("joblib"))
    monkeypatch.setitem(sys.modules, "joblib.numpy_pickle", fake)
    buf = io.BytesIO()

    class P(pickle._Pickler):
        def save(self, o, save_persistent_id=True):
            if isinstance(o, np.ndarray) and o.dtype != object:
                super().save(NumpyArrayWrapper(o))
                self.framer.commit_frame(force=True)
                pad = 16 - (buf.tell() + 1) % 16
                buf.write(bytes([pad]) + b"\xff" * pad)
                buf.write(np.ascontiguousarray(o).tobytes())
                return
            super().save(o, save_persistent_id)

    P(buf, protocol=4).dump(obj)
    return buf.getvalue()


def test_pkl_joblib_layout_dict_of_clips(tmp_path, monkeypatch):
    pos, q, j = _motion()
    dof23 = j[:, [robot.JOINT_NAMES.index(n) for n in JOINT_NAMES_23DOF]].astype(np.float32)
    entry = dict(
        root_trans_offset=pos.astype(np.float32),
        pose_aa=np.zeros((T, 27, 3), np.float32),
        dof=dof23,
        root_rot=rot.wxyz_to_xyzw(q).astype(np.float32),
        fps=30,
        contact_mask=np.zeros((T, 2)),
    )
    p = tmp_path / "Side_kick.pkl"
    p.write_bytes(_joblib_dumps({"/home/x/side_kick_inter0.5": entry}, monkeypatch))
    assert b"joblib.numpy_pickle" in p.read_bytes()
    (m,) = read_motion(p)
    assert m.name == "Side_kick" and m.fps == 30.0
    np.testing.assert_allclose(m.root_pos, pos, atol=1e-6)
    np.testing.assert_allclose(m.root_quat, q, atol=1e-6)
    two = tmp_path / "two.pkl"
    two.write_bytes(_joblib_dumps({"a/clip1": entry, "b/clip2": entry}, monkeypatch))
    assert [c.name for c in read_motion(two)] == ["two/clip1", "two/clip2"]


def test_pickle_reader_refuses_arbitrary_classes(tmp_path):
    p = tmp_path / "evil.pkl"
    p.write_bytes(pickle.dumps({"root_pos": np.zeros((3, 3)), "x": types.SimpleNamespace(a=1)}))
    with pytest.raises(MotionFormatError, match="not a readable motion pickle.*refusing to load"):
        read_motion(p)


def test_categories_from_names():
    cases = {
        "walk1_subject1": "walk",
        "fallAndGetUp2_subject3": "fallAndGetUp",
        "fightAndSports1_subject4": "fightAndSports",
        "fight1_subject2": "fight",
        "jumps1_subject1": "jumps",
        "sprint1_subject2": "sprint",
        "run2_subject1": "run",
        "dance2_subject4": "dance",
        "flip_360_011__A416": "flip",
        "jog_backward_loop_002__A022": "jog",
        "idle_turn_270_001__A048": "turn",
        "arc_walk_left_loop": "walk",
        "Charleston_dance": "dance",
        "Side_kick": "kick",
        "lift_box_over_shoulder": "carry",
        "zzz_unknown": "other",
    }
    assert {k: category_from_name(k) for k in cases} == cases


# ---------------------------------------------------------------------------------------------------------
# validation: each bad input has its message, starting with the file path


def _bad_csv(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text)
    return p


def _raises(path, match, limits, **kw):
    with pytest.raises(MotionFormatError, match=match) as e:
        for raw in read_motion(path, **kw):
            validate_motion(raw, limits)
    assert str(e.value).startswith(str(path)) and e.value.path == str(path)
    return e.value


def test_csv_column_count_errors(tmp_path, limits):
    pos, q, j = _motion()
    p = _write_csv(tmp_path / "a.csv", pos, q, j[:, :-1])
    _raises(p, "35 columns, expected 36", limits)
    lines = (tmp_path / "a.csv").read_text().splitlines()
    good = _write_csv(tmp_path / "b.csv", pos, q, j).read_text().splitlines()
    ragged = _bad_csv(tmp_path, "c.csv", "\n".join([good[0], lines[1]] + good[2:]))
    _raises(ragged, "line 2 has 35 columns, expected 36", limits)


def test_csv_non_numeric_cell(tmp_path, limits):
    pos, q, j = _motion()
    lines = _write_csv(tmp_path / "x.csv", pos, q, j).read_text().splitlines()
    cells = lines[2].split(",")
    cells[4] = "abc"
    lines[2] = ",".join(cells)
    p = _bad_csv(tmp_path, "x.csv", "\n".join(lines))
    _raises(p, "non-numeric cell 'abc' at line 3, column 5", limits)
    header = _bad_csv(tmp_path, "h.csv", ",".join(["c"] * 36) + "\n" + "\n".join(lines[:2]))
    _raises(header, "non-numeric cell 'c' at line 1, column 1", limits)


@pytest.mark.parametrize("value, word", [("nan", "nan"), ("inf", "inf"), ("-inf", "inf")])
def test_non_finite_values(tmp_path, limits, value, word):
    pos, q, j = _motion()
    j[5, 3] = float(value)
    p = _write_csv(tmp_path / "n.csv", pos, q, j)
    _raises(p, rf"1 non-finite values \({word}\); first at frame 5, column 'left_knee_joint'", limits)


def test_empty_and_single_frame(tmp_path, limits):
    _raises(_bad_csv(tmp_path, "e.csv", ""), "empty file", limits)
    _raises(_bad_csv(tmp_path, "w.csv", "\n  \n"), "empty file", limits)
    pos, q, j = _motion(1)
    _raises(_write_csv(tmp_path / "one.csv", pos, q, j), "only 1 frame; at least 2", limits)


def test_quaternion_norm_error_and_silent_normalization(tmp_path, limits):
    pos, q, j = _motion()
    bad = q.copy()
    bad[4] *= 1.05
    _raises(_write_csv(tmp_path / "q.csv", pos, bad, j), r"root quaternion norm 1.05 at frame 4", limits)
    ok = q * 1.005
    (raw,) = read_motion(_write_csv(tmp_path / "ok.csv", pos, ok, j))
    clean, warns = validate_motion(raw, limits)
    assert warns == []
    np.testing.assert_allclose(np.linalg.norm(clean.root_quat, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(clean.root_quat, q, atol=1e-8)


def test_unknown_and_missing_joint_names(tmp_path, limits):
    pos, q, j = _motion()
    names = list(robot.JOINT_NAMES)
    names[3] = "left_knee_pitch_joint"
    p = tmp_path / "u.npz"
    np.savez(p, qpos=np.concatenate([pos, q, j], axis=1), joint_names=np.array(names), fps=30)
    e = _raises(p, "unknown joint names", limits)
    assert "left_knee_pitch_joint" in e.problem and "missing joints ['left_knee_joint']" in e.problem
    p2 = tmp_path / "m.npz"
    names = np.array(robot.JOINT_NAMES[:28])
    np.savez(p2, qpos=np.concatenate([pos, q, j[:, :28]], axis=1), joint_names=names, fps=30)
    _raises(p2, r"missing joints \['right_wrist_yaw_joint'\]", limits)


def test_missing_fps(tmp_path, limits):
    pos, q, j = _motion()
    p = tmp_path / "nofps.npz"
    np.savez(p, qpos=np.concatenate([pos, q, j], axis=1))
    _raises(p, "no frame rate", limits)
    assert read_motion(p, source_fps=25.0)[0].fps == 25.0  # a given source fps fills the gap
    pk = tmp_path / "nofps.pkl"
    pk.write_bytes(pickle.dumps(dict(root_pos=pos, root_rot=rot.wxyz_to_xyzw(q), dof=j)))
    _raises(pk, "no frame rate", limits)


def test_unsupported_extension_and_missing_file(tmp_path, limits):
    p = tmp_path / "clip.bvh"
    p.write_text("HIERARCHY")
    _raises(p, "unsupported file type '.bvh'", limits)
    with pytest.raises(MotionFormatError, match="no such file"):
        read_motion(tmp_path / "nope.csv")


def test_joint_limits_counted_and_clipped(tmp_path, limits):
    pos, q, j = _motion()
    k = robot.JOINT_NAMES.index("left_elbow_joint")
    j[2, k] = limits.upper[k] + 0.3
    j[7, k] = limits.lower[k] - 0.1
    j[3, 0] = limits.upper[0] + 0.05
    (raw,) = read_motion(_write_csv(tmp_path / "lim.csv", pos, q, j))
    clean, warns = validate_motion(raw, limits)
    assert len(warns) == 1 and warns[0].startswith(str(tmp_path / "lim.csv"))
    assert "3 joint values beyond the model's limits" in warns[0] and "left_elbow: 2" in warns[0]
    assert "largest excess 0.300 rad at frame 2, left_elbow_joint" in warns[0]
    assert clean.joint_pos[2, k] == limits.upper[k] and clean.joint_pos[7, k] == limits.lower[k]
    assert np.all(clean.joint_pos >= limits.lower) and np.all(clean.joint_pos <= limits.upper)


def test_batch_stops_at_first_bad_file_unless_skip_bad(tmp_path):
    pos, q, j = _motion()
    src = tmp_path / "src"
    src.mkdir()
    _write_csv(src / "a_good.csv", pos, q, j)
    _bad_csv(src, "b_bad.csv", "1,2,3\n")
    _write_csv(src / "c_good.csv", pos, q, j)
    (src / "notes.md").write_text("ignored")
    with pytest.raises(MotionFormatError, match="b_bad.csv: 3 columns, expected 36"):
        load_clips([src])
    clips, report = load_clips([src], BuildConfig(skip_bad=True))
    assert [c.name for c in clips] == ["a_good", "c_good"]
    assert report.skipped == [
        (str(src / "b_bad.csv"), "3 columns, expected 36 (root xyz, quaternion xyzw, 29 joints)")
    ]
    assert "skipped " + str(src / "b_bad.csv") in report.summary()


def test_discover_recurses_sorted_and_skips_other_files(tmp_path):
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "z.csv").write_text("")
    (tmp_path / "a.pkl").write_bytes(b"")
    (tmp_path / "meta.json").write_text("{}")
    found = formats.discover([tmp_path, tmp_path / "a.pkl"])
    assert found == [tmp_path / "a.pkl", tmp_path / "b" / "z.csv"]
    with pytest.raises(MotionFormatError, match="no such file or folder"):
        formats.discover([tmp_path / "missing"])
