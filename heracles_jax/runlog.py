"""Run logging outside jit: scalar CSV (+ TensorBoard event files), PNG curves and a progress line.

Every CSV row is also written to TensorBoard (tensorboardX) in the CSV's folder, one tag per CSV column,
same names, at the row's `step` / `iteration` value: `tensorboard --logdir runs` shows each run folder as
one run. Resuming (`CsvLog(..., resume=True).truncate(key, upto)`) cannot shorten an event file, so the
resumed process starts a new one whose first record is a SessionLog START at the first step after the kept
rows (tensorboardX `purge_step`); TensorBoard (purge_orphaned_data, its default) then discards the old
file's steps from there on, so each step shows once, as in the CSV. Raw readers that ignore SessionLog
records see both copies of those steps, the resumed run's last.
"""

from __future__ import annotations

import csv
import math
import os
import pathlib
import time
from collections.abc import Mapping, Sequence

import numpy as np

STEP_KEYS = ("step", "iteration")  # the first of these in a row is its TensorBoard step (else a row count)


class TensorBoardLog:
    """Scalars as TensorBoard events (tensorboardX's record format) in `logdir`, written synchronously.

    The file `events.out.tfevents.<time>.<host>.<ns>.<name>` is opened at the first write; a fresh
    (non-resume) log deletes its own old files. `purge_step`: the new file starts with a SessionLog START
    there (see the module docstring). tensorboardX's SummaryWriter is not used: it writes from a queue in a
    daemon thread, so its flush() does not wait and rows can be lost when a run is killed."""

    def __init__(self, logdir: str | pathlib.Path, name: str = "metrics", resume: bool = False,
                 purge_step: int | None = None):
        self.logdir, self.name, self.purge_step = pathlib.Path(logdir), name, purge_step
        self._writer = None
        self._rows = 0
        if not resume:
            for old in self.logdir.glob(f"events.out.tfevents.*.{name}"):
                old.unlink()

    def _open(self):
        from tensorboardX.event_file_writer import EventsWriter
        from tensorboardX.proto.event_pb2 import Event, SessionLog

        self.logdir.mkdir(parents=True, exist_ok=True)
        # nanoseconds in the name: files of one second stay distinct and sort in creation order
        w = EventsWriter(str(self.logdir / "events"), f".{time.time_ns() % 10**9:09d}.{self.name}")
        if self.purge_step is not None:
            w.write_event(Event(wall_time=time.time(), step=self.purge_step,
                                session_log=SessionLog(status=SessionLog.START)))
        return w

    def write(self, row: Mapping[str, float], step: int | None = None) -> None:
        """One scalar per key at `step` (default: the row's STEP_KEYS value, else the number of rows so far)."""
        from tensorboardX.proto.event_pb2 import Event
        from tensorboardX.summary import scalar

        if step is None:
            step = next((int(row[k]) for k in STEP_KEYS if k in row and math.isfinite(row[k])), self._rows)
        if self._writer is None:
            self._writer = self._open()
        now = time.time()
        for k, v in row.items():
            self._writer.write_event(Event(wall_time=now, step=step, summary=scalar(k, float(v))))
        self._writer.flush()
        self._rows += 1

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None


class CsvLog:
    """Append-only CSV of scalars; the header comes from the first row and widens when a later row brings
    new keys (earlier rows read NaN there).
    With `tensorboard` (default) every row also goes to a TensorBoardLog in the CSV's folder."""

    def __init__(self, path: str | pathlib.Path, resume: bool = False, tensorboard: bool = True):
        self.path = pathlib.Path(path)
        self.keys: list[str] | None = None
        if resume and self.path.exists():
            with self.path.open() as f:
                self.keys = next(csv.reader(f), None)
        elif self.path.exists():
            self.path.unlink()
        self.tb = TensorBoardLog(self.path.parent, self.path.stem, resume) if tensorboard else None

    def write(self, row: Mapping[str, float]) -> None:
        scalars = {k: float(np.asarray(v)) for k, v in row.items() if np.ndim(v) == 0}
        new = self.keys is None
        if new:
            self.keys = list(scalars)
        elif any(k not in self.keys for k in scalars):
            self._widen([k for k in scalars if k not in self.keys])
        values = [scalars.get(k, math.nan) for k in self.keys]
        with self.path.open("a", newline="") as f:
            w = csv.writer(f)
            if new:
                w.writerow(self.keys)
            w.writerow(values)
        if self.tb is not None:
            self.tb.write(dict(zip(self.keys, values)))

    def _widen(self, extra: list[str]) -> None:
        """New keys (e.g. a metric added to a run that is continued): extend the header, earlier rows get
        NaN there (rewritten atomically)."""
        with self.path.open() as f:
            rows = list(csv.reader(f))
        self.keys = self.keys + extra
        tmp = self.path.with_name(self.path.name + ".tmp")
        with tmp.open("w", newline="") as f:
            w = csv.writer(f)
            w.writerow(self.keys)
            w.writerows(r + ["nan"] * len(extra) for r in rows[1:])
        os.replace(tmp, self.path)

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
        last = {k: float(v) for k, v in zip(head, body[-1])} if body else {}
        if self.tb is not None:  # the resumed event file hides the dropped steps (module docstring)
            step = next((k for k in STEP_KEYS if k in head), None)
            self.tb.close()
            self.tb.purge_step = int(last.get(step, -1)) + 1 if step is not None else None
        return last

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
