"""iFSQ quantizer: grid, straight-through gradient, level validation, code ids and usage statistics."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from heracles_jax.quant import (
    code_indices_to_ids,
    code_usage,
    ifsq_bound,
    ifsq_quantize,
    indices_to_values,
)

_usage = jax.jit(code_usage, static_argnums=1)


def _np_usage(indices: np.ndarray, levels: int) -> dict[str, np.ndarray]:
    """Numpy reference for code_usage."""
    flat = indices.reshape(-1, indices.shape[-1])
    n, d = flat.shape
    frac, ppl = [], []
    for c in range(d):
        counts = np.bincount(flat[:, c], minlength=levels)
        p = counts[counts > 0] / n
        frac.append(np.mean(counts > 0))
        ppl.append(np.exp(-np.sum(p * np.log(p))))
    _, code_counts = np.unique(flat, axis=0, return_counts=True)
    p = code_counts / n
    return dict(fraction_used=np.array(frac), perplexity=np.array(ppl),
                code_perplexity=np.exp(-np.sum(p * np.log(p))), unique_codes=len(code_counts))


@pytest.mark.parametrize("levels", [3, 5, 9])
def test_values_on_grid_bounded_monotone_and_zero_is_a_level(levels):
    x = jnp.linspace(-12.0, 12.0, 4001)
    z_q, idx = ifsq_quantize(x, levels)
    z_q, idx = np.asarray(z_q), np.asarray(idx)
    grid = np.linspace(-1.0, 1.0, levels)
    assert idx.dtype == np.int32 and idx.min() == 0 and idx.max() == levels - 1
    np.testing.assert_array_equal(z_q, grid[idx].astype(np.float32))  # exactly on the grid
    np.testing.assert_allclose(z_q, np.asarray(indices_to_values(jnp.asarray(idx), levels)), atol=0)
    assert np.all(np.diff(z_q) >= 0) and np.all(np.abs(z_q) <= 1.0)
    assert set(np.unique(z_q)) == set(grid.astype(np.float32))  # every level is reached
    z0, i0 = ifsq_quantize(jnp.zeros(()), levels)
    assert float(z0) == 0.0 and int(i0) == (levels - 1) // 2
    # index = round((L-1)/2 (f(x)+1)) with f from the closed form
    f = 2.0 / (1.0 + np.exp(-1.6 * np.asarray(x, np.float64))) - 1.0
    expect = np.round((levels - 1) / 2 * (f + 1.0))
    keep = np.abs((levels - 1) / 2 * (f + 1.0) % 1.0 - 0.5) > 1e-4  # skip exact rounding ties
    np.testing.assert_array_equal(idx[keep], expect[keep])
    np.testing.assert_allclose(np.asarray(ifsq_bound(x)), f, atol=1e-6)


def test_straight_through_gradient_equals_bound_derivative():
    x = jnp.linspace(-4.0, 4.0, 97)
    g = jax.grad(lambda v: jnp.sum(ifsq_quantize(v, 9)[0] * jnp.arange(97.0)))(x)
    s = 1.0 / (1.0 + np.exp(-1.6 * np.asarray(x, np.float64)))
    np.testing.assert_allclose(np.asarray(g), 2 * 1.6 * s * (1 - s) * np.arange(97.0), rtol=1e-4, atol=1e-6)
    # the gradient is the bound's own gradient, not zero (rounding) and not identity
    gb = jax.vmap(jax.grad(ifsq_bound))(x)
    np.testing.assert_allclose(np.asarray(jax.vmap(jax.grad(lambda v: ifsq_quantize(v, 5)[0]))(x)),
                               np.asarray(gb), rtol=1e-6)


@pytest.mark.parametrize("bad", [4, 2, 1, 0, -3, 3.0, True])
def test_invalid_levels_raise(bad):
    with pytest.raises(ValueError, match="odd integer"):
        ifsq_quantize(jnp.zeros((2, 3)), bad)


def test_code_ids_match_numpy_ravel_multi_index_and_overflow_raises():
    idx = np.random.default_rng(0).integers(0, 5, size=(64, 6))
    ids = np.asarray(code_indices_to_ids(jnp.asarray(idx), 5))
    np.testing.assert_array_equal(ids, np.ravel_multi_index(idx.T, (5,) * 6))
    with pytest.raises(ValueError, match="does not fit in int32"):
        code_indices_to_ids(jnp.zeros((2, 32), jnp.int32), 9)


def test_usage_all_same_code():
    idx = np.full((128, 6), 3, dtype=np.int32)
    u = _usage(jnp.asarray(idx), 9)
    np.testing.assert_allclose(np.asarray(u["fraction_used"]), np.full(6, 1 / 9), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(u["perplexity"]), np.ones(6), rtol=1e-6)
    assert float(u["code_perplexity"]) == pytest.approx(1.0) and int(u["unique_codes"]) == 1


def test_usage_uniform_reaches_L():
    levels, n, d = 9, 9 * 20, 5
    idx = (np.arange(n)[:, None] + np.arange(d)[None, :]) % levels  # each channel cycles all levels
    u = _usage(jnp.asarray(idx), levels)
    np.testing.assert_allclose(np.asarray(u["fraction_used"]), np.ones(d), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(u["perplexity"]), np.full(d, levels), rtol=1e-5)
    assert float(u["code_perplexity"]) == pytest.approx(levels, rel=1e-5)  # 9 distinct rows, equally often
    assert int(u["unique_codes"]) == levels


@pytest.mark.parametrize("levels,d", [(5, 3), (9, 32)])  # one code word / several packed words
def test_usage_matches_numpy_reference_on_skewed_batches(levels, d):
    rng = np.random.default_rng(levels * 100 + d)
    probs = rng.dirichlet(np.full(levels, 0.3))  # skewed: some levels rare or unused
    idx = rng.choice(levels, size=(4, 50, d), p=probs).astype(np.int32)  # leading dims are flattened
    idx[1] = idx[0]  # force repeated whole codes
    u = _usage(jnp.asarray(idx), levels)
    ref = _np_usage(idx, levels)
    for k in ("fraction_used", "perplexity", "code_perplexity"):
        np.testing.assert_allclose(np.asarray(u[k]), ref[k], rtol=1e-5, err_msg=k)
    assert int(u["unique_codes"]) == ref["unique_codes"]


def test_usage_distinguishes_codes_differing_only_in_last_word():
    # rows equal on channels 0..8 (the first packed word) and different on channel 20 must be 2 codes
    idx = np.zeros((10, 32), np.int32)
    idx[5:, 20] = 1
    u = _usage(jnp.asarray(idx), 9)
    assert int(u["unique_codes"]) == 2 and float(u["code_perplexity"]) == pytest.approx(2.0, rel=1e-6)
