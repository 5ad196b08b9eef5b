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
    log.write({"iteration": 4, "wall_s": 31.0, "loss": 0.2, "new_key": 1.0})  # a new key widens the header
    data = log.read()
    np.testing.assert_array_equal(data["iteration"], [1, 2, 3, 4])
    assert data["wall_s"][-1] == 31.0 and np.isnan(data["new_key"][:3]).all() and data["new_key"][3] == 1.0
    assert runlog.CsvLog(path, resume=True).truncate("iteration", 0) == {}
    assert runlog.CsvLog(tmp_path / "absent.csv", resume=True).truncate("iteration", 1) == {}
    # a fresh (non-resume) log starts over
    runlog.CsvLog(path).write({"iteration": 1, "loss": math.nan})
    assert len(runlog.CsvLog(path, resume=True).read()["iteration"]) == 1


def test_csv_header_widens_for_new_keys(tmp_path):
    # a continued run logs a metric its source run did not have: the column appears, old rows read NaN
    log = runlog.CsvLog(tmp_path / "m.csv")
    log.write({"iteration": 1, "a": 1.0})
    log = runlog.CsvLog(tmp_path / "m.csv", resume=True, tensorboard=False)
    log.write({"iteration": 2, "a": 2.0, "b": 5.0})
    log.write({"iteration": 3, "b": 6.0})
    rows = log.read()
    np.testing.assert_array_equal(rows["iteration"], [1, 2, 3])
    np.testing.assert_array_equal(rows["a"], [1.0, 2.0, np.nan])
    np.testing.assert_array_equal(rows["b"], [np.nan, 5.0, 6.0])
