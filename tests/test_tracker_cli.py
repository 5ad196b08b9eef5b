"""train.tracker: presets, the config round trip that --resume relies on, and argument handling."""

import dataclasses
import json

import pytest

from heracles_jax import checkpoint
from train import tracker


@pytest.mark.parametrize("preset", ["smoke", "gpu", "paper"])
@pytest.mark.parametrize("policy", ["ifsq", "mlp"])
def test_config_round_trip(preset, policy):
    cfg = tracker.TrackerConfig.preset_config(preset, policy)
    d = json.loads(json.dumps(checkpoint.config_to_dict(cfg)))
    assert tracker.config_from_dict(d) == cfg
    assert cfg.env.bm_obs == (policy == "mlp")


def test_presets_scale_up():
    s, g, p = (tracker.TrackerConfig.preset_config(n) for n in ("smoke", "gpu", "paper"))
    assert s.ppo.num_envs < g.ppo.num_envs <= p.ppo.num_envs == 16384
    assert s.env.impl == "jax" and g.env.impl == "warp"
    with pytest.raises(ValueError, match="unknown preset"):
        tracker.TrackerConfig.preset_config("huge")


def test_unknown_config_key_is_an_error():
    d = checkpoint.config_to_dict(tracker.TrackerConfig.preset_config("smoke"))
    d["env"]["not_a_field"] = 1
    with pytest.raises(ValueError, match="not_a_field"):
        tracker.config_from_dict(d)


def test_parse_flags(tmp_path):
    cfg, out, resume, overwrite, time_limit = tracker.parse(
        ["--preset", "smoke", "--envs", "32", "--steps", "1000", "--impl", "jax", "--out", str(tmp_path / "r"),
         "--time-limit", "90"]
    )
    assert cfg.ppo.num_envs == 32 and cfg.iterations == -(-1000 // (32 * 24)) and not resume and not overwrite
    assert time_limit == 90.0 and tracker.parse([])[4] is None
    with pytest.raises(SystemExit):
        tracker.parse(["--time-limit", "-1"])
    assert dataclasses.replace(cfg, iterations=1).iterations == 1
    with pytest.raises(SystemExit):
        tracker.parse(["--resume", str(tmp_path / "missing")])


def test_time_limit_stops_with_a_resumable_checkpoint(tmp_path, monkeypatch):
    # train.tracker's loop on the toy env (the TrackingEnv iteration takes a minute to compile on this CPU):
    # a zero time limit ends the run after one iteration with a checkpoint, the deploy file and curves;
    # --resume continues from the checkpoint, dropping CSV rows logged after it.
    import types

    from train import ppo
    from train.toy_env import PointMassConfig, PointMassEnv, ToyActor, ToyCritic

    def toy_build(cfg, devices=None):
        env = PointMassEnv(PointMassConfig(num_envs=cfg.ppo.num_envs))
        init_fn, iteration_fn = ppo.make_train_fns(env, ToyActor(), ToyCritic(), cfg.ppo, sampler_cfg=cfg.sampler)
        return env, None, init_fn, iteration_fn, ToyActor(), types.SimpleNamespace(clip_names=("toy",))

    monkeypatch.setattr(tracker, "build", toy_build)
    cfg, out, *_ = tracker.parse(["--policy", "mlp", "--envs", "16", "--iterations", "50", "--out",
                                  str(tmp_path / "r")])
    tracker.train(cfg, out, quiet=True, time_limit=0.0)
    assert checkpoint.latest_step(out / "ckpt") == 1
    assert (out / "policy.msgpack").is_file() and (out / "curves.png").is_file()
    assert json.loads((out / "config.json").read_text())["iterations"] == 50
    with pytest.raises(SystemExit, match="--resume"):
        tracker.train(cfg, out, quiet=True)
    with (out / "metrics.csv").open("a") as f:  # a row logged after the checkpoint by a run that then died
        f.write("7" + ",0" * (len((out / "metrics.csv").read_text().splitlines()[0].split(",")) - 1) + "\n")
    ts = tracker.train(cfg, out, resume=True, quiet=True, time_limit=0.0)
    assert int(ts.iteration) == 2 and checkpoint.latest_step(out / "ckpt") == 2
    rows = [r.split(",") for r in (out / "metrics.csv").read_text().splitlines()[1:]]
    assert [float(r[0]) for r in rows] == [1.0, 2.0]
    assert float(rows[1][2]) >= float(rows[0][2])  # wall time continues across the resume
