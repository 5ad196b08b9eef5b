"""Completion-rate intervals by resampling whole evaluation windows (issues #13, #16).

Every rollout of a window (all its push-direction draws, all pooled files) stays together, because rollouts of
one window share its difficulty: resampling single rollouts would understate the spread. CR is frame-weighted,
as `heracles_jax.metrics.aggregate`: completed frames over frames. A paired interval (a method against a
baseline) reuses one resample of the windows for both, over the windows both ran.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np


def window_sums(clips: Sequence[dict]) -> dict[tuple[str, float], dict[str, list[float]]]:
    """(method, push) -> {window: [completed frames, frames]} summed over files and direction draws."""
    out: dict[tuple[str, float], dict[str, list[float]]] = {}
    for c in clips:
        w = out.setdefault((c["method"], c["push"]), {}).setdefault(c["clip"], [0.0, 0.0])
        w[0] += c["cr"] * c["frames"]
        w[1] += c["frames"]
    return out


def cr_interval(per: Mapping[str, Sequence[float]], base: Mapping[str, Sequence[float]] | None = None,
                samples: int = 10000, seed: int = 0, level: float = 0.95) -> dict[str, float]:
    """CR of `per` ({window: [completed, frames]}), or with `base` the difference CR(per) - CR(base) over
    their common windows, and the (1 - level) / 2 and (1 + level) / 2 percentiles of `samples` window
    resamples (nan without samples). Fractions, not percent."""
    wins = sorted(set(per) & set(base)) if base is not None else sorted(per)
    if not wins:
        raise ValueError("no window to resample")
    a = np.array([per[w] for w in wins], float)
    b = np.array([base[w] for w in wins], float) if base is not None else None

    def stat(i):
        cr = a[i, 0].sum(-1) / a[i, 1].sum(-1)
        return cr - b[i, 0].sum(-1) / b[i, 1].sum(-1) if b is not None else cr

    lo = hi = float("nan")
    if samples:
        idx = np.random.default_rng(seed).integers(0, len(wins), (samples, len(wins)))
        lo, hi = (float(v) for v in np.percentile(stat(idx), [50 * (1 - level), 50 * (1 + level)]))
    return {"value": float(stat(slice(None))), "lo": lo, "hi": hi, "windows": len(wins)}
