"""train.generator: a tiny model trained through the CLI's `run` (outputs, exact resume, deploy file) and
its behaviour: near-identity on the reference, a different plan far from it; CLI flags."""

import csv
import dataclasses
import json
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from heracles_jax.generator import dataset as ds
from heracles_jax.generator import flow
from heracles_jax.generator.config import GeneratorConfig
from heracles_jax.generator.io import load_generator
from heracles_jax.generator.state import RobotState
from train import generator as tg

_S = GeneratorConfig.smoke()
CFG = _S.replace(
    data=dataclasses.replace(_S.data, max_segment_s=1.0, val_fraction=1 / 3),
    train=dataclasses.replace(_S.train, steps=1000, lr=2e-3, batch_size=64, log_every=250, ckpt_every=250),
)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("gen")
    motion = ds.toy_motion(num_clips=3, seconds=10.0, seed=1)
    res = tg.run(CFG, motion, root / "a", progress=False, cache_dir=root / "cache")
    return root, motion, res


def _leaves(tree):
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(tree)]


def test_run_outputs_and_exact_resume(trained):
    root, motion, full = trained
    a = root / "a"
    assert full["step"] == 1000 and full["num_val"] > 0 and len(full["val_clips"]) == 1
    assert GeneratorConfig.from_dict(json.loads((a / "config.json").read_text())) == CFG
    rows = list(csv.DictReader((a / "curves.csv").open()))
    assert [int(r["step"]) for r in rows] == list(range(250, 1001, 250))
    assert float(rows[-1]["train_loss"]) < 0.8 * float(rows[0]["train_loss"])
    assert all(float(r["val_loss"]) > 0 for r in rows) and float(rows[-1]["lr"]) == 0.0
    assert (a / "curves.png").stat().st_size > 1000
    assert tg.ckpt.all_steps(a / "checkpoints") == [500, 750, 1000]  # the last 3 are kept
    assert len(list((root / "cache" / "generator_weights").glob("*.npz"))) == 2  # train and validation poses

    # interrupted after step 750 (later checkpoint gone), then resumed: bit-identical state and curves
    b = root / "b"
    shutil.copytree(a, b)
    shutil.rmtree(b / "checkpoints" / "1000")
    res = tg.run(CFG, motion, b, resume=True, progress=False, cache_dir=root / "cache")
    assert res["step"] == 1000
    for x, y in zip(_leaves(full["state"]), _leaves(res["state"])):
        np.testing.assert_array_equal(x, y)
    rows_b = list(csv.DictReader((b / "curves.csv").open()))
    assert [r["train_loss"] for r in rows_b] == [r["train_loss"] for r in rows]
    # TensorBoard beside curves.csv: same names; the resumed run's file hides the copied step-1000 values
    from tensorboard.backend.event_processing import event_accumulator as tb_ea

    acc = tb_ea.EventAccumulator(str(b), size_guidance={tb_ea.SCALARS: 0})
    acc.Reload()
    assert set(acc.Tags()["scalars"]) == set(rows_b[0])
    assert [(e.step, f"{e.value:.6g}") for e in acc.Scalars("train_loss")] == \
        [(int(r["step"]), f"{float(r['train_loss']):.6g}") for r in rows_b]
    assert len(list(b.glob("events.out.tfevents.*.curves"))) == 2

    # the deploy file holds the trained parameters, statistics and config
    params, stats, cfg = load_generator(a)
    assert cfg == CFG
    for x, y in zip(_leaves(params), _leaves(full["state"].params)):
        np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(np.asarray(stats.res_std), np.asarray(full["stats"].res_std))
    with pytest.raises(FileNotFoundError, match="generator file"):
        load_generator(root / "nothing")
    # the CLI refuses to overwrite a run (exit code 2, before loading any motion)
    assert tg.main(["--preset", "smoke", "--out", str(a), "--no-progress"]) == 2


def _pose(m, clip, t):
    return RobotState(**{k: jnp.asarray(v) for k, v in ds.sample_motion(m, np.array(clip), t).items()})


