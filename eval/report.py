"""Tables and plots of an evaluation: markdown shaped like the paper's Tab. 4/5/6 (one row per method,
relative change vs a baseline method), the robustness curve (CR vs push size, PNG), JSON and CSV.

Aggregates are frame-weighted over clips (`heracles_jax.metrics.aggregate`). Relative change of a metric:
(value − baseline) / baseline, in percent; for CR ↑ is better, for the errors ↓.
"""

from __future__ import annotations

import csv
import json
import math
import pathlib
from collections.abc import Sequence
from typing import Any

import numpy as np

from heracles_jax import metrics

COLUMNS = (("cr", "CR (%) ↑", 100.0), ("joint_err", "E_joint (rad) ↓", 1.0),
           ("height_err", "E_height (m) ↓", 1.0), ("ori_err", "E_ori (rad) ↓", 1.0),
           ("linvel_err", "E_linvel (m/s) ↓", 1.0))
SET_TITLES = {
    "full": "Full test set (shape of the paper's Tab. 4)",
    "fall_recovery": "Fall-and-recovery subset (shape of Tab. 5)",
    "discretized": "Discretized references (piecewise-constant poses with abrupt jumps)",
}
CSV_FIELDS = ("set", "push", "method", "clip", "category", "frames", "simulated", "cr", "joint_err",
              "height_err", "ori_err", "linvel_err", "stopped", "unstable", "pushes", "wall_s", "sim_s")


def write_md_json(out: str | pathlib.Path, data: Any, md: str, indent: int = 1) -> dict[str, pathlib.Path]:
    """A probe's results.md (the markdown `md`) and results.json (`data`) in `out` (created); returns the paths."""
    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"md": out / "results.md", "json": out / "results.json"}
    paths["md"].write_text(md if md.endswith("\n") else md + "\n")
    paths["json"].write_text(json.dumps(data, indent=indent, default=float))
    return paths


def group(results: Sequence[dict]) -> dict[tuple[str, float, str], list[dict]]:
    """{(set, push, method): clip results} in first-seen order."""
    out: dict[tuple[str, float, str], list[dict]] = {}
    for r in results:
        out.setdefault((r["set"], float(r["push"]), r["method"]), []).append(r)
    return out


def aggregates(results: Sequence[dict]) -> list[dict]:
    """One row per (set, push, method): metrics.aggregate + speed (simulated s per rollout wall s)."""
    rows = []
    for (s, p, m), clips in group(results).items():
        agg = metrics.aggregate(clips)
        sim = sum(c["sim_s"] for c in clips)
        wall = sum(c["wall_s"] for c in clips)
        rows.append(dict(set=s, push=p, method=m, **agg, fell=sum(bool(c["stopped"]) for c in clips),
                         sim_s=sim, wall_s=wall, realtime=sim / wall if wall > 0 else float("nan")))
    return rows


def _fmt(v: float, scale: float) -> str:
    if not math.isfinite(v):
        return "—"
    return f"{v * scale:.1f}" if scale == 100.0 else f"{v:.3f}"


def _rel(v: float, base: float) -> str:
    if not (math.isfinite(v) and math.isfinite(base)) or base == 0:
        return ""
    return f" ({100.0 * (v - base) / abs(base):+.1f}%)"


def method_table(aggs: Sequence[dict], set_name: str, methods: Sequence[str], baseline: str | None,
                 push: float = 0.0) -> str:
    """Markdown table of one set: rows = methods, cells 'value (rel. change vs baseline)'."""
    rows = {a["method"]: a for a in aggs if a["set"] == set_name and a["push"] == push}
    if not rows:
        return ""
    base = rows.get(baseline) if baseline else None
    head = "| Method | " + " | ".join(c[1] for c in COLUMNS) + " |"
    lines = [head, "|" + "---|" * (len(COLUMNS) + 1)]
    for m in methods:
        if m not in rows:
            continue
        a = rows[m]
        cells = []
        for key, _, scale in COLUMNS:
            cell = _fmt(a[key], scale)
            if base is not None and m != baseline:
                cell += _rel(a[key], base[key])
            cells.append(cell)
        name = f"{m} (baseline)" if m == baseline and base is not None else m
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    any_row = next(iter(rows.values()))
    title = SET_TITLES.get(set_name, set_name)
    if push:
        title += f", pushes of {push:g} m/s"
    info = f"{any_row['clips']} clips, {any_row['frames'] / 50.0:.1f} s of reference"
    intro = f"### {title}\n\n{info}. Relative change vs **{baseline}** in parentheses.\n\n"
    return intro + "\n".join(lines) + "\n"


