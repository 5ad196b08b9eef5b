"""train/compare_runs.py: training curves per wall-clock second (issue #13 item 1's preset rule)."""

import json

import numpy as np
import pytest

from heracles_jax import cli, runlog
from train import compare_runs as cr


def _run(folder, tau_s, rate, n=40, dt=10.0):
    folder.mkdir()
    log = runlog.CsvLog(folder / "metrics.csv", tensorboard=False)
    for i in range(n):
        t = 30.0 + i * dt  # 30 s of build and compile before the first row
        log.write({"iteration": i, "env_steps": rate * (t - 30.0) + 1000, "wall_s": t,
                   "episode/score": 1 - np.exp(-(t - 30.0) / tau_s), "episode/length": 300 * np.exp(-t / 200)})
    return folder


def test_levels_and_rates(tmp_path):
    slow = _run(tmp_path / "a", tau_s=100.0, rate=1000.0)
    fast = _run(tmp_path / "b", tau_s=50.0, rate=2000.0)
    s = cr.compare({"paper": cr.load_run(slow), "fast": cr.load_run(fast)}, ["episode/score", "-episode/length"],
                   [0.5, 0.9])
    assert s["runs"]["paper"]["steady_env_steps_per_s"] == pytest.approx(1000.0)
    assert s["runs"]["fast"]["env_steps"] == pytest.approx(2000.0 * 390 + 1000)
    score = s["metrics"]["episode/score"]
    # level 0.5 of the range both reach (0 .. min of the maxima = the slow run's 1 - e^-3.9)
    target = 0.5 * (1 - np.exp(-3.9))
    assert score["0.5"]["paper"]["value"] == pytest.approx(target)
    # first logged row at or past the target: the slow run reaches it at t - 30 >= -100 ln(1 - target)
    expect = lambda tau: 30.0 + 10.0 * np.ceil(-tau * np.log(1 - target) / 10.0)  # noqa: E731
    assert score["0.5"]["paper"]["wall_s"] == pytest.approx(expect(100.0))
    assert score["0.5"]["fast"]["wall_s"] == pytest.approx(expect(50.0))
    assert score["0.9"]["fast"]["wall_s"] < score["0.9"]["paper"]["wall_s"]
    # a lower-is-better metric ('-' prefix): values reported in the metric's own sign, both fall the same way
    length = s["metrics"]["-episode/length"]["0.5"]
    assert length["paper"]["value"] > 0 and length["paper"]["wall_s"] == length["fast"]["wall_s"]
    cr.main([f"paper={slow}", f"fast={fast}", "--out", str(tmp_path / "cmp")])
    assert (tmp_path / "cmp" / "compare.png").stat().st_size > 1000
    assert "| paper |" in (tmp_path / "cmp" / "compare.md").read_text()
    # repeated --metric flags add up, and --metric=-NAME passes a lower-is-better one
    cr.main([f"paper={slow}", f"fast={fast}", "--out", str(tmp_path / "cmp2"), "--metric", "episode/score",
             "--metric=-episode/length"])
    assert set(json.loads((tmp_path / "cmp2" / "compare.json").read_text())["metrics"]) == \
        {"episode/score", "-episode/length"}


def test_missing_or_foreign_runs_are_one_clear_error(tmp_path):
    with pytest.raises(cli.BadInputError, match="no metrics.csv"):
        cr.load_run(tmp_path)
    (tmp_path / "metrics.csv").write_text("iteration,score\n1,0.5\n")
    with pytest.raises(cli.BadInputError, match="no rows with wall_s, env_steps"):
        cr.load_run(tmp_path)
    (tmp_path / "metrics.csv").write_text("iteration,score\n1,x\n")
    with pytest.raises(cli.BadInputError, match="not a readable metrics table"):
        cr.load_run(tmp_path)
