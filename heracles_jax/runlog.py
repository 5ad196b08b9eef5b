"""Run logging outside jit: scalar CSV, PNG curves and a progress line with rate and ETA."""

from __future__ import annotations

import csv
import math
import pathlib
from collections.abc import Mapping, Sequence

import numpy as np


class CsvLog:
    """Append-only CSV of scalars; the header is fixed by the first row (later new keys are ignored)."""

    def __init__(self, path: str | pathlib.Path, resume: bool = False):
        self.path = pathlib.Path(path)
        self.keys: list[str] | None = None
        if resume and self.path.exists():
            with self.path.open() as f:
                self.keys = next(csv.reader(f), None)
        elif self.path.exists():
            self.path.unlink()

    def write(self, row: Mapping[str, float]) -> None:
        scalars = {k: float(np.asarray(v)) for k, v in row.items() if np.ndim(v) == 0}
        new = self.keys is None
        if new:
            self.keys = list(scalars)
        with self.path.open("a", newline="") as f:
            w = csv.writer(f)
            if new:
                w.writerow(self.keys)
            w.writerow([scalars.get(k, math.nan) for k in self.keys])

    def truncate(self, key: str, upto: float) -> dict[str, float]:
        """Drop the rows whose `key` is above `upto` (logged after the checkpoint a run resumes from) and
        return the last row kept ({} if none)."""
        if not self.path.exists():
            return {}
        with self.path.open() as f:
            rows = list(csv.reader(f))
        if not rows:
            return {}
        head = rows[0]
        col = head.index(key)
        body = [r for r in rows[1:] if float(r[col]) <= upto]
        tmp = self.path.with_name(self.path.name + ".tmp")
        with tmp.open("w", newline="") as f:
            csv.writer(f).writerows([head, *body])
        tmp.replace(self.path)
        return {k: float(v) for k, v in zip(head, body[-1])} if body else {}

    def read(self) -> dict[str, np.ndarray]:
        with self.path.open() as f:
            rows = list(csv.reader(f))
        head, body = rows[0], np.array(rows[1:], dtype=np.float64).reshape(-1, len(rows[0]))
        return {k: body[:, i] for i, k in enumerate(head)}


def plot_curves(csv_path: str | pathlib.Path, png_path: str | pathlib.Path, x: str, ys: Sequence[str],
                title: str = "") -> pathlib.Path:
    """One panel per available curve of `ys` against column `x`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    data = CsvLog(csv_path, resume=True).read()
    ys = [y for y in ys if y in data]
    n = max(1, len(ys))
    cols = min(3, n)
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.5 * cols, 3.2 * rows), squeeze=False)
    for ax, y in zip(axes.ravel(), ys):
        ax.plot(data[x], data[y])
        ax.set_title(y, fontsize=9)
        ax.set_xlabel(x, fontsize=8)
        ax.grid(alpha=0.3)
    for ax in axes.ravel()[len(ys):]:
        ax.axis("off")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(png_path, dpi=90)
    plt.close(fig)
    return pathlib.Path(png_path)


def progress_line(done: int, total: int, rate: float, elapsed: float, extra: str = "") -> str:
    eta = (total - done) / rate if rate > 0 else float("inf")
    return f"[{done}/{total}] {rate:,.0f} steps/s  elapsed {elapsed:,.0f}s  ETA {eta:,.0f}s  {extra}"
