"""CPU-vs-MJX agreement of Heracles (tracker + generator, issue #16): eval.mjx_eval's batched loop, with the
generator's plan_one under vmap writing the env's reference buffer every 2 control steps, vs the CPU
evaluator's closed loop (eval.heracles) on the same synthetic windows, seeds and pushes, with the shipped
tracker and generator (setup as tests/test_mjx_eval.py: 3 s windows, 0.5 s early stop, pushes)."""

import pathlib

import numpy as np
import pytest
from test_mjx_eval import PUSH, TRACKER, NudgedRunner, _check_agreement, _cpu, _mjx, chaos_floor, short_sets

from eval import heracles as hz
from eval.policy import load_generator, load_tracker
from eval.rollout import Runner

pytestmark = pytest.mark.slow
GENERATOR = str(pathlib.Path(__file__).resolve().parents[1] / "checkpoints" / "generator")


@pytest.fixture(scope="module")
def heracles_runs():
    tracker, gen = load_tracker(TRACKER), load_generator(GENERATOR)
    jobs, mjx = _mjx(short_sets(["full"]), tracker, gen)
    base = Runner(tracker)
    planner = hz.Planner(gen, base.observer)
    cpu = _cpu(Runner(tracker, planner, share=base), jobs)
    return jobs, mjx, cpu, chaos_floor(cpu, lambda d: NudgedRunner(tracker, planner, share=base, draw=d), jobs)


def test_heracles_cr_agrees(heracles_runs):
    jobs, mjx, cpu, floor = heracles_runs
    rows = _check_agreement(cpu, mjx, floor)
    assert {r["push"] for r in rows} == {0.0, PUSH}
    for a, b in zip(cpu, mjx):
        assert a["replans"] == -(-a["simulated"] // 2) and b["replans"] == -(-b["simulated"] // 2)
        np.testing.assert_allclose(a["errors"][:10, :3], b["errors"][:10, :3], atol=0.06, err_msg=a["clip"])
