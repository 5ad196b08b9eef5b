"""Adaptive temporal-bin sampling of episode starts (spec §6, paper Eq. 16-18). Pure and jit-able.

The corpus is cut into B bins; every episode starts in a bin drawn from P and reports, when it ends,
d = 1 − mean per-step tracking score. Once per training iteration:

* update (Eq. 16): the d of all episodes that ended this iteration are averaged per start bin, d̄_b; only
  bins with at least one ended episode move: F_b ← α·d̄_b + (1−α)·F_b. One iteration therefore counts as
  one EMA step per observed bin, however many of its episodes ended (which keeps α's meaning independent
  of num_envs). With `init_from_first` a bin's first observation sets F_b = d̄_b instead (no bias towards
  the arbitrary `init_difficulty`, which only remains for bins never observed: they look hard, so they
  keep being sampled).
* probabilities (Eq. 17-18): cap F̂ = min(F, c·mean(F)) (mean over all B bins); smooth with an
  exponentially decaying 1-D kernel, F̃_b = Σ_j λ^|j|·F̂_{b+j} / Σ_j λ^|j| over the valid offsets j;
  P_b = η·F̃_b/ΣF̃ + (1−η)/B (uniform when ΣF̃ = 0). During the first `warmup_iterations` updates P is
  uniform.
* kernel offsets: `forward` (default) j = 0..R, so a hard bin raises the probability of the R bins BEFORE
  it: episodes then also start shortly ahead of a hard segment and reach it from a naturally tracked
  state (the choice of BeyondMimic's adaptive sampler); `symmetric` j = −R..R. An offset is valid when
  b+j is inside [0, B) and in the same clip as b (`bin_clip`): difficulty never spreads across the
  boundary between two clips, which are only adjacent by concatenation. Normalising by the valid weight
  sum makes F̃ a weighted average, so bins at clip ends are not under-weighted.

Failure difficulty (`difficulty="failure"`, not the paper's; BeyondMimic's adaptive sampler also counts
failures where they happen): instead of 1 − mean score charged to the START bin, each bin's d̄_b is its
failure hazard over one bin's worth of steps, d̄_b = min(1, H·failures_b / visits_b), from every env step of
the iteration (visits_b: env steps spent in bin b; failures_b: terminations, not truncations, in b;
H = `failure_horizon` steps, 50 = one 1 s bin at 50 Hz). A tracker whose score sits near 0.5 everywhere
makes the paper's d nearly flat (measured on the shipped tracker: its P is within 0.57–1.35× uniform),
while terminations concentrate on the hard segments. Eq. 16–18 (EMA, cap, kernel, η) are unchanged.

Multi-device: with `axis_name`, update() sums the per-bin statistics across devices (psum), so the
replicated state stays identical on every device.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

DIFFICULTIES = ("score", "failure")


@dataclasses.dataclass(frozen=True)
class SamplerConfig:
    """alpha: EMA rate (Eq. 16); cap: c (Eq. 17); kernel_decay: λ; kernel_radius: R (bins);
    kernel_mode: 'forward' | 'symmetric'; eta: η (Eq. 18); warmup_iterations: uniform updates first;
    init_difficulty: F of never-observed bins; init_from_first: first observation sets F; top_k: logging;
    difficulty: 'score' (the paper's d = 1 − mean score) | 'failure' (hazard, module docstring), with
    failure_horizon H steps.
    """

    alpha: float = 0.1
    cap: float = 3.0
    kernel_decay: float = 0.7
    kernel_radius: int = 3
    kernel_mode: str = "forward"
    eta: float = 0.8
    warmup_iterations: int = 100
    init_difficulty: float = 1.0
    init_from_first: bool = True
    top_k: int = 5
    difficulty: str = "score"
    failure_horizon: float = 50.0

    def __post_init__(self) -> None:
        if self.difficulty not in DIFFICULTIES:
            raise ValueError(f"difficulty must be one of {DIFFICULTIES}, got {self.difficulty!r}")
        if self.failure_horizon <= 0:
            raise ValueError(f"failure_horizon must be > 0 steps, got {self.failure_horizon}")
        if self.kernel_mode not in ("forward", "symmetric"):
            raise ValueError(f"kernel_mode must be 'forward' or 'symmetric', got {self.kernel_mode!r}")
        if not 0.0 < self.alpha <= 1.0:
            raise ValueError(f"alpha must be in (0, 1], got {self.alpha}")
        if not 0.0 <= self.eta <= 1.0:
            raise ValueError(f"eta must be in [0, 1], got {self.eta}")
        if self.cap <= 0 or self.kernel_radius < 0 or not 0.0 <= self.kernel_decay <= 1.0:
            raise ValueError("need cap > 0, kernel_radius >= 0 and kernel_decay in [0, 1]")

    @classmethod
    def smoke(cls) -> SamplerConfig:
        return cls(warmup_iterations=2)

    @classmethod
    def gpu(cls) -> SamplerConfig:
        return cls(warmup_iterations=100)

    @classmethod
    def paper(cls) -> SamplerConfig:
        return cls(warmup_iterations=500)


@struct.dataclass
class SamplerState:
    """difficulty F (B,) f32; counts (B,) int32 observations per bin (ended episodes; env steps with the
    failure difficulty); iteration () int32 updates
    so far; bin_clip (B,) int32 clip id of each bin (kernel boundaries)."""

    difficulty: jax.Array
    counts: jax.Array
    iteration: jax.Array
    bin_clip: jax.Array

    @property
    def num_bins(self) -> int:
        return self.difficulty.shape[-1]


def init(num_bins: int, cfg: SamplerConfig, bin_clip: jax.Array | None = None) -> SamplerState:
    """Fresh state; `bin_clip` (B,) ints (clip of each bin), default: one clip spanning all bins."""
    if bin_clip is None:
        bin_clip = jnp.zeros((num_bins,), jnp.int32)
    bin_clip = jnp.asarray(bin_clip, jnp.int32)
    if bin_clip.shape != (num_bins,):
        raise ValueError(f"bin_clip must have shape ({num_bins},), got {bin_clip.shape}")
    return SamplerState(
        difficulty=jnp.full((num_bins,), cfg.init_difficulty, jnp.float32),
        counts=jnp.zeros((num_bins,), jnp.int32),
        iteration=jnp.zeros((), jnp.int32),
        bin_clip=bin_clip,
    )


def restart(state: SamplerState, cfg: SamplerConfig) -> SamplerState:
    """`state` with its statistics forgotten (F = init_difficulty, counts 0) and its update count kept (no
    second warm-up): for a continued run whose d measures something else (another `difficulty`)."""
    return state.replace(difficulty=jnp.full_like(state.difficulty, cfg.init_difficulty),
                         counts=jnp.zeros_like(state.counts))


def grow(state: SamplerState, bin_clip: jax.Array, cfg: SamplerConfig) -> SamplerState:
    """`state` over a corpus that appends clips to its own (`bin_clip`: the grown corpus's clip of each bin,
    whose first bins are `state`'s): the old bins keep their statistics, the new ones start fresh
    (F = init_difficulty, counts 0), the update count is kept (no second warm-up)."""
    bin_clip = jnp.asarray(bin_clip, jnp.int32)
    b0, n = state.num_bins, int(bin_clip.shape[0])
    if n < b0 or not np.array_equal(np.asarray(state.bin_clip), np.asarray(bin_clip[:b0])):
        raise ValueError(f"the grown corpus's first {b0} bins must be the sampler's own (clip of each bin); "
                         f"got {n} bins that differ")
    fresh = init(n - b0, cfg, bin_clip[b0:])
    return state.replace(difficulty=jnp.concatenate([state.difficulty, fresh.difficulty]),
                         counts=jnp.concatenate([state.counts, fresh.counts]), bin_clip=bin_clip)


def bin_statistics(
    num_bins: int, ended_bins: jax.Array, ended_scores: jax.Array, ended_mask: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Per-bin (Σ d, number of episodes) over the entries with ended_mask, d = 1 − score. Any input shape."""
    bins = jnp.clip(jnp.ravel(ended_bins).astype(jnp.int32), 0, num_bins - 1)
    w = jnp.ravel(ended_mask).astype(jnp.float32)
    d = 1.0 - jnp.ravel(ended_scores).astype(jnp.float32)
    sum_d = jax.ops.segment_sum(w * d, bins, num_segments=num_bins)
    count = jax.ops.segment_sum(w, bins, num_segments=num_bins)
    return sum_d, count


def failure_statistics(num_bins: int, step_bins: jax.Array, failed: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Per-bin (failures, visits) over env steps: `step_bins` the bin each step ended in, `failed` 1 where
    the step terminated the episode (not a truncation). Any input shape."""
    bins = jnp.clip(jnp.ravel(step_bins).astype(jnp.int32), 0, num_bins - 1)
    fails = jax.ops.segment_sum(jnp.ravel(failed).astype(jnp.float32), bins, num_segments=num_bins)
    visits = jax.ops.segment_sum(jnp.ones(bins.shape, jnp.float32), bins, num_segments=num_bins)
    return fails, visits


def failure_hazard(fails: jax.Array, visits: jax.Array, horizon: float) -> jax.Array:
    """The failure difficulty d̄ = min(1, H·failures / visits) (module docstring); 0 where nothing was visited."""
    return jnp.minimum(horizon * fails / jnp.maximum(visits, 1.0), 1.0)


def update(
    state: SamplerState,
    cfg: SamplerConfig,
    ended_bins: jax.Array,
    ended_scores: jax.Array,
    ended_mask: jax.Array,
    axis_name: str | None = None,
    step_bins: jax.Array | None = None,
    failed: jax.Array | None = None,
) -> SamplerState:
    """One iteration's EMA step: from the episodes that ended (start bin, mean score, validity mask), or with
    difficulty='failure' from every step's bin and termination flag (`step_bins`, `failed`)."""
    if cfg.difficulty == "failure":
        if step_bins is None or failed is None:
            raise ValueError("SamplerConfig(difficulty='failure') needs step_bins and failed")
        fails, count = failure_statistics(state.num_bins, step_bins, failed)
        if axis_name is not None:
            fails, count = jax.lax.psum((fails, count), axis_name)
        d_mean = failure_hazard(fails, count, cfg.failure_horizon)
    else:
        sum_d, count = bin_statistics(state.num_bins, ended_bins, ended_scores, ended_mask)
        if axis_name is not None:
            sum_d, count = jax.lax.psum((sum_d, count), axis_name)
        d_mean = sum_d / jnp.maximum(count, 1.0)
    seen = count > 0
    ema = cfg.alpha * d_mean + (1.0 - cfg.alpha) * state.difficulty
    if cfg.init_from_first:
        ema = jnp.where(state.counts == 0, d_mean, ema)
    return SamplerState(
        difficulty=jnp.where(seen, ema, state.difficulty),
        counts=state.counts + jnp.round(count).astype(jnp.int32),
        iteration=state.iteration + 1,
        bin_clip=state.bin_clip,
    )


def capped_difficulty(state: SamplerState, cfg: SamplerConfig) -> jax.Array:
    """F̂ = min(F, c·mean(F)) (Eq. 17)."""
    f = state.difficulty
    return jnp.minimum(f, cfg.cap * jnp.mean(f))


def smoothed_difficulty(state: SamplerState, cfg: SamplerConfig) -> jax.Array:
    """F̃ = normalised exponential-kernel average of F̂ over valid neighbours (same clip, in range)."""
    f_hat = capped_difficulty(state, cfg)
    n = state.num_bins
    r = cfg.kernel_radius
    offsets = range(0, r + 1) if cfg.kernel_mode == "forward" else range(-r, r + 1)
    idx = jnp.arange(n)
    num = jnp.zeros_like(f_hat)
    den = jnp.zeros_like(f_hat)
    for j in offsets:
        src = idx + j
        valid = (src >= 0) & (src < n)
        src_c = jnp.clip(src, 0, n - 1)
        valid = valid & (state.bin_clip[src_c] == state.bin_clip)
        w = jnp.where(valid, cfg.kernel_decay ** abs(j), 0.0)
        num = num + w * f_hat[src_c]
        den = den + w
    return num / den


def probabilities(state: SamplerState, cfg: SamplerConfig) -> jax.Array:
    """Reset distribution P (B,) (Eq. 18); uniform during warm-up. Sums to 1, each entry ≥ (1−η)/B."""
    n = state.num_bins
    uniform = jnp.full((n,), 1.0 / n, jnp.float32)
    f_tilde = smoothed_difficulty(state, cfg)
    total = jnp.sum(f_tilde)
    share = jnp.where(total > 0, f_tilde / jnp.where(total > 0, total, 1.0), uniform)
    p = cfg.eta * share + (1.0 - cfg.eta) / n
    return jnp.where(state.iteration < cfg.warmup_iterations, uniform, p)


def entropy(p: jax.Array) -> jax.Array:
    """Shannon entropy −Σ p·log p in nats (log B for uniform)."""
    return -jnp.sum(jnp.where(p > 0, p * jnp.log(jnp.where(p > 0, p, 1.0)), 0.0), axis=-1)


def hardest_bins(x: jax.Array, k: int) -> tuple[jax.Array, jax.Array]:
    """(values, indices) of the k largest entries of a per-bin array (P or F), largest first."""
    return jax.lax.top_k(x, k)


def category_difficulty(difficulty: jax.Array, bin_category: jax.Array, num_categories: int) -> jax.Array:
    """Mean F per category given bin_category (B,) ints in [0, num_categories); 0 for empty categories."""
    cat = jnp.asarray(bin_category, jnp.int32)
    total = jax.ops.segment_sum(difficulty, cat, num_segments=num_categories)
    count = jax.ops.segment_sum(jnp.ones_like(difficulty), cat, num_segments=num_categories)
    return total / jnp.maximum(count, 1.0)
