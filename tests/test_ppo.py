"""PPO trainer (train/ppo.py) on the toy env: learning, exact resume, learner state, devices (math: test_ppo_math.py).

One smoke-sized trainer is compiled once per session and shared by the learning and resume tests; the
multi-device test runs in a subprocess with 2 forced host devices.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from heracles_jax import checkpoint
from heracles_jax import normalizer as N
from heracles_jax import sampler as sampler_lib
from train import ppo
from train.toy_env import PointMassConfig, PointMassEnv, ToyActor, ToyCritic

ROOT = pathlib.Path(__file__).resolve().parents[1]
CFG = dataclasses.replace(ppo.PPOConfig.smoke(), num_envs=64)
SAMPLER = sampler_lib.SamplerConfig.smoke()
TRAIN_ITERS = 150
RANDOM_SCORE_MAX = 0.35  # measured: the initial (random) policy scores 0.20-0.26 on the toy task
SOLVED_SCORE = 0.70  # measured: ~0.80-0.84 after 150 iterations (optimum ~0.87 for this std)


def make_fns():
    env = PointMassEnv(PointMassConfig(num_envs=CFG.num_envs))
    return ppo.make_train_fns(env, ToyActor(), ToyCritic(), CFG, sampler_cfg=SAMPLER)


@pytest.fixture(scope="session")
def train_fns():
    return make_fns()


# ------------------------------------------------------------------------------------------ training


@pytest.fixture(scope="session")
def trained(train_fns):
    init_fn, it_fn = train_fns
    ts = init_fn(jax.random.PRNGKey(0))
    history = []
    for _ in range(TRAIN_ITERS):
        ts, m = it_fn(ts)
        history.append(m)
    return ts, jax.device_get(history)


def test_ppo_solves_toy_task(trained):
    ts, hist = trained
    first = float(hist[0]["episode/score"])
    last = np.nanmean([float(h["episode/score"]) for h in hist[-10:]])
    assert first < RANDOM_SCORE_MAX, first
    assert last > SOLVED_SCORE, (first, last)
    assert int(ts.iteration) == TRAIN_ITERS and ts.env_steps == TRAIN_ITERS * CFG.num_envs * CFG.rollout_len
    h = hist[-1]
    keys = ("loss/value", "loss/policy", "loss/entropy", "kl", "lr/actor", "grad_norm/actor",
            "sampler/entropy")
    for k in keys:
        assert np.isfinite(h[k]), k
    # before the first SGD step the update's forward pass reproduces the rollout's policy exactly
    kl_first = [float(x["kl/first_minibatch"]) for x in hist]
    assert max(abs(k) for k in kl_first) < 1e-6, kl_first[:5]
    assert all(float(x["clip_fraction/first_minibatch"]) == 0.0 for x in hist)
    assert h["sampler/hardest_bins"].shape == (SAMPLER.top_k,)
    # the sampler learned the difficulty ordering (far starts = high bins are harder) from the episodes
    diff = np.asarray(ts.sampler.difficulty)
    assert diff[-2:].mean() > diff[:2].mean() + 0.1, diff
    probs = np.asarray(sampler_lib.probabilities(ts.sampler, SAMPLER))
    assert probs[-1] > probs[0]
    assert float(h["sampler/entropy"]) < np.log(PointMassConfig().num_bins)
    # the normalizer saw every rollout sample
    assert float(ts.normalizer.count) == TRAIN_ITERS * CFG.num_envs * CFG.rollout_len
    # deploy-time policy: the actor mean on the normalized obs, or a sample around it
    policy = jax.jit(ppo.make_policy_fn(ToyActor(), CFG.normalizer_config))
    obs = jax.device_get(ts.env_state.obs)
    expected = ToyActor().apply(ts.actor_params, N.normalize(ts.normalizer, obs, CFG.normalizer_config))[0]
    np.testing.assert_allclose(policy(ts.actor_params, ts.normalizer, obs), expected, rtol=1e-5, atol=1e-6)
    sample = policy(ts.actor_params, ts.normalizer, obs, jax.random.PRNGKey(0))
    assert sample.shape == expected.shape and not np.allclose(sample, expected)


def test_resume_equals_uninterrupted(train_fns, tmp_path):
    init_fn, it_fn = train_fns
    n, m = 3, 3
    ts = init_fn(jax.random.PRNGKey(7))
    for _ in range(n + m):
        ts, metrics_full = it_fn(ts)
    full = jax.device_get(ts)

    ts = init_fn(jax.random.PRNGKey(7))
    for _ in range(n):
        ts, _ = it_fn(ts)
    cfg_json = {"ppo": CFG, "sampler": SAMPLER}
    checkpoint.save(tmp_path, n, ts, cfg_json)
    del ts

    init2, it2 = make_fns()  # fresh functions, as in a new process
    target = init2(jax.random.PRNGKey(123))
    assert checkpoint.latest_step(tmp_path) == n
    ts2 = checkpoint.restore(tmp_path, target, config=cfg_json)
    assert int(ts2.iteration) == n
    for _ in range(m):
        ts2, metrics_res = it2(ts2)
    resumed = jax.device_get(ts2)
    leaves_full = jax.tree_util.tree_flatten_with_path(full)[0]
    leaves_res = jax.tree.leaves(resumed)
    assert len(leaves_full) == len(leaves_res)
    for (path, a), b in zip(leaves_full, leaves_res):
        np.testing.assert_array_equal(a, b, err_msg=jax.tree_util.keystr(path))
    for k in metrics_full:
        np.testing.assert_array_equal(jax.device_get(metrics_full[k]), jax.device_get(metrics_res[k]),
                                      err_msg=k)


def test_config_errors():
    env = PointMassEnv(PointMassConfig(num_envs=32))
    with pytest.raises(ValueError, match="env.num_envs = 32"):
        ppo.make_train_fns(env, ToyActor(), ToyCritic(), CFG)
    bad = dataclasses.replace(CFG, num_envs=32, num_minibatches=7)
    with pytest.raises(ValueError, match="divisible by num_minibatches = 7"):
        ppo.make_train_fns(env, ToyActor(), ToyCritic(), bad)
    with pytest.raises(ValueError, match="unknown PPOConfig preset"):
        ppo.PPOConfig.preset("huge")
    assert ppo.PPOConfig.paper().num_envs == 16384 and ppo.PPOConfig.paper().rollout_len == 24


# ------------------------------------------------------------------------------------------ multi-device

_MULTI_DEVICE_SCRIPT = r"""
import dataclasses, json, sys
import jax, numpy as np
jax.config.update("jax_compilation_cache_dir", sys.argv[1])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
from heracles_jax import sampler as sampler_lib
from train import ppo
from train.toy_env import PointMassConfig, PointMassEnv, ToyActor, ToyCritic
out = {"devices": len(jax.devices())}
cfg = dataclasses.replace(ppo.PPOConfig.smoke(), num_envs=64, num_minibatches=1, num_epochs=4)
scfg = sampler_lib.SamplerConfig.smoke()
env = PointMassEnv(PointMassConfig(num_envs=64))
try:
    ppo.make_train_fns(PointMassEnv(PointMassConfig(num_envs=63)), ToyActor(), ToyCritic(),
                       dataclasses.replace(cfg, num_envs=63))
