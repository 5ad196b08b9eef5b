"""CPU-vs-MJX agreement of two evaluations of the same methods, clips and seeds:
`python -m eval.mjx_agreement CPU/results.json MJX/results.json` (eval.sim2sim vs eval.mjx_eval outputs).

Per (set, push, method): the aggregate CR of each evaluator and their difference (points), and over the
rollouts both ran (matched by clip name and push repeat: eval.sim2sim's rollouts are repeat 0; MJX repeats
without a CPU counterpart are left out) the mean and max |ΔCR| per window and how many windows differ by
more than `--window-tol` points.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
from collections.abc import Sequence

from heracles_jax import cli, metrics


def _clips(path: str | pathlib.Path) -> list[dict]:
    return json.loads(pathlib.Path(path).read_text())["clips"]


def compare(cpu: Sequence[dict], mjx: Sequence[dict], window_tol: float = 5.0) -> list[dict]:
    """One row per (set, push, method) present in both: CR (%) of each, ΔCR, per-window |ΔCR| stats, the
    early stops of each and `fall_flips` (windows stopped in one simulator only)."""
    key = lambda r: (r["set"], float(r["push"]), r["method"])  # noqa: E731
    a = {(key(r), r["clip"], r.get("repeat", 0)): r for r in cpu}
    b = {(key(r), r["clip"], r.get("repeat", 0)): r for r in mjx}
    rows = []
    for g in dict.fromkeys(k[0] for k in a):
        pairs = [(a[k], b[k]) for k in a if k[0] == g and k in b]
        if not pairs:
            continue
        ca = metrics.aggregate([p for p, _ in pairs])["cr"]
        cb = metrics.aggregate([q for _, q in pairs])["cr"]
        d = [100 * abs(p["cr"] - q["cr"]) for p, q in pairs]
        rows.append(dict(set=g[0], push=g[1], method=g[2], windows=len(pairs), cr_cpu=100 * ca,
                         cr_mjx=100 * cb, delta=100 * (cb - ca), window_mean_abs=sum(d) / len(d),
                         window_max_abs=max(d), windows_over_tol=sum(x > window_tol for x in d),
                         stopped_cpu=sum(bool(p["stopped"]) for p, _ in pairs),
                         stopped_mjx=sum(bool(q["stopped"]) for _, q in pairs),
                         fall_flips=sum(bool(p["stopped"]) != bool(q["stopped"]) for p, q in pairs)))
    return rows


def table(rows: Sequence[dict], window_tol: float = 5.0) -> str:
    lines = ["| set | push (m/s) | method | windows | CR CPU (%) | CR MJX (%) | Δ (pts) | mean |Δ| per window | "
             f"max |Δ| | windows > {window_tol:g} pts | fell CPU / MJX | fell in one only |", "|" + "---|" * 12]
    for r in rows:
        lines.append(f"| {r['set']} | {r['push']:g} | {r['method']} | {r['windows']} | {r['cr_cpu']:.1f} | "
                     f"{r['cr_mjx']:.1f} | {r['delta']:+.1f} | {r['window_mean_abs']:.1f} | "
                     f"{r['window_max_abs']:.1f} | {r['windows_over_tol']} | {r['stopped_cpu']} / "
                     f"{r['stopped_mjx']} | {r['fall_flips']} |")
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m eval.mjx_agreement", description=__doc__.split("\n\n")[0])
    p.add_argument("cpu", help="results.json of eval.sim2sim")
    p.add_argument("mjx", help="results.json of eval.mjx_eval")
    p.add_argument("--window-tol", type=float, default=5.0, help="per-window |ΔCR| (points) counted as over")
    p.add_argument("--out", default=None, help="write the table (markdown) and rows (json) here")
    args = p.parse_args(argv)
    with cli.bad_input((OSError, KeyError, ValueError)):
        rows = compare(_clips(args.cpu), _clips(args.mjx), args.window_tol)
    if not rows:
        raise SystemExit("error: no (set, push, method, clip) in common")
    md = table(rows, args.window_tol)
    print(md)
    if args.out:
        out = pathlib.Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "agreement.md").write_text(md)
        (out / "agreement.json").write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(cli.run(main))
