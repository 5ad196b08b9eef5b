"""CPU-vs-MJX agreement of the evaluator (issue #16): eval.mjx_eval (batched MJX envs) and eval.rollout (CPU
MuJoCo) on the same synthetic windows, seeds, pushes and the shipped tracker give the same per-window CR
within a tolerance and set CR within 2 points (Heracles: tests/test_mjx_eval_heracles.py). Windows are
cut to 3 s and the early stop shortened to 0.5 s so pushes (PUSH m/s every 1 s, PUSH_REPEATS directions per
window) make some episodes stop. A window near its fall threshold can flip either way under float32-vs-
float64 drift (chaos, not bias: see the README's agreement section), so a few windows may differ more.
One compiled MJX program (reset + chunk) for the whole module."""

import dataclasses
import os
import pathlib

import mujoco
import numpy as np
import pytest

from eval import mjx_agreement, mjx_eval, mjx_rollout
from eval.policy import MethodSpec, load_tracker
from eval.rollout import RolloutConfig, Runner
from eval.sets import PushConfig, build_sets, stable_seed
from heracles_jax import metrics
from heracles_jax.motion import default_library
from heracles_jax.robot import REPO_ROOT

pytestmark = pytest.mark.slow
ROOT = pathlib.Path(__file__).resolve().parents[1]
TRACKER = str(ROOT / "checkpoints" / "tracker" / "policy.msgpack")
FRAMES = 150
PUSH, PUSH_REPEATS = 2.5, 4  # strong enough that the shipped tracker falls in some windows
CFG = mjx_eval.MJXEvalConfig(fall_seconds=0.5, push_sweep=(PUSH,), push_interval=1.0, push_repeats=PUSH_REPEATS)
WINDOW_TOL = 0.10  # per-window CR (fraction)
WINDOW_FLIPS = 0.15  # share of windows (at least 1 per group) allowed beyond WINDOW_TOL, or falling in one only
SET_TOL = 0.02  # set CR without pushes: 2 points (issue #16)
PUSHED_SET_TOL = 0.05  # under pushes a 3 s window either falls or not: 24 windows, a flip moves CR ~1 point
NUDGE, FLOOR_DRAWS = 1e-3, 2  # rad: the chaos floor's perturbation of every joint of the first state, draws


def short_sets(names=("full", "discretized")) -> dict:
    """The synthetic corpus' evaluation sets, every window cut to its first FRAMES frames."""
    lib, meta = default_library()
    full = build_sets(lib, meta, list(names))
    return {k: [dataclasses.replace(c, frames=c.frames[:FRAMES], win=c.win[:FRAMES]) for c in v]
            for k, v in full.items()}


@pytest.fixture(scope="module")
def sets():
    return short_sets()


@pytest.fixture(scope="module")
def tracker():
    return load_tracker(TRACKER)


def _cpu(runner: Runner, jobs) -> list[dict]:
    out = []
    for j in jobs:
        cfg = RolloutConfig(fall_seconds=CFG.fall_seconds, push=PushConfig(j.push, CFG.push_interval))
        r = runner.run(j.clip, cfg, seed=j.seed)
        out.append(dict(r, set=j.set_name, push=j.push, method="m", repeat=j.repeat))
    return out


def _mjx(sets, tracker, generator=None, num_envs=None) -> tuple[list, list[dict]]:
    jobs = mjx_eval.make_jobs(sets, CFG)
    runner = mjx_rollout.BatchRunner(tracker, num_envs or len(jobs), "jax", generator)
    res, _ = mjx_eval.evaluate_method(MethodSpec("m", TRACKER), sets, jobs, CFG, runner=runner,
                                      keep_arrays=True, log=lambda *a: None)
    return jobs, res


class NudgedRunner(Runner):
    """The CPU evaluator with every joint of each episode's first state moved by N(0, NUDGE) rad (one stream
    seeded with `draw` over the jobs in order): CPU against it is the chaos floor of a comparison."""

    def __init__(self, *args, draw: int = 0, **kwargs):
        super().__init__(*args, **kwargs)
        self._rng = np.random.default_rng(draw)

    def _start(self, clip, init_qpos):
        super()._start(clip, init_qpos)
        self.data.qpos[7:] += self._rng.normal(0.0, NUDGE, self.data.qpos[7:].shape)
        mujoco.mj_forward(self.model, self.data)


