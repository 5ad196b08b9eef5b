"""Where a tracker fails in its own training env, and what the adaptive sampler makes of it (issue #13: the
fall-and-recovery plateau). Runs the tracker's training rollouts (MJX, impl jax on the CPU, no updates, its
own sampler's start distribution, DR, pushes and noise as trained; no generator in the loop), counts every
env step's bin and the terminations there, then compares the sampler mass on the get-up bins (ground to
standing, `views.fall_recovery_segments` of the training corpus) under the paper's score difficulty (the
learner's own sampler state) and under the failure difficulty (`heracles_jax.sampler`, at the measured hazards).

    python -m eval.sampler_probe --tracker checkpoints/tracker --motions data_cache/train_real.npz \
        --envs 64 --rollouts 80 --out runs/sampler_probe

Per-bin hazards from a CPU-sized sample are noisy (a few dozen steps per bin), so the failure sampler is
evaluated at each group's pooled hazard: the bins of a group share one difficulty. Writes results.md and
results.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from envs.config import parse_low_termination
from envs.generated import GeneratorMixConfig
from heracles_jax import checkpoint, cli
from heracles_jax import sampler as sampler_lib
from heracles_jax.motion import bin_of_frame, load_motions, views
from train import tracker

GETUP, OTHER = "get-up bins", "other bins"


def getup_bins(lib, meta) -> np.ndarray:
    """Bins that hold a ground-to-standing phase (pelvis low, then up) of the corpus."""
    starts = np.asarray(lib.clip_start)
    out: set[int] = set()
    for s in views.fall_recovery_segments(lib, meta):
        lo, hi = np.asarray(bin_of_frame(lib, [starts[s.clip] + s.ground, starts[s.clip] + s.end]))
        out |= set(range(int(lo), int(hi) + 1))
    return np.array(sorted(out), np.int64)


def collect(run: pathlib.Path, motions: list[str] | None, num_envs: int, rollouts: int, seed: int = 0,
            tilt_test: str | None = None, low_termination: tuple[float, float] | None = None) -> dict:
    """Per-bin env steps and terminations over `rollouts` training rollouts of the tracker in `run`
    (`tilt_test`: the env's tilt failure test, `TerminationConfig.tilt_test`, instead of the run's own;
    `low_termination`: (low_ref_z, low_ref_scale), train.tracker --low-termination)."""
    if not (run / "config.json").is_file() or not (run / f"{tracker.LEARNER}.json").is_file():
        raise ValueError(f"{run}: no config.json + {tracker.LEARNER}.json there "
                         f"(not a tracker run with a learner state)")
    cfg = tracker.config_from_dict(json.loads((run / "config.json").read_text()))
    cfg = dataclasses.replace(cfg, ppo=dataclasses.replace(cfg.ppo, num_envs=num_envs),
                              env=dataclasses.replace(cfg.env, impl="jax"), generator=GeneratorMixConfig(),
                              motions=tuple(motions) if motions else cfg.motions)
    term = cfg.env.termination
    if tilt_test is not None:
        term = dataclasses.replace(term, tilt_test=tilt_test)
    if low_termination is not None:
        term = dataclasses.replace(term, low_ref_z=low_termination[0], low_ref_scale=low_termination[1])
    cfg = dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, termination=term))
    order = tracker.recorded_clip_order(run)
    _, _, init_fn, _, _, _, phases = tracker.build(cfg, phases=True, clip_order=order)
    ts = tracker.load_learner(run, init_fn(jax.random.PRNGKey(seed)), checkpoint.config_to_dict(cfg))
    n_bins = int(ts.sampler.difficulty.shape[0])
    visits, fails, ends, t0 = np.zeros(n_bins), np.zeros(n_bins), 0, time.time()
    for i in range(rollouts):
        ts, traj, _ = phases["rollout"](ts)
        ts = ts.replace(key=jax.random.fold_in(ts.key, i))  # the rollout phase does not advance the key
        f, v = sampler_lib.failure_statistics(n_bins, traj["step_bin"], traj["done"] * (1.0 - traj["truncation"]))
        fails += np.asarray(f)
        visits += np.asarray(v)
        ends += int(np.asarray(traj["done"]).sum())
        if i % 10 == 9:
            print(f"rollout {i + 1}/{rollouts}: {int(fails.sum())} failures of {ends} episode ends "
                  f"({time.time() - t0:.0f} s)", flush=True)
    lib, meta = load_motions(list(cfg.motions))
    lib, meta = views.reorder_clips(lib, meta, order, where=f"motions {list(cfg.motions)}") if order else (lib, meta)
    return dict(visits=visits, fails=fails, ends=ends, getup=getup_bins(lib, meta), sampler=ts.sampler,
                sampler_cfg=cfg.sampler)


def summarize(visits: np.ndarray, fails: np.ndarray, getup: np.ndarray, state: sampler_lib.SamplerState,
              cfg: sampler_lib.SamplerConfig, horizon: float = 50.0) -> dict:
    """Per group (get-up / other): share of visits and failures, hazard per `horizon` steps; the sampler
    mass on the get-up bins: uniform, the score sampler's state, the failure sampler at the pooled hazards."""
    n = visits.shape[0]
    groups = {GETUP: getup, OTHER: np.setdiff1d(np.arange(n), getup)}
    out: dict = {"env_steps": float(visits.sum()), "failures": float(fails.sum()), "groups": {}}
    f_fail = np.zeros(n, np.float32)
    for name, idx in groups.items():
        v, f = float(visits[idx].sum()), float(fails[idx].sum())
        hazard = float(sampler_lib.failure_hazard(f, v, horizon)) if v else float("nan")
        f_fail[idx] = hazard
        out["groups"][name] = dict(bins=int(len(idx)), visit_share=v / max(visits.sum(), 1),
                                   failure_share=f / max(fails.sum(), 1), hazard=hazard)
    fail_cfg = dataclasses.replace(cfg, difficulty="failure", failure_horizon=horizon, warmup_iterations=0)
    p_score = np.asarray(sampler_lib.probabilities(state, dataclasses.replace(cfg, warmup_iterations=0)))
    p_fail = np.asarray(sampler_lib.probabilities(state.replace(difficulty=jnp.asarray(f_fail)), fail_cfg))
    out["getup_mass"] = dict(uniform=len(getup) / n, score=float(p_score[getup].sum()),
                             failure=float(p_fail[getup].sum()))
    return out


