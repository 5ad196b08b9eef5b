"""Can the tracker stand up? (issue #13: the fall plateau.) Every get-up of a corpus is rolled out on CPU
MuJoCo (`eval.rollout`) from a start ON the reference, `--lead` s before the reference pelvis leaves the
ground for the last time (its last frame below 0.3 m), without the early stop, until `--tail` s after the
reference stands again (the fall_recovery view's 0.65 m). A get-up counts as stood when the robot's pelvis
is above 0.6 m (`fall_analysis.UP_Z`) over the final second. The same starts are also driven open loop:
PD targets = the reference's joint positions, no policy, with actuators `--open-loop-gain` times stiffer and
stronger than the robot's (with its own soft gains even a standing pose falls open loop; 10× holds it), which
says whether following the joints alone lifts the body. Each row also gives the reference's lowest point
(its floor-colliding geoms at the reference poses; retargeted get-ups often sink knees and elbows into the
floor, which the simulated robot cannot).

With a tracker folder that holds a learner state (`learner.json`), the training sampler's per-bin
difficulty is also summed by the reference phase of each bin (`rise`: the pelvis starts below 0.35 m and
ends 0.15 m higher; `down`: below 0.3 m throughout; `low`: dips below 0.45 m; `up`: the rest): what training
itself measured in the get-ups (with `--sampler-difficulty failure`, F is the termination hazard per bin).

    python -m eval.getup_test --tracker checkpoints/tracker --motions data_cache/train_real.npz --out runs/getup_train
    python -m eval.getup_test --tracker checkpoints/tracker --motions data_cache/test_real.npz --out runs/getup_test

Writes results.md and results.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import pathlib
import sys

import numpy as np

from envs.config import parse_low_termination
from eval.fall_analysis import DOWN_Z, UP_Z
from heracles_jax import cli
from heracles_jax.motion import floor

STAND_Z = 0.65  # the reference stands again (views.fall_recovery_segments' default)


def getup_segments(lib, meta, lead_s: float = 0.5, tail_s: float = 2.0) -> list:
    """views.Segment per ground-to-standing transition: from `lead_s` before the reference's last frame
    below DOWN_Z to `tail_s` after it first stands again (clipped to the clip), named '<clip>@getup<k>'."""
    from heracles_jax.motion import views

    z = np.asarray(lib.root_pos[:, 2])
    starts, lengths = np.asarray(lib.clip_start), np.asarray(lib.clip_length)
    fps = float(meta.fps)
    out, count = [], {}
    for f in views.fall_recovery_segments(lib, meta, low=DOWN_Z):
        zc = z[starts[f.clip]: starts[f.clip] + lengths[f.clip]]
        last_down = f.ground + int(np.flatnonzero(zc[f.ground: f.end] < DOWN_Z).max())
        s = max(0, last_down - int(round(lead_s * fps)))
        e = min(int(lengths[f.clip]), f.end + int(round(tail_s * fps)))
        k = count.get(f.clip, 0)
        count[f.clip] = k + 1
        out.append(views.Segment(f.clip, s, e, f"{meta.clip_names[f.clip]}@getup{k}"))
    return out


def stood(z_robot: np.ndarray, fps: float) -> bool:
    """The pelvis above UP_Z over the final second of the rollout."""
    tail = np.asarray(z_robot)[-max(1, int(round(fps))):]
    return bool(len(tail) and (tail > UP_Z).all())


def stiff_model(mj_model, gain: float):
    """A copy of `mj_model` with every position actuator `gain` times stiffer (kp·gain, kd·√gain: the same
    damping ratio) and `gain` times stronger (force range)."""
    import copy

    m = copy.deepcopy(mj_model)
    m.actuator_gainprm[:, 0] *= gain
    m.actuator_biasprm[:, 1] *= gain
    m.actuator_biasprm[:, 2] *= np.sqrt(gain)
    m.actuator_forcerange[:] *= gain
    return m


def open_loop(mj_model, clip_qpos: np.ndarray, substeps: int, act_ids: np.ndarray) -> np.ndarray:
    """Pelvis height per control step with PD targets = the reference joints (state set to frame 0)."""
    import mujoco

    d = mujoco.MjData(mj_model)
    d.qpos[:] = clip_qpos[0]
    mujoco.mj_forward(mj_model, d)
    z = [d.qpos[2]]
    for t in range(1, len(clip_qpos)):
        d.ctrl[act_ids] = clip_qpos[t, 7:]
        for _ in range(substeps):
            mujoco.mj_step(mj_model, d)
        z.append(d.qpos[2])
    return np.asarray(z)


TESTS = ("root_height", "tilt", "end_effector_height")  # envs.tracking.TrackingEnv._failed, in its order


def training_failures(mj_model, q_robot: np.ndarray, q_ref: np.ndarray, term, ee_body_ids: np.ndarray) -> dict:
    """The control step at which each of training's failure tests (TrackingEnv._failed with the tracker's
    TerminationConfig `term`, its near-ground relaxation included, gravity_z tilt test) would first end the
    episode, comparing the rollout with the reference frame by frame from the start (None: never); no test
    before term.min_steps."""
    import mujoco

    d = mujoco.MjData(mj_model)

    def frame(q: np.ndarray) -> tuple[float, float, np.ndarray]:
        """(root z, projected gravity z, end-effector heights); g_z = -R[2,2] of the root quaternion (wxyz)."""
        d.qpos[:] = q
        mujoco.mj_kinematics(mj_model, d)
        x, y = q[4] / np.linalg.norm(q[3:7]), q[5] / np.linalg.norm(q[3:7])
        return float(q[2]), -(1.0 - 2.0 * (x * x + y * y)), d.xpos[ee_body_ids, 2].copy()

    first: dict[str, int | None] = dict.fromkeys(TESTS)
    for t in range(term.min_steps, min(len(q_robot), len(q_ref))):
        (z, gz, ee), (zr, gzr, eer) = frame(q_robot[t]), frame(q_ref[t])
        relax = term.low_ref_scale if zr < term.low_ref_z else 1.0
        fired = (abs(z - zr) > term.root_height * relax, abs(gz - gzr) > term.root_tilt,
                 bool(np.any(np.abs(ee - eer) > term.end_effector_height * relax)))
        for name, f in zip(TESTS, fired):
            if f and first[name] is None:
                first[name] = t
    return first


def rollouts(tracker_path: str, motions: list[str] | None, lead_s: float, tail_s: float, seed: int,
             open_loop_gain: float = 10.0, generator: str | None = None, log=print,
             low_termination: tuple[float, float] | None = None):
    """One row per get-up: the tracker's and the open-loop controller's pelvis heights and verdicts, and where
    training's failure tests would end it (with `low_termination` = (low_ref_z, low_ref_scale) in place of the
    tracker's own near-ground setting)."""
    from eval import heracles as hz
    from eval.observe import FRAME
    from eval.policy import load_generator, load_tracker
    from eval.rollout import RolloutConfig, Runner
    from eval.sets import clip_refs
    from heracles_jax.motion import load_motions, views

    lib, meta = load_motions(motions)
    segs = getup_segments(lib, meta, lead_s, tail_s)
    if not segs:
        raise ValueError(f"{motions or 'the synthetic corpus'}: no get-up (pelvis from below {DOWN_Z} m to standing)")
    runner = Runner(load_tracker(tracker_path))
    if generator:  # Heracles: the same tracker fed the generator's plans (eval.heracles)
        runner = Runner(runner.tracker, hz.Planner(load_generator(generator), runner.observer), share=runner)
    term = runner.tracker.cfg.env.termination
    if low_termination is not None:
        term = dataclasses.replace(term, low_ref_z=low_termination[0], low_ref_scale=low_termination[1])
    stiff = stiff_model(runner.model, open_loop_gain)
    act_ids = np.asarray(runner.spec.actuator_ids)
    rows = []
    for c in clip_refs(*views.sub_library(lib, meta, segs)):
        q_ref = np.asarray(FRAME.unpack(c.frames)["qpos"], np.float64)
        res = runner.run(c, RolloutConfig(record=True, fall_seconds=float("inf")), seed=seed)
        z = res["qpos"][:, 2]
        z_open = open_loop(stiff, q_ref, runner.substeps, act_ids)
        ref_low = float(floor.lowest_points(runner.model, q_ref).min())
        fails = training_failures(runner.model, res["qpos"], q_ref, term, np.asarray(runner.spec.end_effector_body_ids))
        down = int(np.flatnonzero(q_ref[:, 2] < DOWN_Z).max())
        rows.append(dict(getup=c.name, frames=c.length, z_ref_start=float(q_ref[0, 2]), ref_lowest=ref_low,
                         cr=float(res["cr"]), fps=float(c.fps), last_down_step=down, train_fail_steps=fails,
                         ref_stand_step=down + int(np.argmax(q_ref[down:, 2] > STAND_Z)),
                         max_z=float(z.max()), end_z=float(z[-1]), stood=stood(z, c.fps),
                         open_loop_max_z=float(z_open.max()), open_loop_stood=stood(z_open, c.fps)))
        log(f"  {c.name}: stood {rows[-1]['stood']} (max pelvis {z.max():.2f} m), "
            f"open loop {rows[-1]['open_loop_stood']}")
    return rows


