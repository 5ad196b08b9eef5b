"""Training curves of several tracker runs side by side, against wall-clock seconds and env steps.

    python -m train.compare_runs runs/sched_paper runs/sched_fast --out runs/sched_compare

Issue #13 item 1: a faster update schedule may become a named preset only if it learns at least as fast per
wall-clock second. This reads each run's metrics.csv (`train.tracker` logs `wall_s`: seconds since the run's
start, build and compiles included, continued across `--resume`) and writes to --out:
- compare.png: each --metric against wall_s (top) and against env_steps (bottom), one line per run;
- compare.md / compare.json: per run the final env steps, wall seconds and steady env steps/s (between the
  first and the last logged row, so without the first compile), and for each metric the first wall second
  and env step at which the run reaches each --levels fraction of the best value that all runs reach
  (higher is better; for a metric where lower is better, name it with a leading '-': `--metric=-env/...`).
  "Learns at least as fast per wall-clock second" reads: at every level, its wall seconds are no larger.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
from collections.abc import Mapping, Sequence

import numpy as np

from heracles_jax import cli, runlog

DEFAULT_METRICS = ("episode/score", "episode/length", "episode/return")


def load_run(folder: pathlib.Path) -> dict[str, np.ndarray]:
    """A run's metrics.csv columns; a clear error when it is missing or lacks wall_s / env_steps."""
    path = pathlib.Path(folder) / "metrics.csv"
    if not path.is_file():
        raise cli.BadInputError(f"{path}: no metrics.csv (a train.tracker run folder?)")
    try:
        data = runlog.CsvLog(path, resume=True, tensorboard=False).read()
    except (ValueError, IndexError) as e:
        raise cli.BadInputError(f"{path}: not a readable metrics table ({e})") from e
    missing = [k for k in ("wall_s", "env_steps") if k not in data]
    if missing or len(data.get("wall_s", ())) == 0:
        raise cli.BadInputError(f"{path}: no rows with {', '.join(missing) or 'wall_s'}")
    return data


def first_reach(x: np.ndarray, y: np.ndarray, level: float) -> float | None:
    """The first x at which y >= level (None if never)."""
    hit = np.nonzero(y >= level)[0]
    return float(x[hit[0]]) if hit.size else None


def compare(runs: Mapping[str, Mapping[str, np.ndarray]], metrics: Sequence[str],
            levels: Sequence[float]) -> dict:
    """The summary of the module docstring (compare.json)."""
    out: dict = {"runs": {}, "metrics": {}}
    for name, d in runs.items():
        w, s = d["wall_s"], d["env_steps"]
        rate = float((s[-1] - s[0]) / (w[-1] - w[0])) if len(w) > 1 and w[-1] > w[0] else None
        out["runs"][name] = dict(env_steps=float(s[-1]), wall_s=float(w[-1]), steady_env_steps_per_s=rate)
    for m in metrics:
        key, sign = (m[1:], -1.0) if m.startswith("-") else (m, 1.0)
        if not all(key in d for d in runs.values()):
            continue
        curves = {n: sign * np.asarray(d[key], float) for n, d in runs.items()}
        common = min(float(np.nanmax(c)) for c in curves.values())  # the best value every run reaches
        base = min(float(np.nanmin(c)) for c in curves.values())
        rows = {}
        for lv in levels:
            target = base + lv * (common - base)
            rows[f"{lv:g}"] = {n: dict(value=sign * target, wall_s=first_reach(runs[n]["wall_s"], c, target),
                                       env_steps=first_reach(runs[n]["env_steps"], c, target))
                               for n, c in curves.items()}
        out["metrics"][m] = rows
    return out


def markdown(summary: Mapping) -> str:
    lines = ["| run | env steps | wall s | steady env steps/s |", "|---|---|---|---|"]
    for n, r in summary["runs"].items():
        rate = f"{r['steady_env_steps_per_s']:,.0f}" if r["steady_env_steps_per_s"] else "-"
        lines.append(f"| {n} | {r['env_steps']:,.0f} | {r['wall_s']:,.0f} | {rate} |")
    for m, rows in summary["metrics"].items():
        names = list(summary["runs"])
        lines += ["", f"**{m}**: first wall s (env steps) at each level of the range all runs reach", "",
                  "| level | value | " + " | ".join(names) + " |", "|---|---|" + "---|" * len(names)]
        for lv, per in rows.items():
            cells = [f"{per[n]['wall_s']:,.0f} ({per[n]['env_steps']:,.0f})" if per[n]["wall_s"] is not None
                     else "-" for n in names]
            lines.append(f"| {lv} | {per[names[0]]['value']:.4g} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def plot(runs: Mapping[str, Mapping[str, np.ndarray]], metrics: Sequence[str], path: pathlib.Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = [m.lstrip("-") for m in metrics if all(m.lstrip("-") in d for d in runs.values())]
    fig, axes = plt.subplots(2, max(1, len(keys)), figsize=(4.5 * max(1, len(keys)), 6.4), squeeze=False)
    for j, key in enumerate(keys):
        for name, d in runs.items():
            for i, x in enumerate(("wall_s", "env_steps")):
                axes[i, j].plot(d[x], d[key], label=name)
                axes[i, j].set_xlabel(x, fontsize=8)
                axes[i, j].set_title(key, fontsize=9)
                axes[i, j].grid(alpha=0.3)
    axes[0, 0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def main(argv: Sequence[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", help="run folders (NAME=DIR to name one)")
    p.add_argument("--metric", nargs="+", action="extend", default=None,
                   help=f"metrics to compare (default {' '.join(DEFAULT_METRICS)}); repeatable, and a lower-is-better "
                        f"one is given as --metric=-NAME (a bare -NAME would read as a flag)")
    p.add_argument("--levels", nargs="+", type=float, default=[0.5, 0.8, 0.9, 0.95])
    p.add_argument("--out", default="runs/compare")
    a = p.parse_args(argv)
    runs = {}
    for r in a.runs:
        name, _, folder = r.rpartition("=") if "=" in r else (pathlib.Path(r).name, "", r)
        runs[name] = load_run(pathlib.Path(folder))
    out = pathlib.Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    metrics = a.metric or list(DEFAULT_METRICS)
    summary = compare(runs, metrics, a.levels)
    (out / "compare.json").write_text(json.dumps(summary, indent=1))
    (out / "compare.md").write_text(markdown(summary))
    plot(runs, metrics, out / "compare.png")
    print(markdown(summary))


if __name__ == "__main__":
    sys.exit(cli.run(main))
