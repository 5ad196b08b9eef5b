"""Running observation normalizer over an obs pytree (dict of arrays), as pure functions.

Statistics per key: sample count n, mean and M2 (sum of squared deviations), float32, merged batch-wise
with Chan et al.'s parallel update (exact for any split of the data into batches):
  n = n_a + n_b;  δ = mean_b − mean_a;  mean = mean_a + δ·n_b/n;  M2 = M2_a + M2_b + δ²·n_a·n_b/n.
var = M2/n (population variance); before the first update var = 1 and mean = 0, so normalize() is the
identity up to clipping. normalize: clip((x − mean) / max(sqrt(var), std_min), ±clip).

Keys listed in `skip_keys` get no statistics and pass through normalize() unchanged (ints, flags, phases).

Multi-device: pass `axis_name` (a mapped axis of shard_map/pmap) to update(); the batch statistics are then
combined across devices (psum of n, n·mean and M2 + n·(mean_dev − mean)²) before the merge, so every device
ends with identical statistics equal to those of the concatenated global batch.

The count is float32: exact to 2^24 samples, relative error ~6e-8 beyond (harmless for the weights
n_b/n of the merge).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping

import jax
import jax.numpy as jnp
from flax import struct

Obs = Mapping[str, jax.Array]


@dataclasses.dataclass(frozen=True)
class NormalizerConfig:
    """clip: |normalized| bound; std_min: floor of the std; skip_keys: obs keys left unnormalized."""

    clip: float = 5.0
    std_min: float = 1e-2
    skip_keys: tuple[str, ...] = ()


@struct.dataclass
class NormalizerState:
    """count () float32; mean/m2: dict key -> feature-shaped float32 arrays (skipped keys absent)."""

    count: jax.Array
    mean: dict[str, jax.Array]
    m2: dict[str, jax.Array]


def init(feature_example: Obs, cfg: NormalizerConfig = NormalizerConfig()) -> NormalizerState:
    """Empty statistics shaped like ONE sample (no batch dim) of every non-skipped key."""
    keys = [k for k in feature_example if k not in cfg.skip_keys]
    mean = {k: jnp.zeros(jnp.shape(feature_example[k]), jnp.float32) for k in keys}
    m2 = {k: jnp.zeros(jnp.shape(feature_example[k]), jnp.float32) for k in keys}
    return NormalizerState(count=jnp.zeros((), jnp.float32), mean=mean, m2=m2)


def _batch_axes(x: jax.Array, feature_ndim: int) -> tuple[int, ...]:
    nb = x.ndim - feature_ndim
    if nb < 0:
        raise ValueError(f"obs leaf of shape {x.shape} has fewer dims than its statistics ({feature_ndim})")
    return tuple(range(nb))


def update(state: NormalizerState, obs: Obs, axis_name: str | None = None) -> NormalizerState:
    """Merge a batch into the statistics. obs leaves: (*batch, *feature); all leading dims are samples.

    With `axis_name`, the batch is the union of the per-device batches along that mapped axis.
    """
    keys = list(state.mean)
    if not keys:
        return state
    sizes = {math.prod(jnp.shape(obs[k])[: jnp.ndim(obs[k]) - state.mean[k].ndim]) for k in keys}
    if len(sizes) != 1:
        raise ValueError(f"obs keys have different batch sizes {sorted(sizes)}")
    n_local = jnp.asarray(float(sizes.pop()), jnp.float32)
    n_b = n_local if axis_name is None else jax.lax.psum(n_local, axis_name)
    n_a = state.count
    n = n_a + n_b
    new_mean, new_m2 = {}, {}
    for k in keys:
        x = jnp.asarray(obs[k], jnp.float32)
        axes = _batch_axes(x, state.mean[k].ndim)
        if x.shape[len(axes):] != state.mean[k].shape:
            raise ValueError(
                f"obs[{k!r}] feature shape {x.shape[len(axes):]} != statistics {state.mean[k].shape}"
            )
        mean_loc = jnp.mean(x, axis=axes)
        m2_loc = jnp.sum(jnp.square(x - mean_loc), axis=axes)
        if axis_name is None:
            mean_b, m2_b = mean_loc, m2_loc
        else:
            mean_b = jax.lax.psum(n_local * mean_loc, axis_name) / n_b
            m2_b = jax.lax.psum(m2_loc + n_local * jnp.square(mean_loc - mean_b), axis_name)
        delta = mean_b - state.mean[k]
        new_mean[k] = state.mean[k] + delta * (n_b / n)
        new_m2[k] = state.m2[k] + m2_b + jnp.square(delta) * (n_a * n_b / n)
    return NormalizerState(count=n, mean=new_mean, m2=new_m2)


def variance(state: NormalizerState) -> dict[str, jax.Array]:
    """Population variance per key (1 before any update)."""
    has = state.count > 0
    return {k: jnp.where(has, state.m2[k] / jnp.maximum(state.count, 1.0), 1.0) for k in state.m2}


def normalize(
    state: NormalizerState, obs: Obs, cfg: NormalizerConfig = NormalizerConfig()
) -> dict[str, jax.Array]:
    """clip((x − mean)/max(std, std_min), ±clip) for keys with statistics; other keys unchanged."""
    var = variance(state)
    out = {}
    for k, x in obs.items():
        if k in state.mean:
            std = jnp.maximum(jnp.sqrt(var[k]), cfg.std_min)
            out[k] = jnp.clip((x - state.mean[k]) / std, -cfg.clip, cfg.clip)
        else:
            out[k] = x
    return out
