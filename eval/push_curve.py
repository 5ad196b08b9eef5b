"""CR against push size pooled over several evaluations (issue #16 item 3): the `results.json` of `eval.sim2sim`
or `eval.mjx_eval` runs that differ only in their push directions (`--seed`, or `--push-repeats` draws inside
one MJX run) become one curve per method with the pushes actually applied counted, so a table can say how
many pushes stand behind each point.

    python -m eval.push_curve runs/eval_push_seed0/results.json runs/eval_push_seed1/results.json \
        --set full --out runs/push_curve

Per (method, push size): CR over every pooled rollout (frame-weighted, as `heracles_jax.metrics.aggregate`),
the rollouts and pushes behind it, and the spread of the per-file CRs (min–max; a single file gives none).
The unpushed column is the same in every file (the seed only draws push directions): it is pooled once per
file like the others, which leaves its CR unchanged.

Each method's difference from a baseline (`--baseline`, default iFSQ when present, else the first method) at
each push size comes with a paired bootstrap over windows (`--bootstrap` resamples, 0 turns it off): every
rollout of a window (all files, all direction draws) stays together, and one resample of the windows serves
both methods, so the interval reflects which windows the corpus happens to hold, not only the push draws.
Writes push_curve.md, push_curve.json and push_curve.png; `--save-clips POOL.json.gz` also keeps the pooled
rollouts (the fields read here, floats to 6 digits) in a file small enough to commit, which this tool reads
back to the same tables.
"""

from __future__ import annotations

import argparse
import gzip
import json
import pathlib
import sys
from collections.abc import Sequence

import numpy as np

from eval import bootstrap, report
from heracles_jax import cli, metrics

CLIP_KEYS = ("method", "set", "push", "clip", "repeat", "cr", "frames", "pushes", "simulated", "stopped", "source",
             "joint_err", "height_err", "ori_err", "linvel_err")  # what metrics.aggregate and the tables read


def load_clips(path: str | pathlib.Path, set_name: str) -> list[dict]:
    """The clip results of `set_name` in one results.json (sim2sim's or mjx_eval's), tagged with the file; or
    in a pool saved by --save-clips (`.json.gz`), whose clips keep the files they came from."""
    p = pathlib.Path(path)
    try:
        data = json.loads(gzip.decompress(p.read_bytes()) if p.suffix == ".gz" else p.read_text())
    except (OSError, EOFError, ValueError) as e:  # missing, not gzip, truncated, not JSON
        raise ValueError(f"{p}: cannot read it as a results file ({e})") from None
    if "clips" not in data:
        raise ValueError(f"{p}: not an evaluation results.json (no 'clips')")
    clips = [dict(c, source=c.get("source", str(p))) for c in data["clips"] if c.get("set") == set_name]
    if not clips:
        raise ValueError(f"{p}: no rollouts of the {set_name!r} set")
    return clips


def curve(clips: Sequence[dict]) -> list[dict]:
    """One row per (method, push): pooled CR, rollouts, pushes and the per-file CR range, in first-seen order."""
    rows = []
    for (_, p, m), cs in report.group(clips).items():  # one set: load_clips reads one
        per_file = {}
        for c in cs:
            per_file.setdefault(c["source"], []).append(c)
        crs = [metrics.aggregate(v)["cr"] for v in per_file.values()]
        rows.append(dict(method=m, push=p, set=cs[0]["set"], **metrics.aggregate(cs), rollouts=len(cs),
                         pushes=int(sum(c.get("pushes", 0) for c in cs)), files=len(per_file),
                         cr_min=min(crs), cr_max=max(crs)))
    return rows


def paired_delta(clips: Sequence[dict], baseline: str, samples: int = 10000, seed: int = 0) -> list[dict]:
    """Per (method other than `baseline`, push): CR(method) - CR(baseline) over the windows both ran, frame-
    weighted as metrics.aggregate, with the 2.5 / 97.5 percentiles of `samples` paired window resamples
    (`eval.bootstrap`, each row with the same `seed`: the numbers `eval.campaign` gives the same pair)."""
    sums, rows = bootstrap.window_sums(clips), []
    for (m, p), per in sums.items():
        base = sums.get((baseline, p))
        if m == baseline or base is None:
            continue
        ci = bootstrap.cr_interval(per, base, samples, seed)
        rows.append(dict(method=m, baseline=baseline, push=p, windows=ci["windows"], delta=ci["value"],
                         lo=ci["lo"], hi=ci["hi"]))
    return rows


