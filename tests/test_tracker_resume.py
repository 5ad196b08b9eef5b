"""train.tracker --resume: exact resume from a checkpoint (a time limit's, one written before a config field
existed) and a resume of a run that stopped before its first checkpoint."""

import dataclasses
import json

import numpy as np
import pytest
from test_tracker_cli import _toy_build

from heracles_jax import checkpoint, runlog
from train import tracker


def test_time_limit_stops_with_a_resumable_checkpoint(tmp_path, monkeypatch):
    # a zero time limit ends the run after one iteration with a checkpoint, the deploy file and curves;
    # --resume continues from the checkpoint, dropping CSV rows logged after it.
    monkeypatch.setattr(tracker, "build", _toy_build)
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


def test_resume_takes_a_checkpoint_written_before_a_config_field_existed(tmp_path, monkeypatch):
    # exact --resume, like --continue: a field absent in the orbax checkpoint's config means its default
    monkeypatch.setattr(tracker, "build", _toy_build)
    cfg, out, *_ = tracker.parse(["--policy", "mlp", "--envs", "16", "--iterations", "50", "--out",
                                  str(tmp_path / "r")])
    cfg = dataclasses.replace(cfg, net=dataclasses.replace(cfg.net, vq_norm="none"))  # the field's default
    tracker.train(cfg, out, quiet=True, time_limit=0.0)
    meta = out / "ckpt" / "1" / "config" / "metadata"
    saved = json.loads(meta.read_text())
    assert saved["net"].pop("vq_norm") == cfg.net.vq_norm == "none"
    meta.write_text(json.dumps(saved))
    ts = tracker.train(cfg, out, resume=True, quiet=True, time_limit=0.0)
    assert int(ts.iteration) == 2
    l2 = dataclasses.replace(cfg, net=dataclasses.replace(cfg.net, vq_norm="l2"))
    with pytest.raises(checkpoint.CheckpointMismatchError, match="net.vq_norm: checkpoint 'none' != current 'l2'"):
        tracker.train(l2, out, resume=True, quiet=True, time_limit=0.0)


def test_resume_before_the_first_checkpoint_begins_as_the_run_began(tmp_path, monkeypatch):
    # a --continue run that died before its first checkpoint (here in build, as a missing generator file did
    # on the GPU) leaves config.json behind; --resume must continue from the source's learner state again,
    # not train from scratch with the source's config (which silently cost a 555 s GPU call)
    import shutil

    monkeypatch.setattr(tracker, "build", _toy_build)
    src = tmp_path / "src"
    a = tracker.parse(["--policy", "mlp", "--envs", "16", "--iterations", "3", "--out", str(src)])
    tracker.train(a.cfg, src, quiet=True)
    b = tracker.parse(["--continue", str(src), "--iterations", "9", "--out", str(tmp_path / "next")])

    def dies(*args, **kwargs):
        raise RuntimeError("checkpoints/generator: no generator.msgpack")

    monkeypatch.setattr(tracker, "build", dies)
    with pytest.raises(RuntimeError):
        tracker.train(b.cfg, b.out, quiet=True, continue_from=b.continue_from)
    assert (b.out / "config.json").is_file() and not (b.out / "ckpt").exists()
    assert json.loads((b.out / tracker.START).read_text()) == dict(continue_from=str(src), grow=False)
    monkeypatch.setattr(tracker, "build", _toy_build)
    r = tracker.parse(["--resume", str(b.out)])
    ts = tracker.train(r.cfg, r.out, resume=True, quiet=True, time_limit=0.0)
    assert int(ts.iteration) == 4  # the source's 3 + 1, not 1
    src_rows = runlog.CsvLog(src / "metrics.csv", resume=True).read()["iteration"]
    rows = runlog.CsvLog(b.out / "metrics.csv", resume=True).read()["iteration"]
    np.testing.assert_array_equal(rows, list(src_rows) + [4])  # the source's curve goes on
    # a fresh run resumed before its first checkpoint starts from iteration 0, as it began
    f = tracker.parse(["--policy", "mlp", "--envs", "16", "--iterations", "5", "--out", str(tmp_path / "fresh")])
    monkeypatch.setattr(tracker, "build", dies)
    with pytest.raises(RuntimeError):
        tracker.train(f.cfg, f.out, quiet=True)
    monkeypatch.setattr(tracker, "build", _toy_build)
    assert int(tracker.train(f.cfg, f.out, resume=True, quiet=True, time_limit=0.0).iteration) == 1
    # a folder from before start.json, with a curve but no checkpoint, may have been continued: refused
    shutil.rmtree(b.out / "ckpt")
    (b.out / tracker.START).unlink()
    with pytest.raises(SystemExit, match="no checkpoint in .* and no start.json"):
        tracker.train(r.cfg, r.out, resume=True, quiet=True, time_limit=0.0)
