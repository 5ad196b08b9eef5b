"""Real G1 motions in ../shared/motions: every file loads; conventions checked by FK against stored bodies."""

import json

import numpy as np
import pytest

from heracles_jax import robot
from heracles_jax.motion import formats, kinematics, pickles, process, views
from heracles_jax.motion.build import load_clips

pytestmark = pytest.mark.real_data


@pytest.fixture(scope="module")
def model():
    return robot.load_mj_model()


@pytest.fixture(scope="module")
def everything(shared_motions, model):
    return load_clips([shared_motions], mj_model=model)


def test_every_file_loads(everything, shared_motions):
    clips, report = everything
    files = formats.discover([shared_motions])
    assert report.skipped == [] and len(report.files) == len(files) == 77 and len(clips) == 77
    by_dir = {}
    for c in clips:
        d = c.source.split("/shared/motions/")[-1].split("/")[0]
        by_dir[d] = by_dir.get(d, 0) + 1
    assert by_dir == {"lafan1_g1": 33, "bones_seed_g1": 22, "npz_mujoco": 7, "pkl_23dof": 15}
    # the only warnings: pickles whose root rotation track was filtered (norms 0.95-0.997)
    assert all("pkl_23dof" in w and "renormalized" in w for w in report.warnings)
    for c in clips:
        assert c.qpos.shape[1] == 36 and np.all(np.isfinite(c.qpos))
        np.testing.assert_allclose(np.linalg.norm(c.qpos[:, 3:7], axis=1), 1.0, atol=1e-9)


def test_lafan_totals_and_categories(everything):
    clips, _ = everything
    lafan = [c for c in clips if "lafan1_g1" in c.source]
    seconds = sum((len(c.qpos) - 1) / 50.0 for c in lafan)
    assert abs(seconds - 7194) < 3
    cats = {c.category for c in lafan}
    assert cats == {"walk", "run", "sprint", "dance", "fight", "fightAndSports", "jumps", "fallAndGetUp"}
    assert {c.category for c in clips if "flip" in c.name} == {"flip"}


def test_lafan_fall_and_get_up_transitions(everything):
    clips, _ = everything
    for c in clips:
        if c.category == "fallAndGetUp":
            z = c.qpos[:, 2]
            assert 0.02 < z.min() < 0.14, c.name
            assert len(views.detect_fall_recovery(z)) >= 5, c.name


def test_npz_conventions_by_fk(shared_motions, model):
    """Root from the pelvis entry (wxyz) and joints reordered by name reproduce the stored body poses."""
    for path in sorted((shared_motions / "npz_mujoco").rglob("*.npz")):
        (raw,) = formats.read_motion(path)
        z = np.load(path)
        names = (
            list(z["body_names"])
            if "body_names" in z.files
            else json.loads((path.parent / "meta.json").read_text())["body_names"]
        )
        k = np.arange(0, raw.num_frames, 37)
        q = np.concatenate([raw.root_pos, raw.root_quat, raw.joint_pos], axis=1)[k]
        pos, quat = kinematics.host_forward_kinematics(model, q, dtype=np.float64)
        for i, b in enumerate(robot.TRACKED_BODIES):
            err = np.abs(pos[:, i] - z["body_pos_w"][k, names.index(b)]).max()
            leg = "hip" in b or "knee" in b or "ankle" in b or b == "pelvis"
            # holosoma's G1 has a ~1 cm different waist/torso offset; legs and the HDMI files match exactly
            assert err < (1e-6 if leg or "holosoma" not in path.name else 0.02), (path.name, b, err)


def test_23dof_order_by_fk(shared_motions, model):
    """dance.pkl stores body positions in the root frame: the 23-DoF mapping must reproduce them."""
    d = pickles.load_pickle(shared_motions / "pkl_23dof" / "dance.pkl")
    (raw,) = formats.read_motion(shared_motions / "pkl_23dof" / "dance.pkl")
    k = np.arange(0, raw.num_frames, 23)
    q = np.concatenate([raw.root_pos, raw.root_quat, raw.joint_pos], axis=1)[k]
    names = [robot.TRACKED_BODIES[i] for i in range(14)]
    pos, _ = kinematics.host_forward_kinematics(model, q, dtype=np.float64)
    local = np.stack(
        [process.rotate_inv(raw.root_quat[k], pos[:, i] - raw.root_pos[k]) for i in range(14)], 1
    )
    stored = np.stack([d["local_body_pos"][k, d["link_body_list"].index(b)] for b in names], 1)
    np.testing.assert_allclose(local, stored, atol=1e-4)
