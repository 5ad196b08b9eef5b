"""Off-reference start states for the plan-fidelity probe: states the tracker really visits, from short CPU
MuJoCo rollouts of a tracker (eval.rollout.Runner) under pushes.

Per clip, `windows` windows of `seconds` at random offsets are rolled out from the reference (RSI) with a
horizontal push of `push` m/s every `interval` s (eval.sets.PushConfig, seeded like the evaluator). Recorded
(qpos at step t and at t + 2, with the reference frame t of the clip):
  kind "push"  t = push step + a for a in `after` (the robot recovering from a push);
  kind "fall"  every `fall_every`-th step that is not completed (root height / tilt off, the CR test),
               outside the push samples: falls, lying on the ground, getting up.
The result is a dict of arrays (clip, t, kind, qpos0, qpos2 with joints in spec order), cached in an npz
keyed by the clip names.
"""

from __future__ import annotations

import dataclasses
import pathlib
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np


def _state_rows(qpos: np.ndarray, qadr: np.ndarray) -> np.ndarray:
    """MuJoCo qpos (N, nq) -> (N, 36): root xyz, root quat wxyz, joints in spec order."""
    return np.concatenate([qpos[:, :7], qpos[:, qadr]], axis=1).astype(np.float32)


def collect_rollout_states(tracker: str, clips: Sequence[Any], windows: int = 2, seconds: float = 8.0,
                           push: float = 1.0, interval: float = 1.0, after: Sequence[int] = (2, 6, 12),
                           fall_every: int = 5, seed: int = 0, log: Callable = print) -> dict[str, np.ndarray]:
    """Rollout states (see the module docstring)."""
    from eval.policy import load_tracker
    from eval.rollout import RolloutConfig, Runner
    from eval.sets import PushConfig, stable_seed

    if not tracker:
        raise ValueError("rollout states need a tracker (--tracker)")
    runner = Runner(load_tracker(tracker))
    qadr = np.asarray(runner.spec.qpos_adr)
    rng = np.random.default_rng(seed)
    pc = PushConfig(magnitude=push, interval_s=interval)
    cfg = RolloutConfig(push=pc, record=True)
    out: dict[str, list] = {k: [] for k in ("clip", "t", "kind", "qpos0", "qpos2")}
    t0 = time.perf_counter()
    for c, clip in enumerate(clips):
        n = min(clip.length, int(round(seconds * clip.fps)))
        for o in rng.choice(clip.length - n + 1, size=min(windows, clip.length - n + 1), replace=False):
            sub = dataclasses.replace(clip, frames=clip.frames[o: o + n], win=clip.win[o: o + n])
            s = stable_seed(seed, "plan_states", clip.name, int(o))
            res = runner.run(sub, cfg, seed=s)
            q, done = res["qpos"], res["errors"][:, 4] > 0.5
            sim = q.shape[0]
            push_t = sorted({k + a for k in pc.kicks(n, runner.control_dt, s) for a in after if k + a + 2 < sim})
            fall_t = [t for t in range(0, sim - 2, fall_every) if not done[t] and t not in push_t]
            for kind, ts in (("push", push_t), ("fall", fall_t)):
                ts = np.asarray(ts, np.int64)
                out["clip"].append(np.full(ts.shape, c))
                out["t"].append(o + ts)
                out["kind"].append(np.full(ts.shape, kind))
                out["qpos0"].append(_state_rows(q[ts], qadr) if len(ts) else np.zeros((0, 36), np.float32))
                out["qpos2"].append(_state_rows(q[ts + 2], qadr) if len(ts) else np.zeros((0, 36), np.float32))
        log(f"rollout states: {clip.name}: {sum(len(a) for a in out['t'])} so far "
            f"({time.perf_counter() - t0:.0f} s)")
    return {k: np.concatenate(v) for k, v in out.items()}


def load_or_collect(path: str | pathlib.Path, clips: Sequence[Any],
                    collect: Callable[[], dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """The cached states at `path` when they were collected on the same clips, else `collect()` (saved)."""
    path = pathlib.Path(path)
    names = np.asarray([c.name for c in clips])
    if path.is_file():
        with np.load(path, allow_pickle=False) as f:
            if f["clip_names"].shape == names.shape and np.all(f["clip_names"] == names):
                return {k: f[k] for k in ("clip", "t", "kind", "qpos0", "qpos2")}
    r = collect()
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, clip_names=names, **r)
    return r
