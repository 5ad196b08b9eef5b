"""train/bench_brax.py without training: the device_put_replicated shim (brax #671), the PPO arguments taken
from our PPOConfig, brax networks of our sizes with our normalization conventions, the step budget and the
compile-excluded rate. brax PPO itself is not trained here: its CPU smoke (`python -m train.bench_brax --envs
16 --steps 2000`) compiles for about 2.5 minutes, over this suite's budget for one test (README, Benchmarks)."""

import argparse
import math
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.training.acme import running_statistics as rs

from envs.brax_env import ACTOR_KEYS, BraxTrackingEnv, flatten_obs
from envs.config import EnvConfig
from envs.tracking import TrackingEnv
from eval.policy import export_untrained_tracker
from heracles_jax import networks
from heracles_jax.motion import default_library
from train import bench_brax, bench_brax_eval
from train.ppo_math import PPOConfig


def test_device_put_replicated_shim():
    from brax.training.agents.ppo import train as brax_ppo

    bench_brax.install_device_put_replicated_shim()
    devices = jax.local_devices()[:1]
    out = jax.device_put_replicated({"a": 1.5, "b": jnp.arange(3.0)}, devices)
    assert out["a"].shape == (1,) and out["b"].shape == (1, 3)
    np.testing.assert_array_equal(out["b"][0], [0.0, 1.0, 2.0])
    assert not out["a"].weak_type  # a python scalar in: not weak-typed out (else an evaluation compiles twice)
    assert out["b"].sharding.mesh.axis_names == (brax_ppo._PMAP_AXIS_NAME,)  # the axis brax's pmap returns


def test_ppo_kwargs_follow_our_config():
    p = PPOConfig.gpu()
    kw = bench_brax.brax_ppo_kwargs(p, 16384, 500)
    assert kw["batch_size"] * kw["num_minibatches"] == 16384  # one rollout of all envs per update
    assert (kw["unroll_length"], kw["num_minibatches"], kw["num_updates_per_batch"]) == (24, 4, 5)
    assert (kw["discounting"], kw["gae_lambda"], kw["clipping_epsilon"], kw["clipping_epsilon_value"]) == (
        p.gamma, p.gae_lambda, p.clip_eps, p.clip_eps)
    assert (kw["entropy_cost"], kw["learning_rate"], kw["desired_kl"], kw["max_grad_norm"]) == (
        p.entropy_coef, p.actor_lr, p.kl_target, p.max_grad_norm)
    assert kw["learning_rate_schedule"] == "ADAPTIVE_KL" and kw["vf_loss_coefficient"] == 2.0 * p.value_loss_coef
    with pytest.raises(ValueError, match="multiple of the 4 minibatches"):
        bench_brax.brax_ppo_kwargs(p, 18, 500)


def test_networks_have_our_sizes_and_normalization():
    net, p = networks.TrackerNetConfig.gpu(), PPOConfig()
    obs_size = {"state": (1340,), "privileged_state": (200,)}
    nets = bench_brax.network_factory(net, p)(obs_size, 29, rs.normalize)
    params = nets.policy_network.init(jax.random.PRNGKey(0))
    kernels = [x.shape for x in jax.tree.leaves(params) if x.ndim == 2]
    assert sorted(kernels) == sorted([(1340, 512), (512, 256), (256, 128), (128, 29)])
    assert params["params"]["std_logparam"]["log_value"].shape == (29,)  # learned log std, init 0
    np.testing.assert_array_equal(params["params"]["std_logparam"]["log_value"], net.init_log_std)
    value = nets.value_network.init(jax.random.PRNGKey(1))
    assert sorted(x.shape for x in jax.tree.leaves(value) if x.ndim == 2) == sorted(
        [(200, 512), (512, 256), (256, 128), (128, 1)])
    stats = rs.init_state({"x": jnp.zeros(2)}).replace(std={"x": jnp.array([1e-4, 1.0])})
    pre = bench_brax._our_normalization(rs.normalize, p.obs_std_min, p.obs_clip)
    y = pre({"x": jnp.array([1e-3, 7.0])}, stats)["x"]
    np.testing.assert_allclose(y, [0.1, 5.0], rtol=1e-6)  # std floored at 1e-2, clipped at 5


def test_budget_and_rate():
    assert bench_brax.budget(2000, 16 * 24) == (6, 6)
    assert bench_brax.budget(100_000_000, 16384 * 24) == (255, 5)  # 100.3 M env steps for both trainers
    assert bench_brax.budget(1, 100) == (2, 2)
    rate, compile_s = bench_brax.steady_rate([100, 200, 300], [50.0, 51.0, 52.0])
    assert rate == 100.0 and compile_s == 49.0