except ValueError as e:
    out["indivisible_error"] = str(e)
runs = {}
for nd, iters in ((1, 4), (2, 120)):
    init_fn, it_fn = ppo.make_train_fns(env, ToyActor(), ToyCritic(), cfg, sampler_cfg=scfg,
                                        devices=jax.devices()[:nd])
    ts = init_fn(jax.random.PRNGKey(0))
    hist = []
    for i in range(iters):
        ts, m = it_fn(ts)
        hist.append(jax.device_get(m))
        if i == 3:
            runs[nd] = (jax.device_get(ts), hist[-1])
    if nd == 2:
        out["env_shards"] = len({s.device for s in ts.env_state.obs["state"].addressable_shards})
        out["env_shard_rows"] = [int(s.data.shape[0]) for s in ts.env_state.obs["state"].addressable_shards]
        # replicated leaves must hold identical values on both devices
        out["replicas_equal"] = all(
            all(np.array_equal(np.asarray(x.addressable_shards[0].data), np.asarray(s.data))
                for s in x.addressable_shards)
            for x in jax.tree.leaves((ts.actor_params, ts.critic_params, ts.normalizer, ts.sampler,
                                      ts.actor_opt_state, ts.lr_factor))
        )
        out["score_first"] = float(hist[0]["episode/score"])
        out["score_last"] = float(np.nanmean([h["episode/score"] for h in hist[-10:]]))
