"""The Heracles closed loop: the generator replans the tracker's reference buffer at 25 Hz.

Every `replan_every` (N_exec = 2) control steps, at step t, the planner reads the robot's current pose p_t
(root position, root orientation, joints: the generator's 38-D or 35-D state is built from it by
`heracles_jax.generator.flow.plan_one`) and a reference frame of the clip, and returns dense 50 Hz frames
over the next horizon (H = 10 frames = 0.2 s): plan frame j is the reference for time t + j, frame 0 being
the current state (inpainted). These frames fill the reference buffer; the tracker's window at step
t + i (0 <= i < N_exec) is buffer[i : i + W].

Which reference frame: the generator is trained to pair the start state with the reference at the END of
its segment (>= H frames later), so by default the target is the library frame at t + `lookahead` with
lookahead = H (clamped at the clip end); `lookahead=0` gives the literal "current reference frame".
A generator trained with `model.cond_time` also reads the lookahead as its time to the target (frames);
with `sampler.fixed_noise` every replan of an episode uses the same noise sample.

Padding: the buffer holds max(H + 1, N_exec − 1 + W) frames. With the paper's W = 10, H = 10, N_exec = 2
the window never reads past the plan (frames t .. t+10 = plan frames 0 .. 10). When it would (a longer
window or a slower replanning rate), frames past the horizon continue with the library reference at the
same times (t + H + 1, ...), clamped at the clip end; the plan ends at (approximately) the reference, so
the junction is continuous.
"""

from __future__ import annotations

from typing import Any, Protocol

import jax
import jax.numpy as jnp
import numpy as np

from eval.observe import WIN, Observer, win_frames, window_indices
from heracles_jax import rotations as rot
from heracles_jax.generator import flow
from heracles_jax.generator.loop import buffer_length  # noqa: F401  (re-exported: eval.rollout uses hz.buffer_length)
from heracles_jax.generator.state import RobotState


class PlannerLike(Protocol):
    horizon_frames: int

    def __call__(self, sim_row: np.ndarray, clip_win: np.ndarray, t: int, seed: int) -> np.ndarray:
        """Dense WIN rows (H + 1, 71) for times t .. t + H."""


def fill_buffer(plan_rows: np.ndarray, clip_win: np.ndarray, t0: int, length: int) -> np.ndarray:
    """The buffer after a replan at step t0: the plan, then library frames t0 + H + 1, ... (clamped)."""
    n = plan_rows.shape[0]
    if length <= n:
        return plan_rows[:length]
    extra = clip_win[np.minimum(t0 + n + np.arange(length - n), clip_win.shape[0] - 1)]
    return np.concatenate([plan_rows, extra], axis=0)


def buffer_window(buf: np.ndarray, t0: int, t: int, window: int) -> np.ndarray:
    """The tracker's window at step t from the buffer written at step t0."""
    i = t - t0
    if not 0 <= i <= buf.shape[0] - window:
        raise ValueError(f"buffer written at step {t0} cannot serve step {t} (length {buf.shape[0]})")
    return buf[i: i + window]


class Planner:
    """The trained generator (a policy.Generator or an exported one) as a planner over packed arrays (one
    jitted call per replan)."""

    def __init__(self, gen: Any, observer: Observer, lookahead: int | None = None):
        self.gen = gen
        self.cfg = gen.cfg
        self.horizon_frames = int(gen.cfg.horizon_frames)
        self.lookahead = self.horizon_frames if lookahead is None else int(lookahead)
        self.observer = observer
        qadr = np.asarray(observer.spec.qpos_adr)
        layout = observer.sim_layout
        cfg = gen.cfg
        lookahead = float(max(self.lookahead, 1))
        self._qadr, self._layout, self._ell = qadr, layout, lookahead
        # an exported generator (eval.onnx_policy.OnnxGenerator) replans with onnxruntime, on the host
        self._host_plan = getattr(gen, "plan_rows", None)

        def plan(params, stats, sim, target_row, seed, t):
            qpos = layout.unpack(sim)["qpos"]
            rs = RobotState(root_pos=qpos[:3], root_quat=qpos[3:7], joint_pos=qpos[qadr])
            key = flow.episode_key(seed, t, cfg.sampler)  # fold_in(seed, t); seed only with fixed_noise
            # the time to the target is the lookahead (a cond_time model reads it; at the clip end the
            # clamped reference stays on its last frame, so "reach it at t + lookahead" still holds)
            out = flow.plan_one(params, stats, rs, win_frames(target_row), key, cfg, lookahead)
            return WIN.pack_jnp(out.frames, (cfg.horizon_frames + 1,))

        self._plan = jax.jit(plan)

    def target_index(self, t: int, length: int) -> int:
        return min(t + self.lookahead, length - 1)

    def __call__(self, sim_row: np.ndarray, clip_win: np.ndarray, t: int, seed: int) -> np.ndarray:
        tgt = clip_win[self.target_index(t, clip_win.shape[0])]
        if self._host_plan is not None:
            qpos = self._layout.unpack(sim_row)["qpos"]
            rs = RobotState(root_pos=qpos[:3], root_quat=qpos[3:7], joint_pos=qpos[self._qadr])
            return self._host_plan(rs, tgt, seed, t, self._ell)
        return np.asarray(self._plan(self.gen.params, self.gen.stats, sim_row, tgt, jnp.int32(seed),
                                     jnp.int32(t)))


class LibraryPlanner:
    """Oracle planner returning the library frames t .. t + H (tests: the loop must then be identical to
    tracking the library directly)."""

    def __init__(self, horizon_frames: int = 10):
        self.horizon_frames = horizon_frames

    def __call__(self, sim_row: np.ndarray, clip_win: np.ndarray, t: int, seed: int) -> np.ndarray:
        return clip_win[window_indices(t, clip_win.shape[0], self.horizon_frames + 1)]


class GatedPlanner:
    """Diagnostic (not the paper's method, which has no mode switch): the generator replans only while the
    robot is off the reference — root height error > `height` m or root tilt/heading angle > `tilt` rad to the
    library frame at t — and the library frames are the plan otherwise. Tells whether plans hurt near the
    reference or far from it (README, "Plan fidelity"). `used` / `calls` count the generator's share."""

    def __init__(self, planner: PlannerLike, observer: Observer, height: float, tilt: float):
        self.planner, self.height, self.tilt = planner, float(height), float(tilt)
        self.horizon_frames = planner.horizon_frames
        self.library = LibraryPlanner(planner.horizon_frames)
        self.layout = observer.sim_layout
        self.used = self.calls = 0

    def off_reference(self, sim_row: np.ndarray, ref_row: np.ndarray) -> bool:
        qpos = np.asarray(self.layout.unpack(np.asarray(sim_row))["qpos"], np.float64)
        ref = WIN.unpack(np.asarray(ref_row, np.float64))
        angle = float(rot.quat_angle_error(qpos[3:7], ref["root_quat"]))
        return abs(qpos[2] - ref["root_pos"][2]) > self.height or angle > self.tilt

    def __call__(self, sim_row: np.ndarray, clip_win: np.ndarray, t: int, seed: int) -> np.ndarray:
        self.calls += 1
        if self.off_reference(sim_row, clip_win[min(t, clip_win.shape[0] - 1)]):
            self.used += 1
            return self.planner(sim_row, clip_win, t, seed)
        return self.library(sim_row, clip_win, t, seed)