def bin_phase(z_bin: np.ndarray) -> str:
    """The reference phase of one sampler bin from its pelvis heights (module docstring)."""
    z = np.asarray(z_bin)
    if z.max() < DOWN_Z:
        return "down"
    if z[0] < 0.35 and z[-1] > z[0] + 0.15:
        return "rise"
    return "low" if z.min() < 0.45 else "up"


def sampler_by_phase(run: pathlib.Path) -> dict | None:
    """The learner's sampler difficulty F and visit counts summed by bin phase (None without a learner)."""
    from train import tracker
    from train.export_policy import load_run_learner

    if not (run / f"{tracker.LEARNER}.json").is_file():
        return None
    cfg, params, ts, _ = load_run_learner(run)
    s = ts.sampler
    lib = params.lib  # the corpus in the learner's clip order: its bins are the sampler's
    z = np.asarray(lib.root_pos[:, 2])
    b0, bn = np.asarray(lib.bin_start), np.asarray(lib.bin_length)
    F, n = np.asarray(s.difficulty), np.asarray(s.counts)
    out: dict[str, dict] = {}
    for b in range(len(b0)):
        ph = out.setdefault(bin_phase(z[b0[b]: b0[b] + bn[b]]), {"bins": 0, "F": [], "visits": 0})
        ph["bins"] += 1
        ph["F"].append(float(F[b]))
        ph["visits"] += int(n[b])
    return {p: dict(bins=v["bins"], mean_F=float(np.mean(v["F"])), median_F=float(np.median(v["F"])),
                    visits=v["visits"]) for p, v in out.items()} | {"difficulty": cfg.sampler.difficulty}


