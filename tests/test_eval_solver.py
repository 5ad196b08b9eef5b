"""The evaluators' solver budget (`--solver I,LS`, method options solver_iterations / ls_iterations): it
reaches the simulators of both evaluators (CPU MuJoCo and MJX), trackers loaded with another budget are not
shared with the default one, and bad values are refused with a message naming them."""

import pytest

from envs.tracking import TrackingEnv
from eval import mjx_rollout, policy, sim2sim
from eval.rollout import Runner
from heracles_jax import robot


@pytest.fixture(scope="module")
def tracker_path(tmp_path_factory):
    return policy.export_untrained_tracker(tmp_path_factory.mktemp("solver") / "trk")


def test_load_mj_model_sets_the_newton_budget():
    m = robot.load_mj_model()
    assert (m.opt.iterations, m.opt.ls_iterations) == (3, 5)  # the model file's training budget
    m = robot.load_mj_model(solver=(10, 20))
    assert (m.opt.iterations, m.opt.ls_iterations) == (10, 20)
    for bad in [(10,), (0, 5), (3.5, 5), (True, 5)]:
        with pytest.raises(ValueError, match="two integers >= 1"):
            robot.load_mj_model(solver=bad)
    assert robot.parse_solver("10,20") == (10, 20)  # the --solver text of the trainers and evaluators
    for bad, msg in (("10", "two integers >= 1"), ("10,0", "two integers >= 1"), ("a,b", "expected I,LS")):
        with pytest.raises(ValueError, match=msg):
            robot.parse_solver(bad)


def test_solver_reaches_both_evaluators_simulators(tracker_path):
    trk = policy.load_tracker(tracker_path, solver=(10, 20))
    assert trk.env_cfg.solver == (10, 20) and policy.load_tracker(tracker_path).env_cfg.solver == ()
    cpu = Runner(trk).model  # the CPU evaluator's MjModel (nothing compiled)
    assert (cpu.opt.iterations, cpu.opt.ls_iterations) == (10, 20)
    env = TrackingEnv(mjx_rollout.eval_env_config(trk.env_cfg), 2)  # the MJX evaluator's env
    assert (env.mj_model.opt.iterations, env.mx.opt.iterations, env.mx.opt.ls_iterations) == (10, 10, 20)


def test_solver_method_options_and_flag(tracker_path):
    spec = policy.parse_method(f"iFSQ it10={tracker_path}@solver_iterations=10,ls_iterations=20")
    assert spec.solver() == (10, 20) and not spec.heracles
    plain = policy.parse_method(f"iFSQ={tracker_path}")
    assert plain.solver() == () and policy.tracker_key(plain) != policy.tracker_key(spec)
    assert plain.with_solver((10, 20)).solver() == (10, 20) and spec.with_solver(()).solver() == ()
    with pytest.raises(ValueError, match="together"):
        policy.parse_method("a=t@solver_iterations=10")
    with pytest.raises(ValueError, match="not an integer >= 1"):
        policy.parse_method("a=t@solver_iterations=0,ls_iterations=5")
    with pytest.raises(ValueError, match="generator options given without a generator"):
        policy.parse_method("a=t@solver_iterations=10,ls_iterations=20,t_start=0.3")
    args = sim2sim.build_parser().parse_args(["--method", f"a={tracker_path}", "--solver", "10,20"])
    (m,), _ = sim2sim.given_methods(args)
    assert m.solver() == (10, 20)
    for bad in ("10", "10,0", "a,b"):
        with pytest.raises(SystemExit):
            sim2sim.build_parser().parse_args(["--solver", bad])