def delta_table(rows: Sequence[dict]) -> str:
    methods = list(dict.fromkeys(r["method"] for r in rows))
    sizes = sorted({r["push"] for r in rows})
    at = {(r["method"], r["push"]): r for r in rows}

    def cell(r):
        ci = f" [{100 * r['lo']:+.1f}, {100 * r['hi']:+.1f}]" if np.isfinite(r["lo"]) else ""
        return f"{100 * r['delta']:+.1f}{ci}"

    lines = ["| Method | " + " | ".join(f"{p:g} m/s" for p in sizes) + " |", "|" + "---|" * (len(sizes) + 1)]
    lines += [f"| {m} | " + " | ".join(cell(at[(m, p)]) if (m, p) in at else "–" for p in sizes) + " |"
              for m in methods]
    return "\n".join(lines)


def table(rows: Sequence[dict]) -> str:
    methods = list(dict.fromkeys(r["method"] for r in rows))
    sizes = sorted({r["push"] for r in rows})
    at = {(r["method"], r["push"]): r for r in rows}
    lines = ["| Method | " + " | ".join(f"{p:g} m/s" for p in sizes) + " |", "|" + "---|" * (len(sizes) + 1)]
    for m in methods:
        cells = []
        for p in sizes:
            r = at.get((m, p))
            if r is None:
                cells.append("–")
                continue
            spread = f" ({100 * r['cr_min']:.1f}–{100 * r['cr_max']:.1f})" if r["files"] > 1 else ""
            cells.append(f"{100 * r['cr']:.1f}{spread}")
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    lines += ["", "Pushes applied (a rollout stops 2 s after it fails, so fewer at larger sizes):", "",
              lines[0], lines[1]]
    for m in methods:
        lines.append(f"| {m} | " + " | ".join(str(at[(m, p)]["pushes"]) if (m, p) in at else "–"
                                              for p in sizes) + " |")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("results", nargs="+", help="results.json files of eval.sim2sim / eval.mjx_eval")
    p.add_argument("--set", default="full", help="the pushed set (default full)")
    p.add_argument("--baseline", default=None, help="the method the others are compared with (default iFSQ if "
                   "present, else the first)")
    p.add_argument("--bootstrap", type=int, default=10000, help="paired window resamples for the CIs (0: none)")
    p.add_argument("--seed", type=int, default=0, help="the bootstrap's seed")
    p.add_argument("--out", default="runs/push_curve")
    p.add_argument("--save-clips", default=None, metavar="FILE.json.gz",
                   help="also save the pooled rollouts (the fields this tool reads) to a gzip JSON it can read back")
    a = p.parse_args(argv)
    if a.save_clips and not a.save_clips.endswith(".json.gz"):
        p.error(f"--save-clips {a.save_clips!r}: the file name must end in .json.gz")
    if a.bootstrap < 0:
        p.error(f"--bootstrap must be >= 0, got {a.bootstrap}")
    with cli.bad_input((ValueError, OSError, KeyError, json.JSONDecodeError)):
        clips = [c for path in a.results for c in load_clips(path, a.set)]
    rows = curve(clips)
    methods = list(dict.fromkeys(r["method"] for r in rows))
    baseline = a.baseline or ("iFSQ" if "iFSQ" in methods else methods[0])
    if baseline not in methods:
        p.error(f"--baseline {baseline!r} is not among the methods {methods}")
    deltas = paired_delta(clips, baseline, a.bootstrap, a.seed)
    out = pathlib.Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    sources = list(dict.fromkeys(c["source"] for c in clips))
    text = (f"CR (%) vs push size, {a.set} set, pooled over {len(sources)} file(s) (per-file range in "
            f"parentheses).\n\n" + table(rows) + "\n")
    if deltas:
        ci = f", 95 % paired bootstrap CI over windows ({a.bootstrap} resamples)" if a.bootstrap else ""
        text += f"\nCR difference from {baseline} (points){ci}:\n\n" + delta_table(deltas) + "\n"
    (out / "push_curve.md").write_text(text)
    report.write_json(out / "push_curve.json", {"results": list(a.results), "set": a.set, "rows": rows,
                                                "baseline": baseline, "bootstrap": a.bootstrap, "deltas": deltas})
    report.robustness_plot(rows, a.set, methods, out / "push_curve.png")
    if a.save_clips:
        short = lambda v: float(f"{v:.6g}") if isinstance(v, float) else v  # noqa: E731  (6 digits: half the size)
        pool = {"meta": {"set": a.set, "sources": sources},
                "clips": [{k: short(c[k]) for k in CLIP_KEYS if k in c} for c in clips]}
        pathlib.Path(a.save_clips).parent.mkdir(parents=True, exist_ok=True)
        pathlib.Path(a.save_clips).write_bytes(gzip.compress(json.dumps(pool, separators=(",", ":")).encode(), 9))
    print(text)


if __name__ == "__main__":
    sys.exit(cli.run(main))