(a, ma), (b, mb) = runs[1], runs[2]
out["max_leaf_diff"] = max(
    float(np.max(np.abs(np.asarray(x, np.float64) - np.asarray(y, np.float64)), initial=0.0))
    for x, y in zip(jax.tree.leaves((a.actor_params, a.critic_params, a.normalizer.mean, a.sampler)),
                    jax.tree.leaves((b.actor_params, b.critic_params, b.normalizer.mean, b.sampler)))
)
out["m2_rel_diff"] = max(
    float(np.max(np.abs(np.asarray(a.normalizer.m2[k]) / np.asarray(b.normalizer.m2[k]) - 1.0)))
    for k in a.normalizer.m2
)
out["counts"] = [float(a.normalizer.count), float(b.normalizer.count)]
out["metrics_1"] = {k: float(ma[k]) for k in ("grad_norm/actor", "grad_norm/critic", "kl", "loss/value")}
out["metrics_2"] = {k: float(mb[k]) for k in ("grad_norm/actor", "grad_norm/critic", "kl", "loss/value")}
print("RESULT " + json.dumps(out))
"""


def test_two_devices_match_one_device_and_learn():
    flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=2".strip()
    env = dict(os.environ, XLA_FLAGS=flags, JAX_PLATFORMS="cpu")  # the suite's flags (conftest) and 2 devices
    proc = subprocess.run(
        [sys.executable, "-c", _MULTI_DEVICE_SCRIPT, jax.config.jax_compilation_cache_dir],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=300,
    )
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    assert proc.returncode == 0 and lines, proc.stderr[-4000:]
    out = json.loads(lines[-1][len("RESULT "):])
    assert out["devices"] == 2
    assert "divisible by the number of devices (2)" in out["indivisible_error"]
    assert out["env_shards"] == 2 and out["env_shard_rows"] == [32, 32]
    assert out["replicas_equal"]
    # same rollouts and the same global-mean gradients: 1-device and 2-device runs agree after 4
    # iterations up to float summation order (a missing or doubled psum of the gradients, of the
    # normalizer or sampler statistics would show here or in the gradient-norm metrics)
    assert out["max_leaf_diff"] < 1e-4, out
    assert out["m2_rel_diff"] < 1e-5 and out["counts"][0] == out["counts"][1] == 4 * 64 * 24, out
    for k, v in out["metrics_1"].items():
        np.testing.assert_allclose(out["metrics_2"][k], v, rtol=1e-4, err_msg=k)
    assert out["score_first"] < RANDOM_SCORE_MAX and out["score_last"] > SOLVED_SCORE, out


def test_learner_state_round_trip_into_fresh_envs(train_fns, tmp_path):
    from heracles_jax import tree_file

    init_fn, it_fn = train_fns
    ts = init_fn(jax.random.PRNGKey(5))
    for _ in range(2):
        ts, _ = it_fn(ts)
    saved = jax.device_get(ppo.learner_state(ts))
    paths = tree_file.save_tree(tmp_path, "learner", ppo.learner_state(ts), {"ppo": CFG}, max_part_bytes=4096)
    assert len(paths) > 2 and all(p.stat().st_size <= 4096 for p in paths[:-1])  # split into parts
    fresh = init_fn(jax.random.PRNGKey(9))
    learner, manifest = tree_file.load_tree(tmp_path, "learner", ppo.learner_state(fresh), config={"ppo": CFG})
    ts2 = ppo.with_learner(fresh, learner)
    for (path, a), b in zip(jax.tree_util.tree_flatten_with_path(saved)[0],
                            jax.tree.leaves(jax.device_get(ppo.learner_state(ts2)))):
        np.testing.assert_array_equal(a, b, err_msg=jax.tree_util.keystr(path))
    # envs are the fresh ones, the episode returns restart at 0
    np.testing.assert_array_equal(jax.device_get(ts2.env_state.obs["state"]),
                                  jax.device_get(fresh.env_state.obs["state"]))
    ts2, m = it_fn(ts2)
    assert int(ts2.iteration) == 3 and np.isfinite(float(m["loss/value"]))
    # a config that differs is named; a damaged part is caught
    with pytest.raises(tree_file.TreeFileError, match="ppo.clip_eps"):
        tree_file.load_tree(tmp_path, "learner", ppo.learner_state(fresh),
                            config={"ppo": dataclasses.replace(CFG, clip_eps=0.3)})
    part = tmp_path / manifest["parts"][1]["file"]
    part.write_bytes(b"x" + part.read_bytes()[1:])
    with pytest.raises(tree_file.TreeFileError, match="damaged"):
        tree_file.load_tree(tmp_path, "learner", ppo.learner_state(fresh))


def test_learner_shape_mismatch_is_named(train_fns, tmp_path):
    from heracles_jax import tree_file

    init_fn, _ = train_fns
    ts = init_fn(jax.random.PRNGKey(0))
    learner = ppo.learner_state(ts)
    tree_file.save_tree(tmp_path, "l", learner, {})
    wider = dict(learner, lr_factor=jnp.ones((2,), jnp.float32))
    with pytest.raises(tree_file.TreeFileError, match=r"lr_factor.*saved \(\) float32, current \(2,\)"):
        tree_file.load_tree(tmp_path, "l", wider)
    with pytest.raises(FileNotFoundError, match="no saved nothing"):
        tree_file.load_tree(tmp_path, "nothing", learner)


def test_critic_lr_can_be_decoupled_from_the_kl_factor():
    cfg = dataclasses.replace(CFG, critic_lr_follows_kl=False, kl_target=1e-9)  # factor falls every step
    env = PointMassEnv(PointMassConfig(num_envs=cfg.num_envs))
    init_fn, it_fn = ppo.make_train_fns(env, ToyActor(), ToyCritic(), cfg, sampler_cfg=SAMPLER)
    ts, m = it_fn(init_fn(jax.random.PRNGKey(0)))
    assert float(m["lr/factor"]) < 0.1 and float(m["lr/actor"]) < 0.1 * cfg.actor_lr
    assert float(m["lr/critic"]) == pytest.approx(cfg.critic_lr)
    assert float(ts.critic_opt_state.hyperparams["learning_rate"]) == pytest.approx(cfg.critic_lr)
    assert float(ts.actor_opt_state.hyperparams["learning_rate"]) == pytest.approx(float(m["lr/actor"]))


class _AuxToyActor(ToyActor):
    """ToyActor that also returns its mean as aux, so the auxiliary loss (a per-device mean) has gradients."""

    def __call__(self, obs):
        mean, log_std, _ = super().__call__(obs)
        return mean, log_std, {"mean": mean}


def test_grad_chunks_give_the_same_update():
    # K micro-batches per minibatch sum to the whole minibatch's gradient and metrics (masked sums over the
    # global count, the aux mean scaled by 1/K): one iteration from the same state lands on the same learner
    def aux_loss(aux, obs):
        return jnp.mean(jnp.square(aux["mean"] - 0.3))

    env = PointMassEnv(PointMassConfig(num_envs=CFG.num_envs))
    out = []
    for k in (1, 4):
        cfg = dataclasses.replace(CFG, grad_chunks=k)
        init_fn, it_fn = ppo.make_train_fns(env, _AuxToyActor(), ToyCritic(), cfg, sampler_cfg=SAMPLER,
                                            aux_loss_fn=aux_loss)
        ts, m = it_fn(init_fn(jax.random.PRNGKey(0)))
        out.append(jax.device_get((ppo.learner_state(ts), m)))
    (l1, m1), (l4, m4) = out
    assert float(m1["loss/aux"]) > 1e-3 and float(m1["grad_norm/actor"]) > 0
    for x, y in zip(jax.tree.leaves(l1), jax.tree.leaves(l4), strict=True):
        np.testing.assert_allclose(x, y, rtol=1e-4, atol=1e-6)
    for k in ("loss/total", "loss/aux", "loss/value", "kl", "clip_fraction", "grad_norm/actor", "lr/factor"):
        np.testing.assert_allclose(m1[k], m4[k], rtol=1e-4, atol=1e-7, err_msg=k)
    with pytest.raises(ValueError, match="divisible by grad_chunks = 7"):
        ppo.make_train_fns(env, ToyActor(), ToyCritic(), dataclasses.replace(CFG, grad_chunks=7),
                           sampler_cfg=SAMPLER)
    with pytest.raises(ValueError, match="grad_chunks must be >= 1"):
        dataclasses.replace(CFG, grad_chunks=0)
