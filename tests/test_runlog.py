"""heracles_jax.runlog: the CSV that training curves and --resume rely on."""

import math

import numpy as np

from heracles_jax import runlog


def test_csv_round_trip_truncate_and_resume(tmp_path):
    path = tmp_path / "m.csv"
    log = runlog.CsvLog(path)
    for it in range(1, 6):
        log.write({"iteration": it, "wall_s": 10.0 * it, "loss": 1.0 / it, "vector": np.zeros(3)})
    data = log.read()
    assert list(data) == ["iteration", "wall_s", "loss"]  # non-scalars are not columns
    np.testing.assert_allclose(data["loss"], 1.0 / np.arange(1, 6))
    # resuming from the checkpoint at iteration 3 drops the rows logged after it
    log = runlog.CsvLog(path, resume=True)
    assert log.truncate("iteration", 3) == {"iteration": 3.0, "wall_s": 30.0, "loss": 1.0 / 3}
    log.write({"iteration": 4, "wall_s": 31.0, "loss": 0.2, "new_key": 1.0})  # unknown keys are not added
    data = log.read()
    np.testing.assert_array_equal(data["iteration"], [1, 2, 3, 4])
    assert data["wall_s"][-1] == 31.0 and "new_key" not in data
    assert runlog.CsvLog(path, resume=True).truncate("iteration", 0) == {}
    assert runlog.CsvLog(tmp_path / "absent.csv", resume=True).truncate("iteration", 1) == {}
    # a fresh (non-resume) log starts over
    runlog.CsvLog(path).write({"iteration": 1, "loss": math.nan})
    assert len(runlog.CsvLog(path, resume=True).read()["iteration"]) == 1
