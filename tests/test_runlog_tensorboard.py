"""heracles_jax.runlog: TensorBoard event files beside the CSV (same names and values; resume hides dropped
steps the way TensorBoard reads them)."""

import math

import numpy as np
import pytest

from heracles_jax import runlog

event_accumulator = pytest.importorskip("tensorboard.backend.event_processing.event_accumulator")


def _scalars(logdir) -> dict[str, list[tuple[int, float]]]:
    acc = event_accumulator.EventAccumulator(str(logdir), size_guidance={event_accumulator.SCALARS: 0})
    acc.Reload()
    return {t: [(e.step, e.value) for e in acc.Scalars(t)] for t in acc.Tags()["scalars"]}


def test_csv_rows_are_tensorboard_scalars(tmp_path):
    log = runlog.CsvLog(tmp_path / "metrics.csv")
    for it in range(1, 4):
        log.write({"iteration": it, "env_steps": 100 * it, "episode/score": 0.5 + 0.1 * it, "v": np.zeros(2)})
    csv, tb = log.read(), _scalars(tmp_path)
    assert sorted(tb) == sorted(csv) == ["env_steps", "episode/score", "iteration"]
    for k, col in csv.items():
        assert [s for s, _ in tb[k]] == [1, 2, 3]  # the step is the row's iteration
        np.testing.assert_allclose([v for _, v in tb[k]], col, rtol=1e-6)
    assert len(list(tmp_path.glob("events.out.tfevents.*.metrics"))) == 1
    runlog.CsvLog(tmp_path / "metrics.csv", resume=True).read()  # readers open no event file
    assert len(list(tmp_path.glob("events.out.tfevents.*"))) == 1
    runlog.CsvLog(tmp_path / "metrics.csv")  # a fresh run starts over: its old events go with the CSV
    assert not list(tmp_path.glob("events.out.tfevents.*"))


def test_resume_purges_steps_after_the_checkpoint(tmp_path):
    log = runlog.CsvLog(tmp_path / "metrics.csv")
    for it in range(1, 6):
        log.write({"iteration": it, "loss": float(it)})
    log = runlog.CsvLog(tmp_path / "metrics.csv", resume=True)
    assert log.truncate("iteration", 3)["iteration"] == 3.0  # checkpoint at 3: rows 4, 5 are dropped
    for it in (4, 5, 6):
        log.write({"iteration": it, "loss": 10.0 * it, "extra": 1.0})  # a new key joins (as in the CSV)
    tb = _scalars(tmp_path)
    assert sorted(tb) == ["extra", "iteration", "loss"]
    assert tb["loss"] == [(1, 1.0), (2, 2.0), (3, 3.0), (4, 40.0), (5, 50.0), (6, 60.0)]
    np.testing.assert_allclose(log.read()["loss"], [1, 2, 3, 40, 50, 60])


def test_plain_tensorboard_log_row_counter_and_nan(tmp_path):
    tb = runlog.TensorBoardLog(tmp_path, "curves")
    tb.write({"loss": 1.0})
    tb.write({"loss": math.nan}, step=7)
    tb.close()
    got = _scalars(tmp_path)["loss"]
    assert got[0] == (0, 1.0) and got[1][0] == 7 and math.isnan(got[1][1])