@pytest.fixture(scope="module")
def tracker_runs(sets, tracker):
    jobs, mjx = _mjx(sets, tracker)
    return jobs, mjx, _cpu(Runner(tracker), jobs)


def chaos_floor(cpu, make_runner, jobs, draws: int = FLOOR_DRAWS) -> dict:
    """The pushed jobs' chaos floor, keyed by (set, push): the largest fall flips and mean per-window |Δ| of
    CPU against `draws` nudged CPU runs (`make_runner(draw)` a NudgedRunner)."""
    pushed, floor = [j for j in jobs if j.push], {}
    for d in range(draws):
        rows = mjx_agreement.compare(cpu, _cpu(make_runner(d), pushed), window_tol=100 * WINDOW_TOL)
        print(f"chaos floor, draw {d} (CPU vs CPU, joints nudged by N(0, {NUDGE:g}) rad):\n"
              + mjx_agreement.table(rows, 100 * WINDOW_TOL))
        for r in rows:
            f = floor.setdefault((r["set"], r["push"]), dict(fall_flips=0, window_mean_abs=0.0))
            f["fall_flips"] = max(f["fall_flips"], r["fall_flips"])
            f["window_mean_abs"] = max(f["window_mean_abs"], r["window_mean_abs"])
    return floor


def check_rows(rows, floor):
    """Set CR within SET_TOL (PUSHED_SET_TOL under pushes). Without pushes the loops are the same and at most
    WINDOW_FLIPS of the windows may differ by more than WINDOW_TOL. Under pushes a window is a bifurcation
    and the fall's moment moves by tenths of a second with any drift, so a window's CR differs by 10-40 points
    when one simulator falls: how many do depends on the tracker (how many windows sit near their fall
    threshold), not only on the evaluators. The pushed rows are therefore held to the CPU's own chaos floor
    (`chaos_floor`): at most max(WINDOW_FLIPS of the windows, its flips + 3) windows falling in one simulator
    only, and a mean per-window |Δ| under max(WINDOW_TOL / 2, its mean + 3 points). Measured 2026-12-22 with
    the 3,690 tracker, 24 windows, one draw each: Heracles CPU vs MJX 7 flips, mean |Δ| 7.1; its floor 2-5
    flips, 3.4-7.2 at 1e-6 and 1e-4 rad (12 draws), 4-5 and 4.0-6.1 at 1e-3 (6), 1-6 and 5.5-8.9 at 1e-2 (4);
    the tracker alone 1 and 2.9 against 0-3 and 2.1-4.4. Decorrelated pushes fail it: CPU against CPU with
    the pushes' directions redrawn flips 11-17 windows, mean |Δ| 22.6-33.7, set CR only -3.5 to -9.3."""
    for r in rows:
        bound = max(1, int(WINDOW_FLIPS * r["windows"]))
        assert abs(r["delta"]) <= 100 * (PUSHED_SET_TOL if r["push"] else SET_TOL), r
        if r["push"]:
            f = floor[(r["set"], r["push"])]
            assert r["fall_flips"] <= max(bound, f["fall_flips"] + 3), (r, f)
            assert r["window_mean_abs"] <= max(100 * WINDOW_TOL / 2, f["window_mean_abs"] + 3), (r, f)
        else:
            assert r["windows_over_tol"] <= bound, r


def _check_agreement(cpu, mjx, floor):
    rows = mjx_agreement.compare(cpu, mjx, window_tol=100 * WINDOW_TOL)
    print("\n" + mjx_agreement.table(rows, 100 * WINDOW_TOL))
    check_rows(rows, floor)
    return rows


def test_tracker_cr_agrees(tracker_runs, tracker):
    jobs, mjx, cpu = tracker_runs
    rows = _check_agreement(cpu, mjx, chaos_floor(cpu, lambda d: NudgedRunner(tracker, draw=d), jobs))
    assert {(r["set"], r["push"]) for r in rows} == {("full", 0.0), ("discretized", 0.0), ("full", PUSH)}
    pushed = next(r for r in rows if r["push"] == PUSH)
    assert pushed["windows"] == PUSH_REPEATS * 6
    assert pushed["cr_cpu"] < 95 and pushed["stopped_cpu"] > 0  # the pushes matter: some episodes stop


