"""Plan-fidelity measures (no physics): planning problems, planners as plain callables, and the measures
`eval.plan_fidelity` reports (issue #12).

A planning problem (`Starts`, batch B): a start state (root_pos, root_quat wxyz, joint_pos), the target
reference frame at t + lookahead (a WIN row, `eval.observe`), the true reference frames t .. t + H (WIN
rows) and bookkeeping (clip, frame t, category). A planner is any callable
`planner(starts, seed) -> {"root_pos" (B, H+1, 3), "root_quat" (B, H+1, 4), "joint_pos" (B, H+1, 29)}`,
frame 0 being the start; `GeneratorPlanner` wraps the trained generator's real inference path
(`flow.replan_batch`, with the target and lookahead convention of `eval.heracles.Planner`), and
`hold_planner`, `oracle_planner`, `lagging_planner` are the references the tests use.

All errors are 29-joint L2 norms in rad (root orientation: geodesic angle in rad), per start and frame.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from eval.observe import WIN
from heracles_jax import robot

Plan = dict[str, np.ndarray]
_STATE_KEYS = ("root_pos", "root_quat", "joint_pos")


@dataclasses.dataclass(frozen=True)
class Starts:
    """B planning problems (see the module docstring)."""

    state: dict[str, np.ndarray]
    target: np.ndarray  # (B, 71) WIN row of the reference at t + lookahead (clamped to the clip)
    ref: np.ndarray  # (B, H + 1, 71) WIN rows of the reference at t .. t + H (clamped)
    clip: np.ndarray  # (B,) clip index
    t: np.ndarray  # (B,) start frame in the clip
    category: np.ndarray  # (B,) str
    lookahead: int

    def __len__(self) -> int:
        return int(self.clip.shape[0])

    @property
    def horizon(self) -> int:
        return int(self.ref.shape[1]) - 1

    def ref_state(self) -> Plan:
        """The reference frames t .. t + H as a plan-shaped dict (B, H + 1, ...)."""
        u = WIN.unpack(self.ref)
        return {k: np.asarray(u[k]) for k in _STATE_KEYS}

    def take(self, idx: Any) -> Starts:
        return dataclasses.replace(self, state={k: v[idx] for k, v in self.state.items()},
                                   target=self.target[idx], ref=self.ref[idx], clip=self.clip[idx],
                                   t=self.t[idx], category=self.category[idx])


def make_starts(clips: Sequence[Any], clip: np.ndarray, t: np.ndarray, horizon: int, lookahead: int,
                state: dict[str, np.ndarray] | None = None) -> Starts:
    """Problems at frames t of clips (ClipRef, `eval.sets`); the start state defaults to the reference."""
    clip, t = np.asarray(clip, np.int64), np.asarray(t, np.int64)
    ref = np.stack([clips[c].win[np.minimum(s + np.arange(horizon + 1), clips[c].length - 1)]
                    for c, s in zip(clip, t)])
    target = np.stack([clips[c].win[min(s + lookahead, clips[c].length - 1)] for c, s in zip(clip, t)])
    cats = np.asarray([clips[c].category for c in clip], dtype=object)
    if state is None:
        u = WIN.unpack(ref[:, 0])
        state = {k: np.asarray(u[k]) for k in _STATE_KEYS}
    return Starts(state=state, target=target, ref=ref, clip=clip, t=t, category=cats, lookahead=lookahead)


def sample_on_ref(clips: Sequence[Any], horizon: int, lookahead: int, per_clip: int,
                  rng: np.random.Generator, margin: int = 0) -> Starts:
    """Up to `per_clip` distinct start frames per clip, uniform in [0, L - 1 - H - margin]."""
    cs, ts = [], []
    for c, clip in enumerate(clips):
        hi = clip.length - 1 - horizon - margin
        if hi < 0:
            continue
        t = rng.choice(hi + 1, size=min(per_clip, hi + 1), replace=False)
        cs.append(np.full(t.shape, c))
        ts.append(np.sort(t))
    if not cs:
        raise ValueError(f"no clip is longer than the horizon {horizon} (+ {margin}) frames")
    return make_starts(clips, np.concatenate(cs), np.concatenate(ts), horizon, lookahead)


def perturb_joints(starts: Starts, sigma: float, rng: np.random.Generator) -> Starts:
    """Gaussian noise of `sigma` rad on every joint of the start state (the reference stays)."""
    s = dict(starts.state)
    s["joint_pos"] = s["joint_pos"] + rng.normal(0.0, sigma, s["joint_pos"].shape).astype(np.float32)
    return dataclasses.replace(starts, state=s)


def plan_frame_state(plan: Plan, j: int) -> dict[str, np.ndarray]:
    """Frame j of a plan as a start state (B, ...)."""
    return {k: np.asarray(plan[k][:, j]) for k in _STATE_KEYS}


# ----------------------------------------------------------------------------------------------------------
# planners


def hold_planner(starts: Starts, seed: int = 0) -> Plan:
    """Keeps the start pose for the whole horizon (the 'hold still' reference: ratio exactly 1)."""
    n = starts.horizon + 1
    return {k: np.repeat(np.asarray(v)[:, None], n, axis=1) for k, v in starts.state.items()}


def oracle_planner(starts: Starts, seed: int = 0) -> Plan:
    """Returns the true reference frames t .. t + H (error exactly 0 on the reference)."""
    return starts.ref_state()


def lagging_planner(delay: int = 3) -> Callable[[Starts, int], Plan]:
    """The reference delayed by `delay` frames (frame j = reference j - delay, held at frame 0 before)."""

    def plan(starts: Starts, seed: int = 0) -> Plan:
        r = starts.ref_state()
        idx = np.maximum(np.arange(starts.horizon + 1) - delay, 0)
        return {k: v[:, idx] for k, v in r.items()}

    return plan


class GeneratorPlanner:
    """The trained generator through `flow.replan_batch`: start = the problem's state, target = its WIN
    row (t + lookahead), lookahead passed as the time to the target (read by `model.cond_time` models).
    Keys as in the closed loop: fold_in(fold_in(PRNGKey(seed), clip), t), or without t (one noise
    sample per episode) with `sampler.fixed_noise`. Batches are padded to `chunk` (one compilation)."""

    def __init__(self, gen: Any, chunk: int = 256):
        self.gen, self.cfg, self.chunk = gen, gen.cfg, int(chunk)

    def __call__(self, starts: Starts, seed: int = 0) -> Plan:
        import jax
        import jax.numpy as jnp

        from eval.observe import win_frames
        from heracles_jax.generator import flow
        from heracles_jax.generator.state import RobotState

        fixed = bool(self.cfg.sampler.fixed_noise)

        def key(c, t):
            k = jax.random.fold_in(jax.random.PRNGKey(seed), c)
            return k if fixed else jax.random.fold_in(k, t)

        keys = jax.vmap(key)(jnp.asarray(starts.clip, jnp.int32), jnp.asarray(starts.t, jnp.int32))
        n, out = len(starts), []
        for lo in range(0, n, self.chunk):
            idx = np.minimum(np.arange(lo, lo + self.chunk), n - 1)
            s = starts.take(idx)
            rs = RobotState(**{k: jnp.asarray(v, jnp.float32) for k, v in s.state.items()})
            p = flow.replan_batch(self.gen.params, self.gen.stats, self.cfg, rs,
                                  win_frames(jnp.asarray(s.target)), keys[idx],
                                  lookahead=float(max(starts.lookahead, 1)))
            out.append({k: np.asarray(getattr(p.frames, k)) for k in _STATE_KEYS})
        return {k: np.concatenate([o[k] for o in out])[:n] for k in _STATE_KEYS}


# ----------------------------------------------------------------------------------------------------------
# measures


def joint_err(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """29-joint L2 distance over the last axis."""
    return np.linalg.norm(np.asarray(a, np.float64) - np.asarray(b, np.float64), axis=-1)


def quat_angle(q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """Geodesic angle (rad) between unit quaternions (sign-invariant)."""
    d = np.abs(np.sum(np.asarray(q1, np.float64) * np.asarray(q2, np.float64), axis=-1))
    return 2.0 * np.arccos(np.clip(d, 0.0, 1.0))


def velocities(q: np.ndarray, fps: float) -> np.ndarray:
    """Finite-difference joint velocities (B, H, 29) of frames (B, H + 1, 29), rad/s."""
    return np.diff(np.asarray(q, np.float64), axis=1) * fps


def per_start(starts: Starts, plan: Plan, fps: float) -> dict[str, np.ndarray]:
    """Per-start arrays: err / hold (B, H + 1) joint error of the plan / of holding the START pose to the
    reference, ori (B, H + 1) root orientation error, vel (B,) mean |plan velocity - reference velocity|."""
    ref = starts.ref_state()
    return dict(
        err=joint_err(plan["joint_pos"], ref["joint_pos"]),
        hold=joint_err(starts.state["joint_pos"][:, None], ref["joint_pos"]),
        ori=quat_angle(plan["root_quat"], ref["root_quat"]),
        vel=np.mean(np.abs(velocities(plan["joint_pos"], fps) - velocities(ref["joint_pos"], fps)),
                    axis=(1, 2)),
    )


def _ratio(a: np.ndarray, b: np.ndarray) -> float:
    b = float(np.mean(b))
    return float(np.mean(a)) / b if b > 0 else float("nan")


def summarize(ps: dict[str, np.ndarray], frames: Sequence[int]) -> dict[str, float]:
    """Means over starts: err@j, hold@j, ratio at the horizon (plan / hold, ratio of means), window
    ratio (frames 1..H), root orientation error and velocity difference over the window, err0 = the
    START state's error to the reference frame t (plan frame 0 is the start, inpainted), head-back =
    plan error at H / err0 (< 1: the plan heads back to the reference)."""
    e, h = ps["err"], ps["hold"]
    hz = e.shape[1] - 1
    out = {f"err{j}": float(np.mean(e[:, j])) for j in frames if j <= hz}
    out.update({f"hold{j}": float(np.mean(h[:, j])) for j in frames if j <= hz})
    out.update(n=int(e.shape[0]), err0=float(np.mean(h[:, 0])), ratio=_ratio(e[:, hz], h[:, hz]),
               window_ratio=_ratio(e[:, 1:], h[:, 1:]), window_err=float(np.mean(e[:, 1:])),
               ori=float(np.mean(ps["ori"][:, 1:])), vel_diff=float(np.mean(ps["vel"])),
               head_back=_ratio(e[:, hz], h[:, 0]))
    return out


def by_category(ps: dict[str, np.ndarray], cats: np.ndarray, frames: Sequence[int]) -> dict[str, dict]:
    """`summarize` per category and over all starts ('all')."""
    out = {"all": summarize(ps, frames)}
    for c in sorted(set(cats.tolist())):
        m = cats == c
        out[c] = summarize({k: v[m] for k, v in ps.items()}, frames)
    return out


def spread(planner: Callable, starts: Starts, seed: int) -> float:
    """Two samples (seeds seed, seed + 1) from the same states: mean joint L2 over frames 1..H."""
    a, b = planner(starts, seed), planner(starts, seed + 1)
    return float(np.mean(joint_err(a["joint_pos"][:, 1:], b["joint_pos"][:, 1:])))


def replan_jump(plan_t: Plan, plan_t2: Plan, k: int = 2) -> float:
    """Plan at t vs the plan at t + k on their common frames (t + k .. t + H): mean joint L2."""
    n = plan_t["joint_pos"].shape[1]
    return float(np.mean(joint_err(plan_t["joint_pos"][:, k:], plan_t2["joint_pos"][:, : n - k])))


@dataclasses.dataclass(frozen=True)
class Limits:
    lower: np.ndarray
    upper: np.ndarray
    velocity: np.ndarray
    height: tuple[float, float] = (0.05, 1.3)  # documented bound on a plausible pelvis height (m)

    @classmethod
    def g1(cls) -> Limits:
        spec = robot.robot_spec(robot.load_mj_model())
        return cls(np.asarray(spec.joint_lower), np.asarray(spec.joint_upper),
                   np.asarray(robot.joint_arrays()["velocity_limit"]))


def feasibility(plan: Plan, fps: float, lim: Limits, tol: float = 1e-3) -> dict[str, float]:
    """Frames 1..H: fraction of joint values outside the joint range (by more than tol rad), fraction of
    frames with any joint outside, max joint speed / motor velocity limit, fraction of joint speeds over
    the limit, root height min / max and the fraction of frames outside `lim.height`."""
    q = np.asarray(plan["joint_pos"], np.float64)
    out = (q[:, 1:] < lim.lower - tol) | (q[:, 1:] > lim.upper + tol)
    sp = np.abs(velocities(q, fps)) / lim.velocity
    z = np.asarray(plan["root_pos"], np.float64)[:, 1:, 2]
    return dict(outside_joint=float(np.mean(out)), frames_outside=float(np.mean(out.any(-1))),
                speed_ratio_max=float(np.max(sp)), over_speed=float(np.mean(sp > 1.0)),
                height_min=float(np.min(z)), height_max=float(np.max(z)),
                height_outside=float(np.mean((z < lim.height[0]) | (z > lim.height[1]))))