def failure_summary(rows: list[dict]) -> dict:
    """Where training would have ended these rollouts: per get-up the first failure test and its time in s
    after the reference's last ground frame; counts by test, the median time, and how many end before the
    reference stands again."""
    per = []
    for r in rows:
        fired = {k: v for k, v in r["train_fail_steps"].items() if v is not None}
        if not fired:
            per.append(dict(getup=r["getup"], test=None, after_ground_s=None, before_stand=False))
            continue
        test = min(fired, key=lambda k: (fired[k], TESTS.index(k)))
        per.append(dict(getup=r["getup"], test=test, after_ground_s=(fired[test] - r["last_down_step"]) / r["fps"],
                        before_stand=fired[test] < r["ref_stand_step"]))
    t = [p["after_ground_s"] for p in per if p["test"] is not None]
    rise = [(r["ref_stand_step"] - r["last_down_step"]) / r["fps"] for r in rows]
    return dict(first_test={k: sum(p["test"] == k for p in per) for k in (*TESTS, None)},
                median_after_ground_s=float(np.median(t)) if t else None,
                median_rise_s=float(np.median(rise)) if rise else None,
                before_stand=sum(p["before_stand"] for p in per), getups=len(per), per_getup=per)


def table(s: dict) -> str:
    rows = s["getups"]
    who = s["tracker"] + (f" + generator {s['generator']}" if s.get("generator") else "")
    lines = [f"# Get-up test: {who} on {s['motions']}", "",
             f"Start on the reference {s['lead_s']} s before its last frame below {DOWN_Z} m; stood = pelvis > "
             f"{UP_Z} m over the final second ({s['tail_s']} s after the reference stands). Open loop: PD on the "
             f"reference joints, actuators {s['open_loop_gain']:g}× stiffer and stronger.", "",
             "| get-up | frames | z_ref at start | reference's lowest point | CR | max pelvis z | stood "
             "| open loop: max z | open loop stood |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['getup']} | {r['frames']} | {r['z_ref_start']:.2f} m | {r['ref_lowest']:+.3f} m | "
                     f"{100 * r['cr']:.1f} % | "
                     f"{r['max_z']:.2f} m | {'yes' if r['stood'] else 'no'} | {r['open_loop_max_z']:.2f} m | "
                     f"{'yes' if r['open_loop_stood'] else 'no'} |")
    low = np.array([r["ref_lowest"] for r in rows])
    lines += ["", f"Stood up: {'Heracles' if s.get('generator') else 'tracker'} {sum(r['stood'] for r in rows)} "
              f"of {len(rows)}, open loop "
              f"{sum(r['open_loop_stood'] for r in rows)} of {len(rows)}. The reference sinks into the floor "
              f"(lowest point < -2 cm) in {int(np.sum(low < -0.02))} of {len(rows)} get-ups (median lowest point "
              f"{np.median(low):+.3f} m)."]
    if s.get("train_failures"):
        f = s["train_failures"]
        counts = ", ".join(f"{k or 'none'} {v}" for k, v in f["first_test"].items())
        med = f["median_after_ground_s"]
        how = f"--low-termination {s['low_termination']}" if s.get("low_termination") else "the tracker's thresholds"
        lines += ["", f"Training's failure tests (TrackingEnv._failed, {how}) along these rollouts: the first to "
                  f"fire is {counts}; median {'-' if med is None else f'{med:+.2f}'} s after the reference's last "
                  f"ground frame (the reference takes a median {f['median_rise_s']:.2f} s from there to standing); "
                  f"{f['before_stand']} of {f['getups']} before the reference stands again (a training episode "
                  "there ends before the rise is done)."]
    if s.get("sampler"):
        sp = s["sampler"]
        lines += ["", f"Training sampler by bin phase (difficulty '{sp['difficulty']}'):", "",
                  "| phase | bins | mean F | median F | visits |", "|---|---|---|---|---|"]
        lines += [f"| {p} | {v['bins']} | {v['mean_F']:.3f} | {v['median_F']:.3f} | {v['visits']:,} |"
                  for p, v in sp.items() if p != "difficulty"]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tracker", default="checkpoints/tracker", help="a tracker folder or policy.msgpack")
    p.add_argument("--motions", nargs="*", default=None, help="motion caches (default: the synthetic corpus)")
    p.add_argument("--generator", default=None, metavar="DIR",
                   help="also a generator folder: the Heracles loop (tracker + middleware) instead of the tracker")
    p.add_argument("--lead", type=float, default=0.5, help="seconds before the last ground frame to start")
    p.add_argument("--tail", type=float, default=2.0, help="seconds after the reference stands to stop")
    p.add_argument("--open-loop-gain", type=float, default=10.0, help="actuator stiffness/strength factor of the "
                   "open-loop control (default 10)")
    p.add_argument("--low-termination", default=None, metavar="Z,SCALE",
                   help="replay training's failure tests with train.tracker --low-termination Z,SCALE (default: "
                        "the tracker's own)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="runs/getup_test")
    a = p.parse_args(argv)
    with cli.bad_input():
        low = None
        if a.low_termination is not None:
            try:
                low = parse_low_termination(a.low_termination)
            except ValueError as e:
                raise cli.BadInputError(f"--low-termination {a.low_termination!r}: {e}") from e
        rows = rollouts(a.tracker, a.motions, a.lead, a.tail, a.seed, a.open_loop_gain, a.generator,
                        low_termination=low)
        run = pathlib.Path(a.tracker)
        sampler = sampler_by_phase(run) if run.is_dir() else None
    s = dict(tracker=a.tracker, generator=a.generator, motions=a.motions, lead_s=a.lead, tail_s=a.tail, seed=a.seed,
             open_loop_gain=a.open_loop_gain, getups=rows,
             stood=sum(r["stood"] for r in rows), open_loop_stood=sum(r["open_loop_stood"] for r in rows),
             train_failures=failure_summary(rows), low_termination=a.low_termination, sampler=sampler)
    from eval import report

    report.write_md_json(a.out, s, table(s))
    print(table(s))


if __name__ == "__main__":
    sys.exit(cli.run(main))
