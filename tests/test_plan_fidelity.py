"""Plan-fidelity probe (eval.plan_fidelity): reference planners on tiny toy clips (no trained network)."""

import dataclasses

import numpy as np
import pytest

from eval import fidelity_core as fc
from eval import plan_fidelity as pf
from eval.observe import WIN
from eval.sets import ClipRef
from heracles_jax import robot
from heracles_jax.generator.dataset import toy_motion

H = 10


@pytest.fixture(scope="module")
def clips():
    m = toy_motion(num_clips=3, seconds=2.0)
    out = []
    for c in range(m.num_clips):
        s, n = int(m.clip_start[c]), int(m.clip_length[c])
        f = dict(root_pos=m.root_pos[s:s + n], root_quat=m.root_quat[s:s + n], joint_pos=m.joint_pos[s:s + n],
                 joint_vel=np.zeros((n, 29)), root_linvel_b=np.zeros((n, 3)), root_angvel_b=np.zeros((n, 3)))
        out.append(ClipRef(f"toy{c}", "walk" if c else "dance", np.zeros((n, 1)), WIN.pack(f, (n,)), 50.0))
    return out


@pytest.fixture(scope="module")
def lim():
    return fc.Limits.g1()


def _probe(planner, clips, lim, **kw):
    return pf.probe(planner, clips, H, per_clip=12, seed=0, lim=lim, **kw)


def test_oracle_planner_is_exact_and_passes(clips, lim):
    res = _probe(fc.oracle_planner, clips, lim)
    a = res["on_ref"]["all"]
    assert a["n"] == 36 and set(res["on_ref"]) == {"all", "walk", "dance"}
    assert a["err2"] < 1e-6 and a["err10"] < 1e-6 and a["ratio"] < 1e-6 and a["window_ratio"] < 1e-6
    assert a["ori"] < 1e-3 and a["vel_diff"] < 1e-4 and a["hold10"] > 0.05
    assert res["window"]["spread"] == 0.0 and res["window"]["jump"] < 1e-6
    ok, lines = pf.check(res)
    assert ok and lines[0].startswith("PASS")
    g = res["off_ref"]["gauss 0.3 rad"]["summary"]
    assert g["err0"] > 1.0 and g["err10"] < 1e-6 and g["head_back"] < 1e-6  # the oracle heads back at once


def test_hold_still_ratio_is_exactly_one(clips, lim):
    res = _probe(fc.hold_planner, clips, lim)
    for s in res["on_ref"].values():
        assert s["ratio"] == 1.0 and s["window_ratio"] == 1.0
    assert not pf.check(res)[0]


def test_lagging_planner_fails_the_check(clips, lim):
    res = _probe(fc.lagging_planner(3), clips, lim)
    a = res["on_ref"]["all"]
    assert 0.15 < a["ratio"] < 1.0 and a["err2"] > 0
    ok, lines = pf.check(res)
    assert not ok and lines[0].startswith("FAIL")
    # a linearly slower planner (covers half the motion) fails as well
    def slow(starts, seed=0):
        r = starts.ref_state()
        idx = np.arange(H + 1) // 2
        return {k: v[:, idx] for k, v in r.items()}
    assert not pf.check(_probe(slow, clips, lim))[0]


def test_spread_jump_and_markdown(clips, lim):
    def noisy(starts, seed=0):
        p = fc.oracle_planner(starts)
        rng = np.random.default_rng(seed)
        p["joint_pos"] = p["joint_pos"] + rng.normal(0, 0.1, p["joint_pos"].shape)
        return p

    res = _probe(noisy, clips, lim, sigmas=(0.1, 0.3))
    w = res["window"]
    assert w["spread"] == pytest.approx(0.1 * np.sqrt(2 * 29), rel=0.1)
    assert w["jump"] > 0.3 and w["jump_follow"] > 0.3
    md = pf.markdown(res)
    assert "On the reference" in md and "gauss 0.1 rad" in md and "gauss 0.3 rad" in md


def test_feasibility(lim):
    q = np.zeros((2, H + 1, 29))
    q[0, 5, 0] = lim.upper[0] + 0.5  # one joint out of range in one frame
    plan = dict(joint_pos=q, root_pos=np.full((2, H + 1, 3), 0.7), root_quat=np.tile([1.0, 0, 0, 0], (2, H + 1, 1)))
    f = fc.feasibility(plan, 50.0, lim)
    assert f["outside_joint"] == pytest.approx(1 / (2 * H * 29)) and f["frames_outside"] == pytest.approx(1 / 20)
    assert f["speed_ratio_max"] == pytest.approx((lim.upper[0] + 0.5) * 50 / lim.velocity[0])
    assert f["height_min"] == pytest.approx(0.7) and f["height_outside"] == 0.0


def test_rollout_states_block(clips, lim):
    """Off-reference rollout states (as collected by eval.plan_states) feed the same measures."""
    rng = np.random.default_rng(0)
    n = 8
    t = rng.integers(0, 50, n)
    rows = np.stack([clips[0].win[i] for i in t])
    u = WIN.unpack(rows)
    q0 = np.concatenate([u["root_pos"], u["root_quat"], u["joint_pos"] + 0.2], axis=1)
    r = dict(clip=np.zeros(n, np.int64), t=t, kind=np.array(["push"] * 4 + ["fall"] * 4), qpos0=q0, qpos2=q0)
    res = _probe(fc.oracle_planner, clips, lim, rollout=r)
    assert {"rollout push", "rollout fall"} <= set(res["off_ref"])
    s = res["off_ref"]["rollout push"]["summary"]
    assert s["n"] == 4 and s["err0"] == pytest.approx(0.2 * np.sqrt(29), rel=1e-4) and s["err10"] < 1e-6


def test_generator_planner_runs_the_real_path(clips, lim, tmp_path):
    """An untrained smoke generator through GeneratorPlanner (shapes, frame 0 = the start state)."""
    from eval import policy

    path = policy.export_untrained_generator(tmp_path / "gen")
    gen = policy.load_generator(path, {"noise_scale": 0.0})
    planner = fc.GeneratorPlanner(gen, chunk=8)
    starts = fc.sample_on_ref(clips, H, H, 3, np.random.default_rng(0))
    p = planner(starts, 0)
    assert p["joint_pos"].shape == (9, H + 1, 29) and p["root_quat"].shape == (9, H + 1, 4)
    np.testing.assert_allclose(p["joint_pos"][:, 0], starts.state["joint_pos"], atol=1e-4)
    np.testing.assert_array_equal(planner(starts, 5)["joint_pos"], p["joint_pos"])  # deterministic
    assert robot.NUM_JOINTS == 29 and dataclasses.is_dataclass(starts)
