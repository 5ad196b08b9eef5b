"""PPO trainer (train/ppo.py), observation normalizer (train/normalizer.py) and the toy env.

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


# ------------------------------------------------------------------------------------------ GAE


def gae_reference(rewards, values, bootstrap, done, trunc, gamma, lam):
    T, B = rewards.shape
    adv = np.zeros((T, B))
    for b in range(B):
        a_next = 0.0
        for t in reversed(range(T)):
            v_next = bootstrap[b] if t == T - 1 else values[t + 1, b]
            if trunc[t, b]:
                a = 0.0  # time-limit step: no bootstrap target is known -> masked out
            elif done[t, b]:
                a = rewards[t, b] - values[t, b]  # termination: no bootstrap, recursion cut
            else:
                a = rewards[t, b] + gamma * v_next - values[t, b] + gamma * lam * a_next
            adv[t, b] = a
            a_next = a
    return adv, adv + values


def test_gae_matches_numpy_loop_with_done_and_truncation():
    rng = np.random.default_rng(0)
    T, B = 9, 5
    rewards = rng.normal(size=(T, B)).astype(np.float32)
    values = rng.normal(size=(T, B)).astype(np.float32)
    bootstrap = rng.normal(size=(B,)).astype(np.float32)
    done = rng.uniform(size=(T, B)) < 0.25
    trunc = done & (rng.uniform(size=(T, B)) < 0.5)
    done[-1, 0], trunc[-1, 0] = True, False  # termination at the last step
    done[-1, 1], trunc[-1, 1] = True, True  # truncation at the last step
    done[3, 2], trunc[3, 2] = True, True
    done[2, 2] = trunc[2, 2] = False  # step before a truncation must bootstrap from V(s_trunc)
    term = done & ~trunc
    adv, ret = ppo.compute_gae(
        jnp.asarray(rewards), jnp.asarray(values), jnp.asarray(bootstrap),
        jnp.asarray(term, jnp.float32), jnp.asarray(trunc, jnp.float32), 0.97, 0.9,
    )
    adv_ref, ret_ref = gae_reference(rewards, values, bootstrap, done, trunc, 0.97, 0.9)
    np.testing.assert_allclose(adv, adv_ref, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(ret, ret_ref, rtol=1e-5, atol=1e-5)
    assert adv_ref[2, 2] == pytest.approx(rewards[2, 2] + 0.97 * values[3, 2] - values[2, 2], rel=1e-6)


# ------------------------------------------------------------------------------------------ Gaussian & loss


def test_gaussian_log_prob_entropy_kl():
    rng = np.random.default_rng(1)
    x, m, m1 = (jnp.asarray(rng.normal(size=(4, 3)), jnp.float32) for _ in range(3))
    ls, ls1 = (jnp.asarray(rng.normal(size=3) * 0.3, jnp.float32) for _ in range(2))
    ref = jnp.sum(jax.scipy.stats.norm.logpdf(x, m, jnp.exp(ls)), axis=-1)
    np.testing.assert_allclose(ppo.gaussian_log_prob(x, m, ls), ref, rtol=1e-5)
    # entropy = −E[log p], KL = E_p[log p − log q] by Monte Carlo
    eps = jax.random.normal(jax.random.PRNGKey(0), (200_000, 3))
    s = m[0] + jnp.exp(ls) * eps
    lp = ppo.gaussian_log_prob(s, m[0], ls)
    np.testing.assert_allclose(ppo.gaussian_entropy(ls), -jnp.mean(lp), rtol=1e-2)
    kl_mc = jnp.mean(lp - ppo.gaussian_log_prob(s, m1[0], ls1))
    np.testing.assert_allclose(ppo.gaussian_kl(m[0], ls, m1[0], ls1), kl_mc, rtol=3e-2)
    np.testing.assert_allclose(ppo.gaussian_kl(m, ls, m, ls), np.zeros(4), atol=1e-6)


def _loss_setup():
    actor, critic = ToyActor(), ToyCritic()
    rng = np.random.default_rng(2)
    n = 16
    obs = {"state": jnp.asarray(rng.normal(size=(n, 4)), jnp.float32), "phase": jnp.zeros((n, 1))}
    ap = jax.jit(actor.init)(jax.random.PRNGKey(0), obs)
    cp = jax.jit(critic.init)(jax.random.PRNGKey(1), obs)
    mean, log_std, _ = jax.jit(actor.apply)(ap, obs)
    log_std = jnp.broadcast_to(log_std, mean.shape)
    action = mean + jnp.asarray(rng.normal(size=mean.shape), jnp.float32)
    values = jax.jit(critic.apply)(cp, obs)
    mask = jnp.ones(n).at[3].set(0.0).at[7].set(0.0)
    batch = dict(
        obs=obs, action=action, log_prob=ppo.gaussian_log_prob(action, mean, log_std), mean=mean,
        log_std=log_std, values=values, advantages=jnp.asarray(rng.normal(size=n), jnp.float32),
        returns=values + jnp.asarray(rng.normal(size=n), jnp.float32), mask=mask,
    )

    def apply_a(p, o):
        mu, s, aux = actor.apply(p, o)
        return mu, jnp.broadcast_to(s, mu.shape), aux

    kw = dict(actor_apply=apply_a, critic_apply=critic.apply, cfg=CFG)
    return ap, cp, batch, kw


@pytest.fixture(scope="module")
def loss_setup():
    ap, cp, batch, kw = _loss_setup()
    loss = jax.jit(lambda a, c, b: ppo.ppo_losses(a, c, b, **kw))
    grad = jax.jit(jax.grad(lambda a, c, b: ppo.ppo_losses(a, c, b, **kw)[0], argnums=(0, 1)))
    return ap, cp, batch, kw, loss, grad


def test_ppo_loss_on_policy_values_and_truncation_mask(loss_setup):
    ap, cp, batch, kw, loss, grad = loss_setup
    total, m = loss(ap, cp, batch)
    mask = np.asarray(batch["mask"])
    adv = np.asarray(batch["advantages"])
    # on-policy: ratio 1 -> policy loss = −masked mean advantage, no clipping, KL 0
    np.testing.assert_allclose(m["loss/policy"], -(adv * mask).sum() / mask.sum(), rtol=1e-5)
    assert float(m["clip_fraction"]) == 0.0 and abs(float(m["kl"])) < 1e-6
    ret, v = np.asarray(batch["returns"]), np.asarray(batch["values"])
    np.testing.assert_allclose(m["loss/value"], (((v - ret) ** 2) * mask).sum() / mask.sum(), rtol=1e-5)
    ent = float(ppo.gaussian_entropy(batch["log_std"][0]))
    expected = m["loss/policy"] - CFG.entropy_coef * ent + CFG.value_loss_coef * m["loss/value"]
    np.testing.assert_allclose(total, expected, rtol=1e-5)
    # masked (truncated) samples do not influence the loss or its gradient
    poisoned = dict(
        batch, advantages=batch["advantages"].at[3].set(1e6), returns=batch["returns"].at[7].set(1e6)
    )
    g1, g2 = grad(ap, cp, batch), grad(ap, cp, poisoned)
    for x, y in zip(jax.tree.leaves(g1), jax.tree.leaves(g2)):
        np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-7)


def test_ppo_loss_clipping_and_aux(loss_setup):
    ap, cp, batch, kw, loss, _ = loss_setup
    # move the behaviour log-probs: ratios far from 1 get clipped where the advantage sign says so
    shifted = dict(batch, log_prob=batch["log_prob"] - 1.0)  # ratio = e > 1.2
    _, m = loss(ap, cp, shifted)
    mask, adv = np.asarray(batch["mask"]), np.asarray(batch["advantages"])
    surrogate = np.minimum(np.e * adv, 1.2 * adv)
    np.testing.assert_allclose(m["loss/policy"], -(surrogate * mask).sum() / mask.sum(), rtol=1e-5)
    np.testing.assert_allclose(m["clip_fraction"], 1.0, rtol=1e-6)
    # aux loss: enters the total with aux_loss_coef and receives gradients through the actor params
    aux_fn = lambda aux, obs: jnp.mean(jnp.square(obs["state"]))  # noqa: E731
    t0, _ = loss(ap, cp, batch)
    t1, m1 = jax.jit(lambda a, c, b: ppo.ppo_losses(a, c, b, aux_loss_fn=aux_fn, **kw))(ap, cp, batch)
    np.testing.assert_allclose(t1 - t0, CFG.aux_loss_coef * m1["loss/aux"], rtol=1e-5)


def test_adaptive_lr_rule():
    cfg = CFG
    f = jnp.asarray(1.0)
    np.testing.assert_allclose(ppo.adapt_lr_factor(f, jnp.asarray(0.03), cfg), 1 / 1.5, rtol=1e-6)
    np.testing.assert_allclose(ppo.adapt_lr_factor(f, jnp.asarray(0.001), cfg), 1.5, rtol=1e-6)
    np.testing.assert_allclose(ppo.adapt_lr_factor(f, jnp.asarray(0.01), cfg), 1.0, rtol=1e-6)
    # clamp: the actor lr stays within [1e-5, 1e-2]
    hi = ppo.adapt_lr_factor(jnp.asarray(4.9), jnp.asarray(0.0001), cfg)
    np.testing.assert_allclose(cfg.actor_lr * hi, 1e-2, rtol=1e-6)
    lo = ppo.adapt_lr_factor(jnp.asarray(0.006), jnp.asarray(1.0), cfg)
    np.testing.assert_allclose(cfg.actor_lr * lo, 1e-5, rtol=1e-6)
    fixed = dataclasses.replace(cfg, kl_target=None)
    assert float(ppo.adapt_lr_factor(f, jnp.asarray(1.0), fixed)) == 1.0


# ------------------------------------------------------------------------------------------ normalizer


def test_normalizer_matches_numpy_and_skips_keys():
    rng = np.random.default_rng(3)
    cfg = N.NormalizerConfig(clip=5.0, skip_keys=("flag",))
    batches = [
        {"a": rng.normal(3.0, 2.0, size=(n, 2, 3)).astype(np.float32), "flag": np.ones((n, 1), np.float32)}
        for n in (5, 17, 1, 40)
    ]
    state = N.init({"a": np.zeros((2, 3)), "flag": np.zeros(1)}, cfg)
    assert "flag" not in state.mean
    x = {"a": jnp.asarray(batches[0]["a"]), "flag": jnp.full((5, 1), 7.0)}
    np.testing.assert_allclose(N.normalize(state, x, cfg)["a"], np.clip(batches[0]["a"], -5, 5), rtol=1e-6)
    upd = jax.jit(N.update)
    for b in batches:
        state = upd(state, b)
    allx = np.concatenate([b["a"] for b in batches])
    assert float(state.count) == allx.shape[0]
    np.testing.assert_allclose(state.mean["a"], allx.mean(0), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(N.variance(state)["a"], allx.var(0), rtol=1e-4)
    out = N.normalize(state, x, cfg)
    np.testing.assert_array_equal(out["flag"], np.full((5, 1), 7.0))  # skipped key untouched
    z = (batches[0]["a"] - allx.mean(0)) / allx.std(0)
    np.testing.assert_allclose(out["a"], np.clip(z, -5, 5), rtol=1e-4, atol=1e-4)
    far = N.normalize(state, {"a": jnp.full((1, 2, 3), 1e3), "flag": jnp.ones((1, 1))}, cfg)
    np.testing.assert_allclose(far["a"], 5.0)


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
