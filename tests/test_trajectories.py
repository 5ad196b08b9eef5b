"""eval.trajectories: `--record N|all` picks the first N unpushed clips of each set (as --video does), a recorded
job writes robot + reference qpos as float32 npz, and the index round-trips; bad files name themselves."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest

from eval import parallel, sim2sim, trajectories
from eval.observe import FRAME
from eval.policy import MethodSpec
from eval.rollout import RolloutConfig
from eval.sets import build_sets
from heracles_jax.motion import library, synthetic


@pytest.fixture(scope="module")
def sets():
    cl = synthetic.synthetic_clips()
    lib, meta = library.library_from_clips([cl[0], cl[2], cl[4]], fk="host")
    return build_sets(lib, meta, ["full", "discretized"], max_seconds=1.0)


def test_parse_count():
    assert trajectories.parse_count("all") == trajectories.ALL and trajectories.parse_count("3") == 3
    for bad in ("-1", "two"):
        with pytest.raises(argparse.ArgumentTypeError, match="clip count >= 0 or 'all'"):
            trajectories.parse_count(bad)
    assert sim2sim.build_parser().parse_args([]).record == 0  # off by default


def test_record_picks_the_first_unpushed_clips(sets, tmp_path):
    methods = [MethodSpec("iFSQ", "a"), MethodSpec("Heracles x", "a", "g")]
    jobs = sim2sim.make_jobs(methods, sets, RolloutConfig(), [1.0], "full", 2.0, 0, record=2, record_dir=tmp_path)
    rec = [j for j in jobs if j.trajectory]
    assert len(rec) == 2 * 2 * 2 and all(j.rollout.push.magnitude == 0 and j.video is None for j in rec)
    assert {j.clip.name for j in rec if j.set_name == "full"} == {c.name for c in sets["full"][:2]}
    assert len({j.trajectory for j in rec}) == len(rec) and any("Heracles_x__full__" in j.trajectory for j in rec)
    everything = sim2sim.make_jobs(methods, sets, RolloutConfig(), [], "full", 2.0, 0, record=trajectories.ALL,
                                   record_dir=tmp_path)
    assert all(j.trajectory for j in everything)
    assert not any(j.trajectory for j in sim2sim.make_jobs(methods, sets, RolloutConfig(), [], "full", 2.0, 0))


class StubRunner:
    """Stands in for eval.rollout.Runner: 'simulates' the first 7 frames (stopped early), recording qpos."""

    def run(self, clip, cfg, seed=0):
        assert cfg.record, "a recorded job must ask the rollout for its qpos trace"
        q = FRAME.unpack(clip.frames[:7])["qpos"].astype(np.float64) + 0.01
        errors = np.zeros((7, 5), np.float32)
        errors[:5, 4] = 1.0
        return dict(clip=clip.name, category=clip.category, simulated=7, stopped=True, cr=5 / clip.length,
                    sim_s=7 / clip.fps, wall_s=0.1, errors=errors, qpos=q)


def test_recorded_job_and_index(sets, tmp_path):
    clip, spec = sets["full"][0], MethodSpec("iFSQ", "unused")
    session = parallel.Session()
    session.runners[spec] = StubRunner()
    path = tmp_path / "trajectories" / f"{trajectories.file_stem('iFSQ', 'full', clip.name)}.npz"
    res = session.run(parallel.Job(0, spec, "full", clip, RolloutConfig(), 0, trajectory=str(path)))
    assert res["trajectory"] == str(path) and "qpos" not in res  # the arrays stay out of results.json
    with np.load(path) as z:
        assert z["qpos"].dtype == np.float32 and z["qpos"].shape == (7, 36)
        assert z["ref_qpos"].shape == (clip.length, 36) and str(z["clip"]) == clip.name
        np.testing.assert_allclose(z["ref_qpos"], FRAME.unpack(clip.frames)["qpos"], atol=1e-6)
        assert z["completed"].tolist() == [True] * 5 + [False] * 2
    index = trajectories.write_index(path.parent, [trajectories.index_entry(res, clip.length, clip.fps)])
    folder, entries = trajectories.read_index(tmp_path)
    assert folder == path.parent and entries[0]["file"] == path.name and entries[0]["frames"] == 7
    assert entries[0]["stopped"] and entries[0]["ref_frames"] == clip.length
    assert trajectories.load(folder / entries[0]["file"])["qpos"].shape == (7, 36)
    assert clip.name in trajectories.listing(entries)
    index.write_text(json.dumps({"format": 99, "recordings": []}))
    with pytest.raises(ValueError, match="index.json: not a trajectory index .*format 99"):
        trajectories.read_index(tmp_path)


def test_bad_recording_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing.npz: recording not found"):
        trajectories.load(tmp_path / "missing.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="junk.npz: not a recorded trajectory"):
        trajectories.load(tmp_path / "junk.npz")
    trajectories.save(tmp_path / "nan.npz", np.full((2, 36), np.nan), np.zeros((3, 36)), np.ones(2, bool), 50.0,
                      "m", "s", "c")
    with pytest.raises(ValueError, match="nan.npz: non-finite qpos"):
        trajectories.load(tmp_path / "nan.npz")
