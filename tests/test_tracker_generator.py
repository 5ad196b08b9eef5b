"""train.tracker --generator (PPO with the generator in the loop, issue #16 item 4): one compiled PPO iteration
shared by a run and its continuation; the env itself is tested in tests/test_generated_env.py."""

import json
import shutil

import numpy as np
import pytest

from eval.policy import export_untrained_generator
from heracles_jax import runlog
from train import tracker

GEN_ARGS = ["--generator-fraction", "0.5", "--generator-sampler", "t_start=0.5,noise_scale=0"]


@pytest.fixture(scope="module")
def generator_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("gen")
    export_untrained_generator(d, "smoke")
    return d


@pytest.fixture(scope="module")
def ft_run(tmp_path_factory, generator_dir):
    out = tmp_path_factory.mktemp("ft") / "run"
    tracker.main(["--envs", "4", "--iterations", "2", "--generator", str(generator_dir), *GEN_ARGS,
                  "--out", str(out)])
    return out


def test_ppo_with_generator(ft_run, generator_dir):
    conf = json.loads((ft_run / "config.json").read_text())
    assert conf["generator"] == {"path": str(generator_dir.absolute()), "fraction": 0.5, "replan_every": 2,
                                 "sampler": [["t_start", 0.5], ["noise_scale", 0.0]], "gate": []}
    rows = runlog.CsvLog(ft_run / "metrics.csv", resume=True).read()
    assert list(rows["iteration"]) == [1, 2]
    losses = [k for k in rows if k.startswith("loss/")]
    assert losses and all(np.isfinite(rows[k]).all() for k in losses)
    np.testing.assert_allclose(rows["env/mix/generator"], 0.5)
    assert np.isfinite(rows["env/mix/score_generator"]).all() and np.isfinite(rows["env/mix/score_library"]).all()
    assert tracker.config_from_dict(conf).generator.sampler == (("t_start", 0.5), ("noise_scale", 0.0))


def test_continue_a_run_without_generator_with_one(ft_run, generator_dir, tmp_path):
    """--continue SRC --generator: SRC's learner was trained without a generator (its config has none, as
    checkpoints/tracker), the generator options are allowed changes and land in the new config.json."""
    src = tmp_path / "src"
    shutil.copytree(ft_run, src)
    for name in ("config.json", "learner.json"):
        d = json.loads((src / name).read_text())
        (d["config"] if name == "learner.json" else d).pop("generator")
        (src / name).write_text(json.dumps(d))
    out = tmp_path / "ft2"
    tracker.main(["--continue", str(src), "--generator", str(generator_dir), *GEN_ARGS, "--iterations", "3",
                  "--out", str(out)])
    assert json.loads((out / "config.json").read_text())["generator"]["fraction"] == 0.5
    assert list(runlog.CsvLog(out / "metrics.csv", resume=True).read()["iteration"])[-1] == 3


def test_generator_flags_errors(ft_run, generator_dir):
    with pytest.raises(SystemExit):
        tracker.parse(["--resume", str(ft_run), "--generator", str(generator_dir)])
    with pytest.raises(SystemExit):
        tracker.parse(["--generator-fraction", "0.5"])
    with pytest.raises(SystemExit):
        tracker.parse(["--generator", str(generator_dir), "--generator-sampler", "warm=1"])
    a = tracker.parse(["--continue", str(ft_run), "--generator-fraction", "1"])  # keeps the run's generator
    assert a.cfg.generator.fraction == 1.0 and a.cfg.generator.path == str(generator_dir.absolute())
    a = tracker.parse(["--continue", str(ft_run), "--generator-gate", "0.1,0.3"])
    assert a.cfg.generator.gate == (0.1, 0.3) and a.cfg.generator.fraction == 0.5
    assert tracker.config_from_dict(json.loads(json.dumps(tracker.checkpoint.config_to_dict(a.cfg)))
                                    ).generator.gate == (0.1, 0.3)
    assert tracker.parse(["--continue", str(ft_run), "--generator-gate", "off"]).cfg.generator.gate == ()
    for bad in ("0.1", "0.1,x", "0,0.3"):
        with pytest.raises(SystemExit):
            tracker.parse(["--continue", str(ft_run), "--generator-gate", bad])