def test_tracker_frames_and_stops_agree(tracker_runs):
    jobs, mjx, cpu = tracker_runs
    mine = mjx
    for a, b in zip(cpu, mine):
        assert (a["clip"], a["set"], a["push"], a["repeat"]) == (b["clip"], b["set"], b["push"], b["repeat"])
        assert a["frames"] == b["frames"]  # the window
        if a["simulated"] == b["simulated"]:  # a window that stops at another frame has fewer pushes left
            assert a["pushes"] == b["pushes"]
        ea, eb = a["errors"][:25], b["errors"][:25]  # the first 0.5 s: the same trajectory up to the drift
        np.testing.assert_allclose(ea[:, :3], eb[:, :3], atol=0.06, err_msg=a["clip"])
        np.testing.assert_array_equal(ea[:, 4], eb[:, 4])
    same_stop = np.mean([a["stopped"] == b["stopped"] for a, b in zip(cpu, mine)])
    assert same_stop >= 0.8


def test_push_repeats_draw_new_directions(tracker_runs, sets):
    jobs, mjx, _ = tracker_runs
    reps = [j for j in jobs if j.repeat == 1]
    assert len(reps) == len(sets["full"])
    j = reps[0]
    assert j.seed == stable_seed(CFG.seed, "full", j.clip.name, PUSH, 1)
    k0 = PushConfig(PUSH, 1.0).kicks(FRAMES, 0.02, stable_seed(CFG.seed, "full", j.clip.name, PUSH))
    k1 = PushConfig(PUSH, 1.0).kicks(FRAMES, 0.02, j.seed)
    assert sorted(k0) == sorted(k1) == [50, 100] and not np.allclose(k0[50], k1[50])
    agg = metrics.aggregate([r for r in mjx if r["push"] == PUSH])
    assert agg["clips"] == PUSH_REPEATS * len(sets["full"])


def test_report_after_each_method(tracker_runs, sets, tmp_path):
    """A run cut short keeps what it finished: the report of the first of two methods says it is partial;
    the full one has both rows and no such note."""
    import json

    jobs, mjx, _ = tracker_runs
    args = mjx_eval.build_parser().parse_args(
        ["--envs", str(len(jobs)), "--push-repeats", str(PUSH_REPEATS), "--push-interval", "1.0",
         "--fall-seconds", "0.5", "--hold-seconds", "0.0", "--out", str(tmp_path)])
    methods = [MethodSpec("a", TRACKER), MethodSpec("b", TRACKER)]
    run = mjx_eval.RunInfo(args, jobs, sets, "test", "synthetic", methods, 0.0, (PUSH,))
    mjx = [{k: v for k, v in r.items() if k != "errors"} for r in mjx]
    a = [dict(r, method="a") for r in mjx]
    paths = mjx_eval._write(run, a, ["a"], "a", {}, 1.0)
    md, meta = paths["md"].read_text(), json.loads(paths["json"].read_text())["meta"]
    assert "Partial: 1 of 2 methods" in md and meta["methods_done"] == ["a"]
    paths = mjx_eval._write(run, a + [dict(r, method="b") for r in mjx], ["a", "b"], "a", {}, 2.0)
    md = paths["md"].read_text()
    assert "Partial" not in md and "| b " in md


# ---------------------------------------------------------------------------------------------------------
# no compile


def test_stop_frames_rule():
    """The CPU evaluator's rule: stop after frame f with > fall_frames consecutive failures (f + 1 simulated),
    a non-finite frame u ends the rollout before it, frames past a window's length are ignored."""
    T, n = 12, 4
    c = np.ones((T, n), bool)
    c[3:, 0] = False  # env 0 fails from frame 3: run > 2 at frame 5 -> 6 simulated
    c[3:5, 1] = False  # env 1: a short failure only
    nf = np.zeros((T, n))
    nf[4, 2] = 1  # env 2: unstable at frame 4 -> 4 simulated
    c[8:, 3] = False  # env 3: fails after its 8-frame window
    sim, stopped, unstable, decided = mjx_rollout.stop_frames(c, nf, np.array([12, 12, 12, 8]), 7, 2)
    assert sim.tolist() == [6, 12, 4, 8]
    assert stopped.tolist() == [True, False, True, False]
    assert unstable.tolist() == [False, False, True, False]
    assert decided.tolist() == [True, False, True, False]