def robustness_table(aggs: Sequence[dict], set_name: str, methods: Sequence[str]) -> str:
    """CR (%) per method (rows) and push size (columns)."""
    pushes = sorted({a["push"] for a in aggs if a["set"] == set_name})
    if len(pushes) < 2:
        return ""
    cr = {(a["method"], a["push"]): a["cr"] for a in aggs if a["set"] == set_name}
    lines = ["| Method | " + " | ".join(f"{p:g} m/s" for p in pushes) + " |",
             "|" + "---|" * (len(pushes) + 1)]
    for m in methods:
        cells = [_fmt(cr.get((m, p), float("nan")), 100.0) for p in pushes]
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    return (f"### Robustness: CR (%) vs push size ({set_name} set)\n\n" + "\n".join(lines) + "\n")


SPEED_TITLE = "Evaluation speed (CPU MuJoCo + jitted JAX policy, compile excluded)"


def speed_table(aggs: Sequence[dict], methods: Sequence[str], title: str = SPEED_TITLE,
                unit: str = "× real time per worker core") -> str:
    lines = [f"| Method | motion simulated (s) | rollout wall time (s) | {unit} |",
             "|---|---|---|---|"]
    for m in methods:
        rows = [a for a in aggs if a["method"] == m]
        sim, wall = sum(a["sim_s"] for a in rows), sum(a["wall_s"] for a in rows)
        lines.append(f"| {m} | {sim:.1f} | {wall:.2f} | {sim / wall if wall else float('nan'):.1f} |")
    return f"### {title}\n\n" + "\n".join(lines) + "\n"


def markdown(aggs: Sequence[dict], methods: Sequence[str], baseline: str | None, header: str = "",
             push_set: str = "full", speed: tuple[str, str] | None = None) -> str:
    """`speed`: (title, unit) of the speed table (default: the CPU evaluator's)."""
    parts = [header] if header else []
    sets = list(dict.fromkeys(a["set"] for a in aggs))
    for s in sets:
        t = method_table(aggs, s, methods, baseline)
        if t:
            parts.append(t)
    rt = robustness_table(aggs, push_set, methods)
    if rt:
        parts.append(rt)
    parts.append(speed_table(aggs, methods, *(speed or ())))
    return "\n".join(parts)


def robustness_plot(aggs: Sequence[dict], set_name: str, methods: Sequence[str],
                    path: str | pathlib.Path) -> bool:
    """CR vs push size, one line per method; returns False (no file) with fewer than two push sizes."""
    pts = [a for a in aggs if a["set"] == set_name]
    if len({a["push"] for a in pts}) < 2:
        return False
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 4))
    for m in methods:
        xs = sorted((a["push"], a["cr"]) for a in pts if a["method"] == m)
        if xs:
            ax.plot([x for x, _ in xs], [100 * y for _, y in xs], marker="o", label=m)
    ax.set_xlabel("push size (m/s, horizontal root velocity kick)")
    ax.set_ylabel("completion rate (%)")
    ax.set_ylim(-2, 102)
    ax.set_title(f"Robustness to pushes ({set_name} set)")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def _clean(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items() if not isinstance(v, np.ndarray)}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def write_json(path: str | pathlib.Path, payload: dict) -> None:
    pathlib.Path(path).write_text(json.dumps(_clean(payload), indent=2))


def write_csv(path: str | pathlib.Path, results: Sequence[dict], aggs: Sequence[dict]) -> None:
    """One row per clip result, then one 'ALL' row per (set, push, method) aggregate."""
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=CSV_FIELDS, extrasaction="ignore")
        w.writeheader()
        for r in results:
            w.writerow(r)
        for a in aggs:
            w.writerow(dict(a, clip="ALL", category="", simulated="", stopped=a["fell"], unstable="",
                            pushes=""))


def write_all(out: str | pathlib.Path, results: Sequence[dict], methods: Sequence[str], baseline: str | None,
              meta: dict, push_set: str = "full", header: str = "",
              speed: tuple[str, str] | None = None) -> dict[str, pathlib.Path]:
    """results.md / results.json / results.csv (+ robustness.png) in `out`; returns the paths."""
    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    aggs = aggregates(results)
    paths = {"md": out / "results.md", "json": out / "results.json", "csv": out / "results.csv"}
    paths["md"].write_text(markdown(aggs, methods, baseline, header, push_set, speed))
    write_json(paths["json"], dict(meta=meta, methods=list(methods), baseline=baseline, aggregates=aggs,
                                   clips=list(results)))
    write_csv(paths["csv"], results, aggs)
    if robustness_plot(aggs, push_set, methods, out / "robustness.png"):
        paths["png"] = out / "robustness.png"
    return paths