def test_trained_model_near_identity_and_recovery(trained):
    root, m, _ = trained
    params, stats, cfg = load_generator(root / "a")
    h = cfg.horizon_frames
    kt = np.arange(cfg.num_keyframes) * h / (cfg.num_keyframes - 1)
    train_clips = trained[2]["train_clips"]
    near, static, far_ref, far_own = [], [], [], []
    for clip, t0 in ((train_clips[0], 200.0), (train_clips[1], 310.0), (train_clips[0], 420.0)):
        truth = _pose(m, clip, t0 + kt)  # the reference over the horizon
        ref = _pose(m, clip, np.asarray(t0 + h))  # the reference frame at the end of the horizon
        on = _pose(m, clip, np.asarray(t0))
        for seed in range(2):
            kf = flow.replan(params, stats, cfg, on, ref, jax.random.PRNGKey(seed)).keyframes
            near.append(np.abs(np.asarray(kf.joint_pos - truth.joint_pos))[1:].mean())
            static.append(np.abs(np.asarray(truth.joint_pos - on.joint_pos[None]))[1:].mean())
            # far off: the robot is where the motion was 0.6 s earlier
            off = _pose(m, clip, np.asarray(t0 - 30))
            kf = flow.replan(params, stats, cfg, off, ref, jax.random.PRNGKey(seed)).keyframes
            own = _pose(m, clip, t0 - 30 + kt)
            far_ref.append(np.abs(np.asarray(kf.joint_pos - truth.joint_pos))[1:].mean())
            far_own.append(np.abs(np.asarray(kf.joint_pos - own.joint_pos))[1:].mean())
    near, static, far_ref, far_own = map(np.mean, (near, static, far_ref, far_own))
    # on the reference: the plan reproduces the reference far better than holding the current pose
    assert near < 0.6 * static, (near, static)
    # far off: a different trajectory (it starts at the robot and continues from there), not the reference
    assert far_ref > 3 * near, (far_ref, near)
    assert far_own < 0.5 * far_ref, (far_own, far_ref)


def test_resolve_config_flags(tmp_path):
    p = tg.build_parser()
    cfg = tg.resolve_config(p.parse_args(
        ["--preset", "smoke", "--state-dim", "35", "--no-warm-start", "--no-noisy-state",
         "--no-kin-weighting", "--steps", "7", "--seed", "3"]))
    assert cfg.name == "smoke" and cfg.state_dim == 35 and cfg.train.steps == 7 and cfg.train.seed == 3
    assert not cfg.sampler.warm_start and not cfg.data.noisy_state and not cfg.data.kin_weighting
    assert cfg.sampler.inpaint
    assert not cfg.model.cond_time and cfg.data.max_segment_s == 1.0  # smoke preset
    cfg = tg.resolve_config(p.parse_args(["--preset", "small", "--cond-time", "--max-segment-s", "0.2"]))
    assert cfg.model.cond_time and cfg.cond_dim == 2 * 38 + 1 and cfg.data.max_segment_s == 0.2
    cfg = tg.resolve_config(p.parse_args(["--ckpt-every", "40", "--log-every", "20"]))
    assert cfg.train.ckpt_every == 40 and cfg.train.log_every == 20
    with pytest.raises(ValueError, match="ckpt_every"):
        tg.resolve_config(p.parse_args(["--ckpt-every", "-1"]))
    with pytest.raises(ValueError, match="log_every"):
        tg.resolve_config(p.parse_args(["--log-every", "0"]))
    cfg = tg.resolve_config(p.parse_args(["--preset", "paper", "--epochs", "2"]))
    assert cfg.train.epochs == 2 and cfg.train.steps == 0 and cfg.model.width == 512
    assert flow.total_steps(cfg.train, 1000) == 2 * 4  # ceil(1000 / 256) steps per epoch
    (tmp_path / "config.json").write_text(CFG.to_json())
    cfg = tg.resolve_config(p.parse_args(["--resume", str(tmp_path), "--steps", "99"]))
    assert cfg.train.steps == 99 and cfg.model == CFG.model
    with pytest.raises(FileNotFoundError, match="config.json"):
        tg.resolve_config(p.parse_args(["--resume", str(tmp_path / "missing")]))