def test_curve_kept_across_calls_and_replot(tmp_path):
    """A trainer run in a later call keeps the other trainer's rows; --replot plots them; a foreign csv is one error."""
    rows = [dict(trainer="brax", env_steps=s, episode_return=-90.0 + s / 1e5, episode_length=20.0,
                 episode_score=0.1, wall_s=s / 1e5) for s in (0, 3_145_728)]
    bench_brax.write_curves(tmp_path, rows)
    (tmp_path / "curve.png").unlink()
    back = bench_brax.read_curve(tmp_path)
    assert [r["env_steps"] for r in back] == [0, 3_145_728] and back[1]["episode_return"] == rows[1]["episode_return"]
    bench_brax.main(["--out", str(tmp_path), "--replot"])
    assert (tmp_path / "curve.png").stat().st_size > 1000
    (tmp_path / "curve.csv").write_text("a,b\n1,2\n")
    with pytest.raises(bench_brax.cli.BadInputError, match="curve.csv: not a curve"):
        bench_brax.read_curve(tmp_path)
    assert bench_brax.read_curve(tmp_path / "absent") == []


def test_shared_evaluator_runs_our_policy_on_brax_observations(tmp_path):
    """Our policy in brax's evaluator (train/bench_brax_eval.py) acts on brax's flat 'state' exactly as on its
    own dict observation; sampled actions follow the key; missing final policies are one clear error."""
    lib, _ = default_library()
    env = TrackingEnv(EnvConfig.smoke(), num_envs=4)
    benv = BraxTrackingEnv(env, env.make_params(lib))
    cfg, params, fn = bench_brax_eval.load_ours(export_untrained_tracker(tmp_path / "ours", preset="smoke"))
    obs = {"proprio_hist": jax.random.normal(jax.random.PRNGKey(0), (4, 10, 93)),
           "ref_window": jax.random.normal(jax.random.PRNGKey(1), (4, 10, 41))}
    flat = {"state": jax.vmap(lambda o: flatten_obs(o, ACTOR_KEYS))(obs)}
    make = bench_brax_eval.ours_make_policy(benv, fn)
    mean, _ = make(params, deterministic=True)(flat, jax.random.PRNGKey(2))
    np.testing.assert_allclose(np.asarray(mean), np.asarray(fn(*params, obs)), atol=1e-6)
    s1, _ = make(params)(flat, jax.random.PRNGKey(3))
    s2, _ = make(params)(flat, jax.random.PRNGKey(3))
    np.testing.assert_array_equal(np.asarray(s1), np.asarray(s2))
    np.testing.assert_allclose(np.asarray(s1), np.asarray(fn(*params, obs, jax.random.PRNGKey(3))), atol=1e-6)
    assert float(jnp.abs(s1 - mean).mean()) > 0.1  # exp(init log std) noise
    with pytest.raises(bench_brax.cli.BadInputError, match="brax_params.pkl: missing"):
        bench_brax_eval.main([str(tmp_path)])


def test_policy_flag_gives_both_trainers_one_observation():
    """--policy mlp: our MLP baseline on BM observations, and brax's MLP (same widths) on the same keys; the
    shared evaluator refuses brax parameters trained on another observation with one clear error."""
    a = argparse.Namespace(preset=None, policy="mlp", ours_sampler="adaptive", seed=0, motions=(), envs=16,
                           impl="jax")
    cfg = bench_brax.bench_config(a, "cpu")
    assert cfg.policy == "mlp" and cfg.env.bm_obs and networks.actor_obs_keys(cfg.net.policy) == ("bm",)
    lib, _ = default_library()
    env = TrackingEnv(cfg.env, num_envs=2)
    benv = BraxTrackingEnv(env, env.make_params(lib), actor_keys=networks.actor_obs_keys(cfg.net.policy))
    sizes = benv.observation_size
    obs = jax.eval_shape(benv._reset_one, jax.random.PRNGKey(0))[1]
    assert sizes["state"] == (math.prod(obs["bm"].shape),) != (1340,)  # the BM observation alone, not iFSQ's
    ok = (rs.init_state({k: jnp.zeros(v) for k, v in sizes.items()}), None, None)
    bench_brax_eval.check_brax_inputs(pathlib.Path("p.pkl"), ok, benv)
    bad = (rs.init_state({"state": jnp.zeros(1340), "privileged_state": jnp.zeros(sizes["privileged_state"])}),)
    with pytest.raises(bench_brax.cli.BadInputError, match=r"p.pkl: brax's actor reads a state of shape \(1340,\)"):
        bench_brax_eval.check_brax_inputs(pathlib.Path("p.pkl"), bad, benv)
