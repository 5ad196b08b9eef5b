"""iFSQ: improved finite scalar quantization (spec §5, paper Eq. 13-14).

Each latent channel is bounded by f(x) = 2·σ(1.6·x) − 1 ∈ (−1, 1) and rounded onto L = 2K+1 uniformly
spaced levels {−1, −1 + 2/(L−1), ..., 1}; L is odd so that 0 is a level. Rounding passes gradients
straight through: d z_q / d z_c = f'(z_c).

Code-usage statistics (for logging) avoid materializing the code space, which has L**d entries (9**32 for
the paper preset): per-channel statistics use an (d, L) histogram, whole-code statistics group the batch's
N code vectors by sorting them (the number of distinct codes is bounded by the static batch size N).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

_INT32_MAX = 2**31 - 1


def check_levels(levels: int) -> int:
    """Returns `levels` if it is a valid odd level count L = 2K+1 >= 3, else raises ValueError."""
    if isinstance(levels, bool) or not isinstance(levels, (int, np.integer)):
        raise ValueError(f"iFSQ levels must be an odd integer L = 2K+1 >= 3; got {levels!r}")
    if levels < 3 or levels % 2 == 0:
        raise ValueError(
            f"iFSQ levels must be an odd integer L = 2K+1 >= 3 (odd so that 0 is a level); got {levels}"
        )
    return int(levels)


def ifsq_bound(x: jax.Array) -> jax.Array:
    """The iFSQ bounding function f(x) = 2·sigmoid(1.6·x) − 1, elementwise, in (−1, 1)."""
    return 2.0 * jax.nn.sigmoid(1.6 * x) - 1.0


def ifsq_quantize(z_c: jax.Array, levels: int) -> tuple[jax.Array, jax.Array]:
    """Quantizes each channel of `z_c` (..., d) onto `levels` odd levels in [−1, 1].

    Returns (z_q, indices): z_q has z_c's shape and dtype, values exactly index·2/(L−1) − 1; indices are
    int32 in {0, ..., L−1}. The rounding is straight-through: the gradient w.r.t. z_c is f'(z_c).
    Implemented as q + (f − stop_gradient(f)), which has the same value/gradient as
    f + stop_gradient(q − f) but puts the forward value exactly on the grid (no rounding error).
    """
    L = check_levels(levels)
    half = (L - 1) / 2.0
    f = ifsq_bound(z_c)
    indices = jnp.clip(jnp.round(half * (f + 1.0)), 0, L - 1).astype(jnp.int32)
    q = (indices.astype(z_c.dtype) / half - 1.0).astype(z_c.dtype)
    z_q = q + (f - jax.lax.stop_gradient(f))
    return z_q, indices


def indices_to_values(indices: jax.Array, levels: int, dtype=jnp.float32) -> jax.Array:
    """Maps integer level indices back to grid values index·2/(L−1) − 1."""
    L = check_levels(levels)
    return (indices.astype(dtype) * (2.0 / (L - 1)) - 1.0).astype(dtype)


def _channels_per_word(levels: int) -> int:
    """Largest k with levels**k <= 2**31 − 1: how many channels fit exactly in one int32 code id."""
    k = 1
    while levels ** (k + 1) <= _INT32_MAX:
        k += 1
    return k


def _radix_ids(indices: jax.Array, levels: int) -> jax.Array:
    """Big-endian mixed-radix id of (..., c) indices (channel 0 most significant); needs L**c < 2**31."""
    c = indices.shape[-1]
    mult = jnp.asarray([levels ** (c - 1 - i) for i in range(c)], dtype=jnp.int32)
    return jnp.sum(indices.astype(jnp.int32) * mult, axis=-1)


def _pack_words(indices: jax.Array, levels: int) -> jax.Array:
    """Injectively packs (N, d) indices into (N, W) int32 words of `_channels_per_word` channels each."""
    d = indices.shape[-1]
    w = _channels_per_word(levels)
    words = [_radix_ids(indices[..., s : s + w], levels) for s in range(0, d, w)]
    return jnp.stack(words, axis=-1)


def code_indices_to_ids(indices: jax.Array, levels: int) -> jax.Array:
    """Integer code id per vector of level indices (..., d) -> (...), int32.

    Mixed radix with base L per channel, channel 0 most significant (the C-order of
    np.ravel_multi_index(indices, (L,)*d)). Raises ValueError when L**d does not fit in int32; use
    `code_usage`, which groups codes without ids, for such code spaces.
    """
    L = check_levels(levels)
    d = indices.shape[-1]
    if L**d > _INT32_MAX:
        raise ValueError(
            f"code space L**d = {L}**{d} does not fit in int32 code ids; use code_usage() for statistics"
        )
    return _radix_ids(indices, L)


def _entropy_from_counts(counts: jax.Array, total: int, axis: int = -1) -> jax.Array:
    p = counts / total
    return -jnp.sum(jnp.where(counts > 0, p * jnp.log(jnp.where(counts > 0, p, 1.0)), 0.0), axis=axis)


def code_usage(indices: jax.Array, levels: int) -> dict[str, jax.Array]:
    """Code-usage statistics of a batch of level indices (..., d); jit-able, static shapes.

    Returns:
      fraction_used: (d,) fraction of the L levels used at least once, per channel.
      perplexity: (d,) exp(entropy) of each channel's empirical level distribution, in [1, L].
      code_perplexity: () exp(entropy) of the distribution of whole d-channel codes, in [1, N].
      unique_codes: () number of distinct whole codes in the batch (int32).
    Whole codes are grouped by sorting the packed code words, so the static size bound on the number of
    distinct codes is the batch size N (never L**d).
    """
    L = check_levels(levels)
    d = indices.shape[-1]
    flat = indices.reshape(-1, d).astype(jnp.int32)
    n = flat.shape[0]

    offsets = jnp.arange(d, dtype=jnp.int32) * L
    counts = jnp.bincount((flat + offsets).reshape(-1), length=d * L).reshape(d, L).astype(jnp.float32)
    fraction_used = jnp.mean((counts > 0).astype(jnp.float32), axis=-1)
    perplexity = jnp.exp(_entropy_from_counts(counts, n))

    words = _pack_words(flat, L)  # (N, W)
    if words.shape[-1] == 1:
        sorted_words = jnp.sort(words, axis=0)
    else:
        order = jnp.lexsort(tuple(words[:, i] for i in reversed(range(words.shape[-1]))))
        sorted_words = words[order]
    is_new = jnp.concatenate(
        [jnp.ones((1,), bool), jnp.any(sorted_words[1:] != sorted_words[:-1], axis=-1)], axis=0
    )
    group = jnp.cumsum(is_new.astype(jnp.int32)) - 1
    code_counts = jax.ops.segment_sum(jnp.ones((n,), jnp.float32), group, num_segments=n)
    code_perplexity = jnp.exp(_entropy_from_counts(code_counts, n))
    return dict(
        fraction_used=fraction_used,
        perplexity=perplexity,
        code_perplexity=code_perplexity,
        unique_codes=jnp.sum(is_new.astype(jnp.int32)),
    )
