"""eval.reward_probe's bookkeeping (the rollouts are the env's own, tested in test_env.py): per-term shares of
the weights, the dropped warm-up quarter, auto-reset steps left out of the joint statistics, the steady share
of the joint error's mean square, and bad input as one clear error."""

import numpy as np
import pytest

from eval import reward_probe
from heracles_jax import rewards, robot


def _metrics(T, n, value):
    m = {f"reward/{t}": np.full((T, n), value * w) for t, w in zip(rewards.TERMS, rewards.RewardConfig().weights)}
    m.update({"score": np.full((T, n), value), "terminated": np.zeros((T, n)), "track/joint_err": np.ones((T, n))})
    return m


def test_summarize_shares_offsets_and_masks():
    T, n, J = 8, 3, robot.NUM_JOINTS
    rng = np.random.default_rng(0)
    err = np.zeros((T, n, J))
    err[..., 0] = 0.3  # a steady offset on the first joint
    err[..., 1] = rng.choice([-0.2, 0.2], size=(T, n))  # a zero-mean error on the second
    done = np.zeros((T, n))
    done[5, 1] = 1.0
    err[5, 1] = 50.0  # the auto-reset step's qpos is the next episode's: must not count
    err[0] = 99.0  # the first quarter (steps 0, 1) is dropped
    err[1] = 99.0
    out = reward_probe.summarize(_metrics(T, n, 0.6), err, done, rewards.RewardConfig())
    for t in rewards.TERMS:
        assert out[t] == pytest.approx(0.6)
    names = robot.JOINT_NAMES
    assert out["joint_mean"][names[0]] == pytest.approx(0.3)
    assert out["joint_rms"][names[1]] == pytest.approx(0.2)
    kept = err[2:][done[2:] < 0.5]
    assert out["offset_share"] == pytest.approx(np.sum(kept.mean(0) ** 2) / np.sum((kept**2).mean(0)))
    assert 0.3**2 / (0.3**2 + 0.2**2) - 0.05 < out["offset_share"] < 1
    text = reward_probe.table({"clean, mean actions": out})
    assert names[0] in text.split("Largest")[1].splitlines()[4]  # the largest offset first


def test_bad_input(tmp_path):
    with pytest.raises(SystemExit):
        reward_probe.main(["--motions", "x.npz", "--steps", "2"])
    with pytest.raises(SystemExit, match="error:.*nothing.npz"):
        reward_probe.cli.run(reward_probe.main, ["--motions", str(tmp_path / "nothing.npz")])
    with pytest.raises(ValueError, match="setting"):
        reward_probe.probe_env(None, "windy", 2)


def test_clean_setting_turns_off_randomization_pushes_and_noise_only():
    import dataclasses

    from envs.config import EnvConfig

    cfg = EnvConfig.gpu()
    clean = cfg.clean()
    assert not clean.randomization.enabled and not clean.randomization.push and clean.noise.scale == 0.0
    assert cfg.randomization.enabled and cfg.randomization.push and cfg.noise.scale > 0  # the training env's
    assert dataclasses.replace(clean, randomization=cfg.randomization, noise=cfg.noise) == cfg