def table(s: dict) -> str:
    lines = ["| bins | count | share of env steps | share of failures | failure hazard per 50 steps |",
             "|---|---|---|---|---|"]
    for name, g in s["groups"].items():
        lines.append(f"| {name} | {g['bins']} | {g['visit_share'] * 100:.1f} % | {g['failure_share'] * 100:.1f} % "
                     f"| {g['hazard']:.3f} |")
    m = s["getup_mass"]
    lines += ["", f"{s['env_steps']:.0f} env steps, {s['failures']:.0f} failures. Sampler mass on the get-up bins: "
              f"uniform {m['uniform'] * 100:.1f} %, score difficulty (the learner's sampler) {m['score'] * 100:.1f} %, "
              f"failure difficulty at these hazards {m['failure'] * 100:.1f} %."]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tracker", default="checkpoints/tracker", help="a tracker run with a learner state")
    p.add_argument("--motions", nargs="*", default=None, help="its training corpus (default: as recorded)")
    p.add_argument("--envs", type=int, default=64)
    p.add_argument("--rollouts", type=int, default=80, help="training rollouts of 24 steps each")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--tilt-termination", choices=["gravity_z", "gravity_angle"], default=None,
                   help="the env's tilt failure test (default: the run's own; envs.config.TerminationConfig)")
    p.add_argument("--low-termination", default=None, metavar="Z,SCALE",
                   help="the env's height tests relaxed near the ground (train.tracker --low-termination)")
    p.add_argument("--out", default="runs/sampler_probe")
    a = p.parse_args(argv)
    if a.envs < 1 or a.rollouts < 1:
        p.error("--envs and --rollouts must be >= 1")
    low = None
    if a.low_termination is not None:
        try:
            low = parse_low_termination(a.low_termination)
        except ValueError as e:
            p.error(f"--low-termination {a.low_termination!r}: {e}")
    with cli.bad_input():
        c = collect(pathlib.Path(a.tracker), a.motions, a.envs, a.rollouts, a.seed, a.tilt_termination, low)
    s = summarize(c["visits"], c["fails"], c["getup"], c["sampler"], c["sampler_cfg"])
    s.update(episode_ends=c["ends"], tracker=a.tracker, envs=a.envs, rollouts=a.rollouts, seed=a.seed,
             tilt_termination=a.tilt_termination, low_termination=a.low_termination)
    from eval import report

    report.write_md_json(a.out, s, table(s))
    print(table(s))


if __name__ == "__main__":
    sys.exit(cli.run(main))
