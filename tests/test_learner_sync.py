"""train.learner_sync: a run folder whose metrics.csv ran past its learner state (a GPU call cut off while the
final state was written) is cut back to the learner state's iteration, as `--continue` would."""

import csv

import numpy as np
import pytest

from heracles_jax import cli, runlog, tree_file
from train import learner_sync
from train.tracker import LEARNER


def _folder(tmp_path, learner_it, rows):
    tree_file.save_tree(tmp_path, LEARNER, {"w": np.zeros(3)}, {"preset": "smoke"},
                        extra={"iteration": learner_it})
    log = runlog.CsvLog(tmp_path / "metrics.csv", tensorboard=False)
    for it in rows:
        log.write({"iteration": it, "env_steps": 100 * it, "episode/return": float(it)})
    return tmp_path


def _iterations(folder):
    with (folder / "metrics.csv").open() as f:
        return [float(r["iteration"]) for r in csv.DictReader(f)]


def test_rows_past_the_learner_state_go_and_the_curves_are_drawn_again(tmp_path, capsys):
    folder = _folder(tmp_path, 20, [10, 20, 30, 40])
    assert learner_sync.main([str(folder)]) == 0
    out, err = capsys.readouterr()
    assert out.strip() == "20" and "dropped 2 metrics rows" in err and "iteration 20" in err
    assert _iterations(folder) == [10.0, 20.0]
    assert (folder / "curves.png").stat().st_size > 0


def test_a_consistent_folder_is_left_as_it_is(tmp_path):
    folder = _folder(tmp_path, 40, [10, 20, 30, 40])
    before = (folder / "metrics.csv").read_bytes()
    assert learner_sync.sync(folder, ("episode/return",)) == (40, 0)
    assert (folder / "metrics.csv").read_bytes() == before and not (folder / "curves.png").exists()


def test_missing_files_are_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="learner.json"):
        learner_sync.sync(tmp_path)
    tree_file.save_tree(tmp_path, LEARNER, {"w": np.zeros(1)}, {}, extra={"iteration": 3})
    with pytest.raises(FileNotFoundError, match="metrics.csv"):
        learner_sync.sync(tmp_path)
    tree_file.save_tree(tmp_path, LEARNER, {"w": np.zeros(1)}, {}, extra={})
    with pytest.raises(ValueError, match="names no iteration"):
        learner_sync.sync(tmp_path)
    with pytest.raises(SystemExit, match=r"^error: .*learner.json names no iteration"):  # the CLI: one line
        cli.run(learner_sync.main, [str(tmp_path)])


@pytest.mark.parametrize("name,policy", [("mlp", "mlp"), ("vqvae_g8", "vqvae")], ids=["policy", "variant"])
def test_take_baselines_takes_the_learner_states_iteration_not_the_logs(tmp_path, name, policy):
    """scripts/take_baselines.sh on a call's files whose metrics ran past the returned learner state: the folder
    gets the learner, the log cut back to it, and no deploy file (the run is short of its target). A variant
    (<policy>_<tag>, gpu_session.sh's BASE_POLICY_<name>) is taken into a folder of its own; the FT sibling's
    learner (ft_) is not a baseline and is skipped."""
    import json
    import os
    import pathlib
    import subprocess
    import sys
    import tarfile

    root = pathlib.Path(__file__).resolve().parents[1]
    files, work = tmp_path / "files", tmp_path / "work"
    run = tmp_path / "res" / f"tracker_{name}"
    _folder(run, 20, [10, 20, 30])
    (run / "config.json").write_text(json.dumps({"policy": policy, "iterations": 40}))
    files.mkdir()
    for f in run.glob("learner.*"):
        (files / f"ft_{f.name}").write_bytes(f.read_bytes())
        f.rename(files / f"{name}_{f.name}")
    with tarfile.open(files / "results.tar.gz", "w:gz") as tar:
        tar.add(run, arcname=f"tracker_{name}")
    work.mkdir()
    env = {**os.environ, "PY": sys.executable, "PYTHONPATH": str(root)}
    done = subprocess.run(["bash", str(root / "scripts/take_baselines.sh"), str(files)], cwd=work, env=env,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert f"{name}: iteration 20 of 40" in done.stdout and "dropped 1 metrics rows" in done.stderr
    assert "skip ft (not a baseline)" in done.stdout and not (work / "checkpoints/tracker_ft").exists()
    d = work / f"checkpoints/tracker_{name}"
    assert _iterations(d) == [10.0, 20.0]
    assert learner_sync.learner_iteration(d) == 20 and not (d / "policy.msgpack").exists()
