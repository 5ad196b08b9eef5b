"""PPO's math (train/ppo_math.py through train.ppo): GAE against a numpy loop, the Gaussian's log-prob,
entropy and KL, the clipped losses and their masks, the adaptive learning-rate rule, and the observation
normalizer (heracles_jax/normalizer.py) against numpy. The training-loop tests are in test_ppo.py."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from heracles_jax import normalizer as N
from train import ppo
from train.toy_env import ToyActor, ToyCritic

CFG = dataclasses.replace(ppo.PPOConfig.smoke(), num_envs=64)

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