def test_seeds_match_cpu_jobs(sets):
    from eval import sim2sim

    m = MethodSpec("m", TRACKER)
    cpu = sim2sim.make_jobs([m], sets, RolloutConfig(), [PUSH], "full", 1.0, CFG.seed)
    mine = mjx_eval.make_jobs(sets, CFG)
    key = lambda j: (j.set_name, j.clip.name, j.rollout.push.magnitude)  # noqa: E731
    assert {key(j): j.seed for j in cpu} == {(j.set_name, j.clip.name, j.push): j.seed for j in mine
                                             if not j.repeat}


def test_env_config_and_impl_route(tracker):
    cfg = mjx_rollout.eval_env_config(tracker.env_cfg, "warp")
    assert cfg.impl == "warp" and not cfg.randomization.enabled and cfg.noise.scale == 0.0
    assert cfg.termination.root_height == float("inf") and cfg.max_episode_steps >= 2**30
    from heracles_jax import mjx_warp

    if not mjx_warp.warp_available():
        with pytest.raises(mjx_warp.WarpUnavailableError):
            mjx_rollout.BatchRunner(tracker, 2, "warp")


def test_cli_bad_input():
    with pytest.raises(SystemExit):
        mjx_eval.main(["--envs", "0", "--method", f"m={TRACKER}", "--quiet"])


def test_gated_row_builds_a_gated_batch_runner(tracker):
    # the "Heracles gated" row of a checkpoints folder reaches BatchRunner as its (height, tilt) gate, which
    # its replan passes to loop.planned_buffer (tested with the gate in tests/test_eval_heracles.py); the
    # always-on row has none; one threshold alone leaves the other at inf (never trips). Construction only:
    # nothing is compiled here.
    from eval import policy, sim2sim

    rows = {m.name: m for m in sim2sim.default_methods(ROOT / "checkpoints")}
    trackers = {str(policy.tracker_file(rows["Heracles"].tracker).resolve()): tracker}
    small = dataclasses.replace(CFG, num_envs=4)
    gated = mjx_eval._runner(rows["Heracles gated"], small, trackers)
    assert gated.generator is not None and gated.gate == tuple(v for _, v in sim2sim.GATE) == (0.1, 0.3)
    assert mjx_eval._runner(rows["Heracles"], small, trackers).gate is None
    tilt = dataclasses.replace(rows["Heracles"], options=(("gate_tilt", 0.2),))
    assert mjx_eval._runner(tilt, small, trackers).gate == (float("inf"), 0.2)
    assert len(trackers) == 1  # the tracker is loaded once and shared by the rows


def test_the_gpu_evaluator_leaves_the_platform_to_jax_and_the_cpu_one_picks_the_host():
    """eval.mjx_eval must run where JAX puts it (the GPU on the GPU machine): neither it nor the modules it
    imports may set JAX_PLATFORMS (it did, through a module-level default, and the GPU push sweep ran MJX-warp
    on the host until it timed out); `eval.sim2sim`'s own CLI still picks the CPU."""
    import subprocess
    import sys

    probe = (
        "import os\n"
        "from eval import mjx_eval, sim2sim\n"
        "a = mjx_eval.build_parser().parse_args(['--method', 'iFSQ=checkpoints/tracker/policy.msgpack'])\n"
        "mjx_eval._methods(a)\n"
        "print('mjx', os.environ.get('JAX_PLATFORMS'))\n"
        "try:\n"
        "    sim2sim.main(['--help'])\n"
        "except SystemExit:\n"
        "    pass\n"
        "print('sim2sim', os.environ.get('JAX_PLATFORMS'))\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "JAX_PLATFORMS"}
    env["HERACLES_XLA_CPU_POOL"] = "0"  # as on a GPU machine: nothing initializes a backend on import
    out = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, text=True, timeout=120,
                         cwd=str(REPO_ROOT))
    assert out.returncode == 0, out.stderr[-2000:]
    lines = [ln for ln in out.stdout.splitlines() if ln.startswith(("mjx", "sim2sim"))]
    assert lines[0] == "mjx None", out.stdout
    assert lines[-1] == "sim2sim cpu", out.stdout
