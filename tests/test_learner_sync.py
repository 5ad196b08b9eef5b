"""train.learner_sync: a run folder whose metrics.csv ran past its learner state (a GPU call cut off while the
final state was written) is cut back to the learner state's iteration, as `--continue` would."""

import csv

import numpy as np
import pytest

from heracles_jax import runlog, tree_file
from train import learner_sync


def _folder(tmp_path, learner_it, rows):
    tree_file.save_tree(tmp_path, learner_sync.LEARNER, {"w": np.zeros(3)}, {"preset": "smoke"},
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
    tree_file.save_tree(tmp_path, learner_sync.LEARNER, {"w": np.zeros(1)}, {}, extra={"iteration": 3})
    with pytest.raises(FileNotFoundError, match="metrics.csv"):
        learner_sync.sync(tmp_path)
    tree_file.save_tree(tmp_path, learner_sync.LEARNER, {"w": np.zeros(1)}, {}, extra={})
    with pytest.raises(ValueError, match="names no iteration"):
        learner_sync.sync(tmp_path)
