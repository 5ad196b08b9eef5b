"""Where a tracker loses the fall-and-recovery subset, and whether its training could see it (issue #13: the
fall plateau). Rolls every segment of the set out on CPU MuJoCo (`eval.rollout`, the evaluator's protocol),
once with the early stop and once without (`fall_seconds` = inf), and reports per segment:

- phase labels of each reference frame from the reference pelvis height: `pre` (before the fall), `down`
  (pelvis < 0.3 m), `rise` (after the last down frame until it is above 0.6 m), `up` (standing again);
- where the first frame is lost (its phase, the reference pelvis height there, and which CR test failed:
  orientation, tilt error >= 1.2 rad, or height, error >= 0.3 m), the frames lost per phase, and the frames
  an early stop leaves unsimulated;
- without the early stop: the frames the evaluator fails on orientation, and how many of them each training
  tilt test would end (BeyondMimic's |g_z - g_z,ref| > 0.8 and the gravity-angle test,
  `envs.config.TerminationConfig.tilt_test`).

    python -m eval.fall_analysis --tracker checkpoints/tracker --motions data_cache/test_real.npz \\
        --out runs/fall_analysis

Writes results.md and results.json.
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

from envs.config import TerminationConfig
from heracles_jax import cli, metrics
from heracles_jax import rotations as rot

PHASES = ("pre", "down", "rise", "up")
# m: the reference pelvis on the ground (the fall_recovery view's `low`) / standing again (a little below the
# view's 0.65 m rise threshold, so the last frames of a rise count as up)
DOWN_Z, UP_Z = 0.3, 0.6


def phase_labels(z_ref: np.ndarray) -> np.ndarray:
    """Per reference frame: 'pre' before the first down frame (and between down frames), 'down' while the
    pelvis is below DOWN_Z, 'rise' after the last down frame until it is above UP_Z, 'up' from then on."""
    z = np.asarray(z_ref, np.float64)
    t = np.arange(len(z))
    down = z < DOWN_Z
    if not down.any():
        return np.full(len(z), "pre", dtype="<U4")
    last = int(np.flatnonzero(down).max())
    up_after = np.flatnonzero((t > last) & (z > UP_Z))
    rise_end = int(up_after.min()) if len(up_after) else len(z)
    return np.where(down, "down", np.where(t <= last, "pre", np.where(t < rise_end, "rise", "up")))


def tilt_tests(q: np.ndarray, q_ref: np.ndarray, term: TerminationConfig | None = None) -> dict:
    """Per frame: the evaluator's orientation failure (tilt error >= 1.2 rad) and whether each training tilt
    test of `term` would end it: 'gravity_z' (|g_z - g_z,ref| > root_tilt) and 'gravity_angle' (tilt error >
    tilt_angle; default: the training env's defaults)."""
    term = TerminationConfig() if term is None else term
    ang = np.asarray(rot.tilt_angle_error(np.asarray(q), np.asarray(q_ref)))
    gz = np.abs(np.asarray(rot.projected_gravity(np.asarray(q)))[:, 2]
                - np.asarray(rot.projected_gravity(np.asarray(q_ref)))[:, 2])
    return {"ori_failed": ang >= metrics.ORIENTATION_LIMIT, "gravity_z": gz > term.root_tilt,
            "gravity_angle": ang > term.tilt_angle}


def segment_row(name: str, z_ref: np.ndarray, errors: np.ndarray, stopped: bool) -> dict:
    """One segment's row from the protocol rollout: `errors` (simulated frames × [joint, height, ori, linvel,
    completed]) as `eval.rollout.Runner.run` returns them."""
    phase = phase_labels(z_ref)
    n, L = len(errors), len(z_ref)
    lost = errors[:, 4] <= 0.5
    first = int(np.flatnonzero(lost)[0]) if lost.any() else None
    cause = None
    if first is not None:
        ori, height = errors[first, 2] >= metrics.ORIENTATION_LIMIT, errors[first, 1] >= metrics.HEIGHT_LIMIT
        cause = "both" if ori and height else ("orientation" if ori else "height")
    return dict(segment=name, frames=L, simulated=n, stopped=bool(stopped), cr=float((~lost).sum() / L),
                first_lost=first, first_lost_phase=None if first is None else str(phase[first]),
                first_lost_z_ref=None if first is None else float(z_ref[first]), first_lost_test=cause,
                frames_by_phase={p: int(np.sum(phase == p)) for p in PHASES},
                lost_by_phase={p: int(np.sum(lost & (phase[:n] == p))) for p in PHASES})


def _rollouts(tracker_path: str, motions: list[str] | None, seed: int):
    """(segment, protocol result, no-stop result, reference qpos) for each fall-and-recovery segment."""
    from eval.observe import FRAME
    from eval.policy import load_tracker
    from eval.rollout import RolloutConfig, Runner
    from eval.sets import build_sets
    from heracles_jax.motion import load_motions

    lib, meta = load_motions(motions)
    segments = build_sets(lib, meta, ["fall_recovery"])["fall_recovery"]
    if not segments:
        raise ValueError(f"{motions or 'the synthetic corpus'}: no fall-and-recovery segment (pelvis from below "
                         f"{DOWN_Z} m back to standing)")
    runner = Runner(load_tracker(tracker_path))
    for c in segments:
        ref_qpos = np.asarray(FRAME.unpack(c.frames)["qpos"])
        yield (c, runner.run(c, RolloutConfig(), seed=seed),
               runner.run(c, RolloutConfig(record=True, fall_seconds=float("inf")), seed=seed), ref_qpos)


def analyse(tracker_path: str, motions: list[str] | None = None, seed: int = 0, log=print) -> dict:
    rows = []
    for c, res, free, ref_qpos in _rollouts(tracker_path, motions, seed):
        row = segment_row(c.name, ref_qpos[:, 2], res["errors"], res["stopped"])
        tests = tilt_tests(free["qpos"][:, 3:7], ref_qpos[:len(free["qpos"]), 3:7])
        bad = tests["ori_failed"]
        row.update(cr_no_stop=float(free["cr"]), ori_failed_no_stop=int(bad.sum()),
                   **{f"ended_by_{k}": int(np.sum(bad & tests[k])) for k in ("gravity_z", "gravity_angle")})
        rows.append(row)
        log(f"  {c.name}: CR {row['cr']:.2f} ({row['cr_no_stop']:.2f} without the stop), first lost "
            f"{row['first_lost_phase']} by {row['first_lost_test']}")
    return {"tracker": tracker_path, "motions": motions, "seed": seed, "segments": rows, "totals": totals(rows)}


def totals(rows: list[dict]) -> dict:
    frames = sum(r["frames"] for r in rows)
    ori = sum(r["ori_failed_no_stop"] for r in rows)
    first = [r for r in rows if r["first_lost"] is not None]
    return dict(segments=len(rows), frames=frames, stopped=sum(r["stopped"] for r in rows),
                unsimulated=sum(r["frames"] - r["simulated"] for r in rows),
                cr=sum(r["cr"] * r["frames"] for r in rows) / frames,
                cr_no_stop=sum(r["cr_no_stop"] * r["frames"] for r in rows) / frames,
                first_lost_phase={p: sum(r["first_lost_phase"] == p for r in first) for p in PHASES},
                first_lost_test={k: sum(r["first_lost_test"] == k for r in first)
                                 for k in ("orientation", "height", "both")},
                lost_by_phase={p: sum(r["lost_by_phase"][p] for r in rows) for p in PHASES},
                ori_failed_no_stop=ori,
                **{f"ended_by_{k}": sum(r[f"ended_by_{k}"] for r in rows) for k in ("gravity_z", "gravity_angle")})


def table(s: dict) -> str:
    t = s["totals"]
    lines = [f"# Fall-and-recovery analysis: {s['tracker']}", "",
             "| segment | frames | CR | CR, no stop | stopped | first lost: phase / z_ref / test "
             "| lost pre / down / rise / up | ori-failed (no stop) | ended by g_z / angle test |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in s["segments"]:
        first = "—" if r["first_lost"] is None else \
            f"{r['first_lost_phase']} / {r['first_lost_z_ref']:.2f} m / {r['first_lost_test']}"
        lost = " / ".join(str(r["lost_by_phase"][p]) for p in PHASES)
        lines.append(f"| {r['segment']} | {r['frames']} | {100 * r['cr']:.1f} % | {100 * r['cr_no_stop']:.1f} % | "
                     f"{'yes' if r['stopped'] else 'no'} | {first} | {lost} | {r['ori_failed_no_stop']} | "
                     f"{r['ended_by_gravity_z']} / {r['ended_by_gravity_angle']} |")
    ori = max(t["ori_failed_no_stop"], 1)
    gz, ga = t["ended_by_gravity_z"], t["ended_by_gravity_angle"]
    lines += ["", f"{t['segments']} segments, {t['frames']} frames: CR {100 * t['cr']:.1f} % "
              f"({100 * t['cr_no_stop']:.1f} % without the early stop); {t['stopped']} stopped early, "
              f"{t['unsimulated']} frames unsimulated; first loss by phase {t['first_lost_phase']}, by test "
              f"{t['first_lost_test']}; frames failed on orientation without the stop {t['ori_failed_no_stop']}, of "
              f"which training's g_z test ends {gz} ({100 * gz / ori:.0f} %), the gravity-angle test {ga} "
              f"({100 * ga / ori:.0f} %)."]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tracker", default="checkpoints/tracker", help="a tracker folder or policy.msgpack")
    p.add_argument("--motions", nargs="*", default=None, help="held-out motions (default: the synthetic corpus)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="runs/fall_analysis")
    a = p.parse_args(argv)
    with cli.bad_input():
        s = analyse(a.tracker, a.motions, a.seed)
    from eval import report

    report.write_md_json(a.out, s, table(s))
    print(table(s))


if __name__ == "__main__":
    sys.exit(cli.run(main))
