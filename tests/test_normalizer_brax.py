"""Our observation normalizer (heracles_jax/normalizer.py) against brax's `training.acme.running_statistics`
on the same batches (a flat rollout batch, a (T, B) one, a ragged one), with the measured differences:
- statistics: equal to float32 rounding (measured: mean and std within 5e-7 relative) on features whose
  std is not tiny against their mean;
- a near-constant feature (mean 0.7, std 1e-3, like a default joint offset or gravity z): brax's first
  Welford update accumulates (x − 0)(x − mean) and loses digits; its std is 4.6e-4 off the float64 value,
  ours (Chan's merge of per-batch centered sums) 4e-7;
- normalize: brax PPO's call floors the std at 1e-6 and does not clip; ours floors at 1e-2 and clips at ±5
  (here up to 45 apart). brax configured as ours (update(std_min_value=1e-2), normalize(max_abs_value=5))
  equals ours to 5e-7.
Why ours stays: the numbers above, and its state (count, mean, m2) is what checkpoints/tracker stores.
"""

import jax.numpy as jnp
import numpy as np
import pytest
from brax.training.acme import running_statistics as rs

from heracles_jax import normalizer as nl

CFG = nl.NormalizerConfig()  # clip 5, std_min 1e-2


def _batch(rng: np.random.Generator, shape: tuple[int, ...]) -> dict[str, jnp.ndarray]:
    a = rng.normal(3.0, 2.0, shape + (4, 3)).astype(np.float32)
    a[..., 0, 0] = 0.7 + rng.normal(0.0, 1e-3, shape)  # the near-constant feature
    b = rng.normal(-50.0, 100.0, shape + (5,)).astype(np.float32)
    return {"a": jnp.asarray(a), "b": jnp.asarray(b)}


@pytest.fixture(scope="module")
def stats():
    rng = np.random.default_rng(0)
    batches = [_batch(rng, (64,)), _batch(rng, (24, 16)), _batch(rng, (37,))]
    ours = nl.init({k: v[0] for k, v in batches[0].items()})
    brax = rs.init_state({k: jnp.zeros(v.shape[1:]) for k, v in batches[0].items()})
    brax_as_ours = brax
    for b in batches:
        ours = nl.update(ours, b)
        brax = rs.update(brax, b)
        brax_as_ours = rs.update(brax_as_ours, b, std_min_value=CFG.std_min)
    x = _batch(rng, (50,))
    x["a"] = x["a"].at[0, 1, 1].set(100.0)  # an outlier: clipped by ours only
    truth = {k: np.concatenate([np.asarray(b[k], np.float64).reshape((-1,) + ours.mean[k].shape) for b in batches])
             for k in ours.mean}
    return dict(ours=ours, brax=brax, brax_as_ours=brax_as_ours, x=x, truth=truth)


def _rel(a, b) -> np.ndarray:
    return np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64)) / np.abs(np.asarray(b, np.float64))


def test_count_mean_and_std_match_brax(stats):
    ours, brax = stats["ours"], stats["brax"]
    assert float(ours.count) == brax.count.lo == 64 + 24 * 16 + 37 and brax.count.hi == 0
    std = {k: np.sqrt(v) for k, v in nl.variance(ours).items()}
    for k in ours.mean:
        well = np.ones(ours.mean[k].shape, bool)
        if k == "a":
            well[0, 0] = False  # the near-constant feature: next test
        np.testing.assert_allclose(ours.mean[k], brax.mean[k], rtol=1e-5, atol=1e-5)
        assert _rel(std[k], brax.std[k])[well].max() < 1e-5  # measured 6.2e-8 ("a"), 3.7e-7 ("b")


def test_near_constant_feature_ours_keeps_the_digits_brax_loses(stats):
    ours, brax, truth = stats["ours"], stats["brax"], stats["truth"]["a"]
    s64 = truth.std(0)[0, 0]
    ours_err = _rel(np.sqrt(nl.variance(ours)["a"][0, 0]), s64)
    brax_err = _rel(brax.std["a"][0, 0], s64)
    assert ours_err < 1e-5  # measured 4.2e-7
    assert 1e-4 < brax_err < 1e-3  # measured 4.6e-4


def test_normalize_conventions(stats):
    ours, x = stats["ours"], stats["x"]
    y = nl.normalize(ours, x, CFG)
    y_ppo = rs.normalize(x, stats["brax"])  # as brax PPO calls it: floor 1e-6, no clip
    y_as_ours = rs.normalize(x, stats["brax_as_ours"], max_abs_value=CFG.clip)
    assert float(jnp.max(jnp.abs(y["a"]))) == CFG.clip
    assert float(jnp.max(jnp.abs(y_ppo["a"]))) > 40.0  # measured 49.7: the outlier unclipped
    assert float(jnp.max(jnp.abs(y_ppo["a"] - y["a"]))) > 40.0  # measured 44.7
    for k in x:
        np.testing.assert_allclose(y_as_ours[k], y[k], atol=1e-5)  # measured 4.8e-7 ("a"), 8.3e-7 ("b")


def test_before_any_update_both_pass_through(stats):
    x = stats["x"]
    fresh = nl.init({k: v[0] for k, v in x.items()})
    brax = rs.init_state({k: jnp.zeros(v.shape[1:]) for k, v in x.items()})
    for k in x:
        np.testing.assert_array_equal(rs.normalize(x, brax)[k], x[k])
        np.testing.assert_array_equal(nl.normalize(fresh, x, CFG)[k], jnp.clip(x[k], -CFG.clip, CFG.clip))
