"""Adaptive bin sampler (heracles_jax.sampler) against a straightforward numpy loop reference."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from heracles_jax import sampler as S

# ------------------------------------------------------------------------------------ numpy reference


def ref_update(F, counts, cfg, bins, scores, mask):
    F = F.copy()
    counts = counts.copy()
    B = len(F)
    sums = [0.0] * B
    n = [0] * B
    for b, s, m in zip(bins, scores, mask):
        if m:
            sums[int(b)] += 1.0 - float(s)
            n[int(b)] += 1
    for b in range(B):
        if n[b] == 0:
            continue
        d = sums[b] / n[b]
        if cfg.init_from_first and counts[b] == 0:
            F[b] = d
        else:
            F[b] = cfg.alpha * d + (1.0 - cfg.alpha) * F[b]
        counts[b] += n[b]
    return F, counts


def ref_probabilities(F, bin_clip, iteration, cfg):
    B = len(F)
    if iteration < cfg.warmup_iterations:
        return np.full(B, 1.0 / B)
    mean = sum(F) / B
    F_hat = [min(f, cfg.cap * mean) for f in F]
    R = cfg.kernel_radius
    offsets = list(range(0, R + 1)) if cfg.kernel_mode == "forward" else list(range(-R, R + 1))
    F_tilde = []
    for b in range(B):
        num = den = 0.0
        for j in offsets:
            src = b + j
            if 0 <= src < B and bin_clip[src] == bin_clip[b]:
                w = cfg.kernel_decay ** abs(j)
                num += w * F_hat[src]
                den += w
        F_tilde.append(num / den)
    total = sum(F_tilde)
    if total <= 0:
        return np.full(B, 1.0 / B)
    return np.array([cfg.eta * f / total + (1.0 - cfg.eta) / B for f in F_tilde])


# ------------------------------------------------------------------------------------ tests

B = 12
CLIPS = np.array([0, 0, 0, 0, 0, 1, 1, 1, 2, 2, 2, 2], np.int32)


@pytest.fixture(scope="module")
def jit_fns():
    def run(state, cfg, bins, scores, mask):
        new = S.update(state, cfg, bins, scores, mask)
        return new, S.probabilities(new, cfg)

    return jax.jit(run, static_argnums=1)


@pytest.mark.parametrize("mode", ["forward", "symmetric"])
def test_matches_numpy_reference_over_iterations(jit_fns, mode):
    cfg = S.SamplerConfig(alpha=0.3, cap=1.5, kernel_decay=0.6, kernel_radius=2, kernel_mode=mode, eta=0.7,
                          warmup_iterations=2, init_difficulty=1.0)
    rng = np.random.default_rng(0)
    state = S.init(B, cfg, CLIPS)
    F = np.full(B, 1.0)
    counts = np.zeros(B, np.int64)
    for it in range(6):
        n = 20
        bins = rng.integers(0, B, n)
        bins[:3] = 4  # several episodes ending in the same bin must be averaged
        scores = rng.uniform(0, 1, n).astype(np.float32)
        mask = rng.uniform(size=n) < 0.6
        mask[:3] = True
        state, p = jit_fns(state, cfg, jnp.asarray(bins), jnp.asarray(scores), jnp.asarray(mask))
        F, counts = ref_update(F, counts, cfg, bins, scores, mask)
        np.testing.assert_allclose(np.asarray(state.difficulty), F, rtol=1e-5, atol=1e-6)
        np.testing.assert_array_equal(np.asarray(state.counts), counts)
        assert int(state.iteration) == it + 1
        p_ref = ref_probabilities(F, CLIPS, it + 1, cfg)
        np.testing.assert_allclose(np.asarray(p), p_ref, rtol=1e-5, atol=1e-7)
    # the test must exercise the adaptive branch, not only the warm-up
    assert np.ptp(p_ref) > 1e-3


def ref_failure_update(F, counts, cfg, step_bins, failed):
    F, counts = F.copy(), counts.copy()
    fails, visits = np.zeros(len(F)), np.zeros(len(F), np.int64)
    for b, f in zip(step_bins, failed):
        visits[int(b)] += 1
        fails[int(b)] += float(f)
    for b in np.nonzero(visits)[0]:
        d = min(1.0, cfg.failure_horizon * fails[b] / visits[b])
        F[b] = d if cfg.init_from_first and counts[b] == 0 else cfg.alpha * d + (1.0 - cfg.alpha) * F[b]
        counts[b] += visits[b]
    return F, counts


def test_failure_difficulty_matches_numpy_reference():
    # the hazard where failures happen: start bins and scores must not matter, only every step's bin and
    # termination flag; one bin with many failures saturates at 1
    cfg = S.SamplerConfig(alpha=0.3, warmup_iterations=0, difficulty="failure", failure_horizon=10.0)
    rng = np.random.default_rng(2)
    state = S.init(B, cfg, CLIPS)
    F, counts = np.full(B, 1.0), np.zeros(B, np.int64)
    for _ in range(4):
        step_bins = rng.integers(0, B - 1, (24, 8))  # the last bin is never visited: it keeps its F
        failed = (rng.uniform(size=(24, 8)) < 0.05).astype(np.float32)
        failed[:, 0], step_bins[:, 0] = 1.0, 3
        junk = jnp.asarray(rng.integers(0, B, 5)), jnp.asarray(rng.uniform(size=5)), jnp.ones(5)
        state = S.update(state, cfg, *junk, step_bins=jnp.asarray(step_bins), failed=jnp.asarray(failed))
        F, counts = ref_failure_update(F, counts, cfg, step_bins.ravel(), failed.ravel())
        np.testing.assert_allclose(np.asarray(state.difficulty), F, rtol=1e-5, atol=1e-6)
        np.testing.assert_array_equal(np.asarray(state.counts), counts)
    assert F[3] == 1.0 and F[-1] == 1.0 and F[:-1].min() < 0.9
    with pytest.raises(ValueError, match="needs step_bins and failed"):
        S.update(state, cfg, *junk)
    again = S.restart(state, cfg)
    np.testing.assert_array_equal(np.asarray(again.difficulty), cfg.init_difficulty)
    assert int(again.counts.sum()) == 0 and int(again.iteration) == int(state.iteration)
    with pytest.raises(ValueError, match="difficulty must be one of"):
        S.SamplerConfig(difficulty="fail")
    with pytest.raises(ValueError, match="failure_horizon"):
        S.SamplerConfig(failure_horizon=0)


def test_unobserved_bins_keep_difficulty_and_average_within_bin():
    cfg = S.SamplerConfig(alpha=0.5, init_from_first=False, init_difficulty=0.4)
    state = S.init(4, cfg)
    bins = jnp.array([1, 1, 1, 3])
    scores = jnp.array([0.2, 0.6, 0.9, 0.5])
    mask = jnp.array([1.0, 1.0, 0.0, 1.0])  # the masked 0.9 must not count
    new = S.update(state, cfg, bins, scores, mask)
    d1 = 1.0 - (0.2 + 0.6) / 2
    expected = [0.4, 0.5 * d1 + 0.5 * 0.4, 0.4, 0.5 * 0.5 + 0.5 * 0.4]
    np.testing.assert_allclose(new.difficulty, expected, rtol=1e-6)
    np.testing.assert_array_equal(new.counts, [0, 2, 0, 1])


def test_warmup_uniform_then_adaptive():
    cfg = S.SamplerConfig(warmup_iterations=3)
    state = S.init(B, cfg)
    bins = jnp.arange(B)
    scores = jnp.linspace(0.0, 1.0, B)  # bin 0 hardest
    for it in range(4):
        p = S.probabilities(state, cfg)
        if it < 3:
            np.testing.assert_allclose(p, np.full(B, 1.0 / B), rtol=1e-6)
            np.testing.assert_allclose(S.entropy(p), np.log(B), rtol=1e-6)
        state = S.update(state, cfg, bins, scores, jnp.ones(B))
    p = S.probabilities(state, cfg)
    assert float(p[0]) > float(p[-1]) and float(S.entropy(p)) < np.log(B) - 1e-3


def test_probabilities_sum_to_one_and_floor():
    rng = np.random.default_rng(1)
    for eta in (0.0, 0.5, 1.0):
        cfg = S.SamplerConfig(eta=eta, warmup_iterations=0, cap=2.0)
        F = jnp.asarray(rng.exponential(size=B).astype(np.float32))
        F = F.at[3].set(0.0)
        state = dataclasses.replace(S.init(B, cfg, CLIPS), difficulty=F)
        p = np.asarray(S.probabilities(state, cfg))
        np.testing.assert_allclose(p.sum(), 1.0, rtol=1e-6)
        assert np.all(p >= (1.0 - eta) / B - 1e-7)
    # all-zero difficulty (everything solved) falls back to uniform, no NaN
    state = dataclasses.replace(S.init(B, cfg), difficulty=jnp.zeros(B))
    np.testing.assert_allclose(S.probabilities(state, cfg), np.full(B, 1.0 / B), rtol=1e-6)


def test_cap_limits_outlier():
    cfg = S.SamplerConfig(cap=2.0, kernel_radius=0, eta=1.0, warmup_iterations=0)
    F = jnp.asarray([0.1] * 9 + [10.0])
    state = dataclasses.replace(S.init(10, cfg), difficulty=F)
    cap = 2.0 * float(np.mean(F))
    np.testing.assert_allclose(S.capped_difficulty(state, cfg), [0.1] * 9 + [cap], rtol=1e-6)
    p = np.asarray(S.probabilities(state, cfg))
    np.testing.assert_allclose(p[-1], cap / (0.9 + cap), rtol=1e-5)
    # without the cap the outlier would take 10/10.9 of the mass
    assert p[-1] < 10.0 / 10.9 - 0.1


def test_forward_kernel_raises_preceding_bins_not_across_clips():
    cfg = S.SamplerConfig(kernel_radius=2, kernel_decay=0.5, warmup_iterations=0, cap=100.0)
    F = jnp.zeros(B).at[6].set(1.0)  # hard bin 6 (clip 1 = bins 5..7)
    state = dataclasses.replace(S.init(B, cfg, CLIPS), difficulty=F)
    ft = np.asarray(S.smoothed_difficulty(state, cfg))
    assert ft[5] > 0 and ft[6] > 0  # bin 5 precedes the hard bin in the same clip
    assert ft[4] == 0  # bin 4 is in clip 0: no spread across the clip boundary
    assert ft[7] == 0  # forward kernel: later bins are not raised


def test_hardest_bins_entropy_categories():
    F = jnp.asarray([0.1, 0.9, 0.3, 0.8, 0.2])
    vals, idx = S.hardest_bins(F, 2)
    np.testing.assert_array_equal(idx, [1, 3])
    np.testing.assert_allclose(vals, [0.9, 0.8], rtol=1e-6)
    p = jnp.asarray([0.5, 0.5, 0.0])
    np.testing.assert_allclose(S.entropy(p), np.log(2.0), rtol=1e-6)
    cat = S.category_difficulty(F, jnp.asarray([0, 0, 1, 1, 1]), 3)
    np.testing.assert_allclose(cat, [0.5, (0.3 + 0.8 + 0.2) / 3, 0.0], rtol=1e-6)


def test_bad_config_and_bin_clip_shape():
    with pytest.raises(ValueError, match="kernel_mode"):
        S.SamplerConfig(kernel_mode="backward")
    with pytest.raises(ValueError, match="bin_clip"):
        S.init(4, S.SamplerConfig(), bin_clip=jnp.zeros(3, jnp.int32))
