"""The training campaign's held-out curve (issue #13): CR against env steps, one row per evaluated increment.

    python -m eval.campaign --results runs/eval/results.json --method "iFSQ 1301" \
        --tracker checkpoints/tracker --csv checkpoints/tracker/campaign.csv

appends the method's full-set and fall-and-recovery CR, E_joint and the pushed CRs of a `eval.sim2sim`
results.json, with the tracker's env steps (from its learner.json, else --env-steps), to the CSV (a row of
the same env steps is replaced) and redraws `<csv>.png`. The full-set and fall-and-recovery CRs come with a
95 % interval from resampling the set's windows (`eval.bootstrap`; blank for a results.json without clips):
the plot's error bars, which say how large an increment the held-out set can tell from noise.
"""

from __future__ import annotations

import argparse
import csv
import json
import pathlib
import sys
from collections.abc import Sequence

from eval import bootstrap
from heracles_jax import cli

FIELDS = ("env_steps", "iteration", "method", "full_cr", "fall_recovery_cr", "discretized_cr", "full_joint_err",
          "push_0.5_cr", "push_1_cr", "push_1.5_cr", "corpus", "note",
          "full_cr_lo", "full_cr_hi", "fall_recovery_cr_lo", "fall_recovery_cr_hi",
          "previous", "full_cr_delta", "full_cr_delta_lo", "full_cr_delta_hi",
          "fall_recovery_cr_delta", "fall_recovery_cr_delta_lo", "fall_recovery_cr_delta_hi")
SETS = ("full", "fall_recovery")  # the sets whose CR gets intervals


def row_of(results: dict, method: str, previous: str | None = None) -> dict[str, object]:
    """The campaign row of `method` in an eval.sim2sim results.json (CRs in %); with `previous` (the last
    increment's tracker, evaluated in the same results) also the paired difference from it and its interval."""
    for m in (method, previous):
        if m is not None and m not in results["methods"]:
            raise ValueError(f"method {m!r} not in the results (have {results['methods']})")
    agg = {(a["set"], float(a["push"])): a for a in results["aggregates"] if a["method"] == method}

    def cr(set_name: str, push: float = 0.0) -> float:
        a = agg.get((set_name, push))
        return round(100.0 * a["cr"], 2) if a else float("nan")

    full = agg.get(("full", 0.0))
    return {**_intervals(results, method, previous), "method": method, "full_cr": cr("full"),
            "fall_recovery_cr": cr("fall_recovery"),
            "discretized_cr": cr("discretized"), "full_joint_err": round(full["joint_err"], 4) if full else "",
            "push_0.5_cr": cr("full", 0.5), "push_1_cr": cr("full", 1.0), "push_1.5_cr": cr("full", 1.5),
            "corpus": results["meta"].get("corpus", "")}


def _intervals(results: dict, method: str, previous: str | None = None, samples: int = 10000) -> dict[str, object]:
    """95 % window-bootstrap bounds (in %) of the unpushed full-set and fall-and-recovery CR and, with
    `previous`, of the paired difference from that method (blank where the results hold no clips)."""
    sums = {name: bootstrap.window_sums([c for c in results.get("clips", ()) if c["set"] == name
                                         and float(c["push"]) == 0.0]) for name in SETS}
    out: dict[str, object] = {"previous": previous or ""}
    pct = lambda v: round(100 * v, 2)  # noqa: E731
    for set_name, by in sums.items():
        mine, base = by.get((method, 0.0)), by.get((previous, 0.0))
        if mine is None:
            continue
        ci = bootstrap.cr_interval(mine, samples=samples)
        out[f"{set_name}_cr_lo"], out[f"{set_name}_cr_hi"] = pct(ci["lo"]), pct(ci["hi"])
        if base is not None:
            d = bootstrap.cr_interval(mine, base, samples=samples)
            key = f"{set_name}_cr_delta"
            out[key], out[key + "_lo"], out[key + "_hi"] = pct(d["value"]), pct(d["lo"]), pct(d["hi"])
    return out


def append(csv_path: pathlib.Path, row: dict[str, object]) -> list[dict[str, str]]:
    rows = list(csv.DictReader(csv_path.open())) if csv_path.is_file() else []
    rows = [r for r in rows if int(float(r["env_steps"])) != int(row["env_steps"])] + [
        {k: str(row.get(k, "")) for k in FIELDS}]
    rows.sort(key=lambda r: float(r["env_steps"]))
    with csv_path.open("w", newline="") as f:
        w = csv.DictWriter(f, FIELDS)
        w.writeheader()
        w.writerows(rows)
    return rows


def plot(rows: Sequence[dict[str, str]], png: pathlib.Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = [float(r["env_steps"]) / 1e6 for r in rows]
    fig, ax = plt.subplots(figsize=(6, 3.6))
    for key, label in (("full_cr", "full set"), ("fall_recovery_cr", "fall-and-recovery"),
                       ("discretized_cr", "discretized"), ("push_1_cr", "full set, push 1 m/s")):
        (line,) = ax.plot(x, [float(r[key]) for r in rows], "o-", label=label)
        bars = [(xi, float(r[key]), float(r[key + "_lo"]), float(r[key + "_hi"])) for xi, r in zip(x, rows)
                if r.get(key + "_lo")]
        if bars:  # the 95 % window-bootstrap interval, where the results had clips
            xs, ys, lo, hi = map(list, zip(*bars))
            ax.errorbar(xs, ys, yerr=[[y - v for y, v in zip(ys, lo)], [v - y for y, v in zip(ys, hi)]],
                        fmt="none", ecolor=line.get_color(), capsize=3, alpha=0.7)
    ax.set_xlabel("env steps (M)")
    ax.set_ylabel("held-out CR (%)")
    ax.set_ylim(0, 100)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("iFSQ tracker: held-out completion rate vs training")
    fig.tight_layout()
    fig.savefig(png, dpi=120)
    plt.close(fig)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--results", required=True, help="an eval.sim2sim results.json")
    p.add_argument("--method", required=True, help="the row of the tracker in that results.json")
    p.add_argument("--tracker", default=None, help="tracker folder whose learner.json gives the env steps")
    p.add_argument("--env-steps", type=int, default=None)
    p.add_argument("--iteration", type=int, default=None)
    p.add_argument("--note", default="")
    p.add_argument("--previous", default=None, help="the previous increment's row in the same results.json: "
                   "adds the paired CR difference from it with its 95 %% interval")
    p.add_argument("--csv", default="checkpoints/tracker/campaign.csv")
    a = p.parse_args(argv)
    steps, it = a.env_steps, a.iteration
    if a.tracker:
        extra = json.loads((pathlib.Path(a.tracker) / "learner.json").read_text())["extra"]
        steps, it = extra["env_steps"], extra["iteration"]
    if steps is None:
        p.error("give --tracker (with a learner.json) or --env-steps")
    with cli.bad_input((ValueError, KeyError, OSError)):
        row = dict(row_of(json.loads(pathlib.Path(a.results).read_text()), a.method, a.previous), env_steps=steps,
                   iteration=it if it is not None else "", note=a.note)
    csv_path = pathlib.Path(a.csv)
    rows = append(csv_path, row)
    plot(rows, csv_path.with_suffix(".png"))
    print(f"{csv_path}: {len(rows)} rows; plot {csv_path.with_suffix('.png')}")
    return 0


if __name__ == "__main__":
    sys.exit(cli.run(main))
