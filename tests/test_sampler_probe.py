"""eval.sampler_probe's bookkeeping (the rollouts are the trainer's own, tested in test_ppo / test_env): group
shares, pooled hazards, the sampler masses it compares, and bad input as one clear error."""

import numpy as np
import pytest

from eval import sampler_probe
from heracles_jax import sampler as S


def test_summarize_groups_hazards_and_masses():
    n = 10
    cfg = S.SamplerConfig(warmup_iterations=0)
    state = S.init(n, cfg).replace(iteration=np.int32(200))  # uniform score difficulty: P uniform
    visits = np.full(n, 100.0)
    fails = np.zeros(n)
    fails[[2, 3]] = 4.0  # the get-up bins fail 4 times per 100 steps, the others once
    fails[[0, 5, 9]] = 1.0
    fails[[1, 4, 6, 7, 8]] = 1.0
    s = sampler_probe.summarize(visits, fails, np.array([2, 3]), state, cfg, horizon=10.0)
    g, o = s["groups"][sampler_probe.GETUP], s["groups"][sampler_probe.OTHER]
    assert g["bins"] == 2 and o["bins"] == 8
    assert g["visit_share"] == pytest.approx(0.2) and g["failure_share"] == pytest.approx(8 / 16)
    assert g["hazard"] == pytest.approx(10 * 8 / 200) and o["hazard"] == pytest.approx(10 * 8 / 800)
    m = s["getup_mass"]
    assert m["uniform"] == pytest.approx(0.2) and m["score"] == pytest.approx(0.2, rel=1e-5)
    # F = 0.4 on the two get-up bins, 0.1 elsewhere; the forward kernel also raises bin 1 (before them)
    f = np.full(n, 0.1, np.float32)
    f[[2, 3]] = 0.4
    p = S.probabilities(state.replace(difficulty=f), cfg)
    assert m["failure"] == pytest.approx(float(p[2] + p[3]), rel=1e-5) and m["failure"] > 0.3
    assert "get-up bins" in sampler_probe.table(s)


def test_not_a_tracker_run_is_one_clear_error(tmp_path):
    with pytest.raises(SystemExit) as e:
        sampler_probe.main(["--tracker", str(tmp_path), "--out", str(tmp_path / "o")])
    assert str(e.value).startswith("error: ") and "not a tracker run" in str(e.value)
    with pytest.raises(SystemExit) as e:  # argparse's usage error, before any work
        sampler_probe.main(["--tracker", str(tmp_path), "--low-termination", "0.65", "--out", str(tmp_path / "o")])
    assert e.value.code == 2
