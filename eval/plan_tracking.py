"""Closed-loop plan tracking (issue #12 hypothesis (f)): does the tracker follow the reference it is shown?

    python -m eval.plan_tracking --motions data_cache/test_real.npz \\
        --method iFSQ=checkpoints/tracker --method Heracles=checkpoints/tracker+checkpoints/generator

For each method, CPU MuJoCo rollouts (no pushes, seed 0) of the first `--per-category` full-set windows of
each `--categories` category; per control step t, 29-joint L2 distances of
- the robot's next pose q(t+1) to the frame the tracker was shown for t+1 (window row 1 at step t),
- q(t+1) to the library frame t+1,
- that shown frame to the current pose q(t) (how far the reference asks the robot to move),
averaged over every step of every window, and the joints with the largest mean offset q − library. For a
tracker alone the shown frame is the library's. Writes a markdown table and JSON into --out.
"""

from __future__ import annotations

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import argparse  # noqa: E402
import json  # noqa: E402
import pathlib  # noqa: E402
from collections.abc import Sequence  # noqa: E402

import numpy as np  # noqa: E402

from eval.observe import FRAME, WIN  # noqa: E402
from eval.sets import ClipRef  # noqa: E402
from heracles_jax import robot  # noqa: E402

COLUMNS = ("cr", "to_shown", "to_library", "shown_step")


def pick_clips(clips: Sequence[ClipRef], categories: Sequence[str], per_category: int) -> list[ClipRef]:
    """The first `per_category` windows of each category, in set order."""
    out = []
    for cat in categories:
        out += [c for c in clips if c.category == cat][:per_category]
    return out


def step_distances(qpos_joints: np.ndarray, windows: np.ndarray, library_joints: np.ndarray) -> dict:
    """Per-step distances of one rollout: qpos_joints (n, 29), windows (n, W, 71), library_joints (n, 29)."""
    n = len(qpos_joints) - 1
    shown = windows[:n, 1, WIN.slices()["joint_pos"][0]]
    offset = qpos_joints[1:] - library_joints[1:n + 1]
    return dict(to_shown=np.linalg.norm(qpos_joints[1:] - shown, axis=1), to_library=np.linalg.norm(offset, axis=1),
                shown_step=np.linalg.norm(shown - qpos_joints[:n], axis=1), joint_offset=offset)


def largest_offsets(offsets: np.ndarray, names: Sequence[str], k: int = 6) -> list[tuple[str, float, float]]:
    """The k joints with the largest mean offset to the library, (name, mean, rms) in rad."""
    mean, rms = offsets.mean(0), np.sqrt(np.square(offsets).mean(0))
    order = np.argsort(-np.abs(mean))[:k]
    return [(names[i], float(mean[i]), float(rms[i])) for i in order]


def measure(session, spec, clips: Sequence[ClipRef]) -> dict[str, float]:
    from eval.rollout import RolloutConfig

    r = session.runner(spec, clips[0])
    adr = np.asarray(r.observer.spec.qpos_adr)
    jf = FRAME.slices()["joint_pos"][0]
    parts: dict[str, list] = {k: [] for k in (*COLUMNS[1:], "joint_offset")}
    crs = []
    for c in clips:
        res = r.run(c, RolloutConfig(record=True, record_windows=True))
        q = res["qpos"][:, adr]
        for k, v in step_distances(q, res["windows"], c.frames[:, jf]).items():
            parts[k].append(v)
        crs.append(res["cr"])
    offsets = np.concatenate(parts.pop("joint_offset"))
    return dict(cr=float(np.mean(crs)), **{k: float(np.mean(np.concatenate(v))) for k, v in parts.items()},
                largest_joint_offsets=largest_offsets(offsets, robot.JOINT_NAMES))


def table(rows: dict[str, dict]) -> str:
    lines = ["| method | CR | robot(t+1) vs shown frame | robot(t+1) vs library | shown frame vs robot(t) |",
             "|---|---|---|---|---|"]
    for name, r in rows.items():
        lines.append(f"| {name} | {100 * r['cr']:.1f} % | {r['to_shown']:.3f} rad | {r['to_library']:.3f} rad "
                     f"| {r['shown_step']:.3f} rad |")
    lines.append("\nLargest mean joint offsets to the library, robot − reference (mean / rms, rad):\n")
    for name, r in rows.items():
        top = ", ".join(f"{j.removesuffix('_joint')} {m:+.2f} / {q:.2f}" for j, m, q in r["largest_joint_offsets"])
        lines.append(f"- {name}: {top}")
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--motions", required=True, help="held-out motion cache or files")
    p.add_argument("--method", action="append", required=True, help="NAME=TRACKER[+GENERATOR][@k=v,...]")
    p.add_argument("--categories", nargs="+", default=["walk", "dance", "fight", "run", "jumps"])
    p.add_argument("--per-category", type=int, default=3)
    p.add_argument("--out", default="runs/plan_tracking")
    a = p.parse_args(argv)
    from eval import parallel
    from eval.policy import parse_method
    from eval.sets import build_sets
    from heracles_jax import cli
    from heracles_jax.motion import load_motions

    with cli.bad_input(ValueError):
        specs = [parse_method(m) for m in a.method]
    with cli.bad_input(prefix="--motions: "):
        lib, meta = load_motions([a.motions])
    clips = pick_clips(build_sets(lib, meta, ["full"])["full"], a.categories, a.per_category)
    if not clips:
        raise SystemExit(f"error: no full-set window of the categories {a.categories} in {a.motions}")
    session = parallel.Session()
    rows = {s.name: measure(session, s, clips) for s in specs}
    out = pathlib.Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    md = f"{len(clips)} windows: {', '.join(c.name for c in clips)}\n\n" + table(rows)
    (out / "plan_tracking.md").write_text(md)
    (out / "plan_tracking.json").write_text(json.dumps(dict(clips=[c.name for c in clips], rows=rows), indent=1))
    print(md)
    return 0


if __name__ == "__main__":
    import sys

    from heracles_jax import cli

    sys.exit(cli.run(main))
