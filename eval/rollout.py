"""CPU MuJoCo rollout of one clip: 200 Hz physics, 50 Hz tracker inference (one jitted call per control
step), optionally driven by the generator (Heracles mode, `eval.heracles`).

Timing mirrors `TrackingEnv`: the episode starts on the clip's first frame (qpos, qvel of the reference;
first observation built as at a reset); at each control step the tracker's action a_t sets the position
targets q0 + s·a_t for 4 physics substeps (5 ms), a push (if due) is added to the root velocity, and the
new state is compared with the next reference frame. Frame 0 (the initial state) and every later frame
enter the metrics (`heracles_jax.metrics.frame_errors`, evaluated inside the same jitted call), so a clip
of L frames gives L metric frames.

Early stop ("fallen"): when the frame is not completed (root height error >= 0.3 m or orientation error
excluding yaw >= 1.2 rad, the CR test) for more than `fall_seconds` (2 s) in a row, or when the physics
becomes unstable (non-finite state or MuJoCo's bad-acceleration reset). The remaining reference frames
count as not completed (`metrics.summarize`). 2 s rather than 1 s: a get-up takes longer than 1 s, and a
recovery (what the generator is for) must have the chance to count; `fall_seconds=inf` never stops.
`kinematic=True` replays the reference (the robot is pinned to it, no physics): perfect tracking, used to
test the metric pipeline.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from eval import heracles as hz
from eval.observe import FRAME, Observer, frame_view, obs_keys_needed, window_indices
from eval.policy import Tracker, check_normalizer
from eval.sets import ClipRef, PushConfig
from heracles_jax import bodystate, metrics, robot

NJ = robot.NUM_JOINTS
OUT_ERRORS = slice(NJ, NJ + 4)  # joint, height, ori, linvel errors in the act output
OUT_COMPLETED = NJ + 4
OUT_TAIL = 5  # the act output after the action: 4 errors, completed


@dataclasses.dataclass(frozen=True)
class RolloutConfig:
    fall_seconds: float = 2.0
    push: PushConfig = PushConfig()
    seed: int = 0
    kinematic: bool = False
    record: bool = False  # keep the qpos trace (videos)
    record_windows: bool = False  # keep every window the tracker read (tests)
    replan_every: int = 2  # N_exec: control steps between two replans (spec §3)


class Runner:
    """A tracker (+ planner) with its jitted per-step functions, compiled once and reused for every clip."""

    def __init__(self, tracker: Tracker, planner: hz.PlannerLike | None = None,
                 mj_model: mujoco.MjModel | None = None, observer: Observer | None = None,
                 share: Runner | None = None):
        """`share`: a Runner of the same tracker whose observer and compiled step functions to reuse."""
        if share is not None:
            if share.tracker is not tracker:
                raise ValueError("Runner(share=...) needs a runner of the same Tracker object")
            observer = share.observer
        if planner is not None and "bm" in obs_keys_needed(tracker.cfg.net.policy):
            raise ValueError(f"a {tracker.cfg.policy} tracker reads the 'bm' observation, built from the library "
                             "frame as in the MJX env: a generator would not change what it sees (Heracles = "
                             "iFSQ + generator)")
        self.tracker = tracker
        self.planner = planner
        self.observer = Observer(tracker.env_cfg, mj_model) if observer is None else observer
        self.model = self.observer.mj_model
        self.spec = self.observer.spec
        self.env_cfg = tracker.env_cfg
        self.substeps = int(self.env_cfg.substeps)
        self.control_dt = self.substeps * float(self.model.opt.timestep)
        self.data = mujoco.MjData(self.model)
        # an exported tracker (eval.onnx_policy.OnnxTracker) computes its actions on the host, after the
        # jitted observation (a host callback inside the jitted step would cost ~0.3 ms per step)
        self._host_actions = getattr(tracker, "host_actions", None)
        self._act = share._act if share is not None else {
            r: jax.jit(functools.partial(self._act_fn, reset=r)) for r in (True, False)}
        self._q0 = np.asarray(self.spec.default_joint_pos, np.float64)
        self._scale = np.asarray(self.spec.action_scale, np.float64)
        self._act_ids = np.asarray(self.spec.actuator_ids)
        self._warm = False
        self._act_warm = share is not None and share._warm

    def _act_fn(self, params, normalizer, sim, now_row, win_rows, last_action, hist, *, reset: bool):
        obs, hist = self.observer.observe(sim, now_row, win_rows, last_action, hist, reset=reset)
        if self._host_actions is not None:  # the flat observation in place of the action (see _step)
            action = self.tracker.flatten(obs)
        else:
            action = self.tracker.policy_fn(params, normalizer, obs)
        rs = self.observer.robot_state(sim)
        ref = bodystate.from_frame(frame_view(now_row))
        ev = metrics.frame_errors(rs.root_pos, rs.root_quat, rs.root_linvel_b, rs.joint_pos,
                                  ref.root_pos, ref.root_quat, ref.root_linvel_b, ref.joint_pos)
        out = jnp.concatenate([action, jnp.stack([ev[k] for k in metrics.ERROR_KEYS]),
                               ev["completed"].astype(jnp.float32)[None]])
        return out, action, hist

    def _step(self, fn, params, normalizer, sim, now_row, win_rows, last_action, hist):
        """One control step's jitted call -> (out: action, errors, completed (numpy), action, history)."""
        out, action, hist = fn(params, normalizer, sim, now_row, win_rows, last_action, hist)
        out = np.asarray(out)
        if self._host_actions is None:
            return out, action, hist
        action = self._host_actions(out[:-OUT_TAIL])
        return np.concatenate([action, out[-OUT_TAIL:]]), action, hist

    def observation(self, sim, now_row, win_rows, last_action, hist, reset=False):
        """The observation dict (eager; for parity tests and debugging)."""
        return self.observer.observe(jnp.asarray(sim), jnp.asarray(now_row), jnp.asarray(win_rows),
                                     jnp.asarray(last_action), jnp.asarray(hist), reset=reset)

    def warmup(self, clip: ClipRef) -> float:
        """Compile the step functions (and check the normalizer) on a clip; returns the seconds spent."""
        t0 = time.perf_counter()
        d = self.data
        self._set_state(clip, 0)
        sim = self.observer.sim_row(d)
        win = clip.win[window_indices(0, clip.length, self.env_cfg.window)]
        zeros_a = jnp.zeros(NJ)
        hist = jnp.zeros((self.env_cfg.history, 93))
        first_obs = functools.partial(self.observer.observe, reset=True)
        obs, _ = jax.eval_shape(first_obs, sim, clip.frames[0], win, zeros_a, hist)
        check_normalizer(self.tracker, obs)
        for r in ((True, False) if not self._act_warm else ()):
            tr = self.tracker
            out = self._act[r](tr.params, tr.normalizer, sim, clip.frames[0], win, zeros_a, hist)
            jax.block_until_ready(out)
        if self.planner is not None:
            self.planner(sim, clip.win, 0, 0)
        self._warm = self._act_warm = True
        return time.perf_counter() - t0

    def _set_state(self, clip: ClipRef, t: int) -> None:
        d = self.data
        f = FRAME.unpack(clip.frames[t])
        mujoco.mj_resetData(self.model, d)
        d.qpos[:] = f["qpos"]
        d.qvel[:] = f["qvel"]
        d.ctrl[self._act_ids] = f["joint_pos"]
        mujoco.mj_forward(self.model, d)

    def _pin(self, clip: ClipRef, t: int) -> None:
        f = FRAME.unpack(clip.frames[t])
        self.data.qpos[:] = f["qpos"]
        self.data.qvel[:] = f["qvel"]
        mujoco.mj_forward(self.model, self.data)

    def run(self, clip: ClipRef, cfg: RolloutConfig = RolloutConfig(), seed: int = 0,
            init_qpos: np.ndarray | None = None) -> dict[str, Any]:
        """Roll out one clip; returns the clip summary (metrics.summarize) plus per-frame arrays.

        `init_qpos` starts the robot elsewhere than on the reference (zero velocity; the first observation
        is still built from the reference frame, as at an env reset)."""
        if not self._warm:
            self.warmup(clip)
        if self.planner is not None and int(cfg.replan_every) < 1:
            raise ValueError(f"replan_every must be >= 1, got {int(cfg.replan_every)}")
        L = clip.length
        fall_frames = int(round(cfg.fall_seconds * clip.fps)) if math.isfinite(cfg.fall_seconds) else math.inf
        kicks = cfg.push.kicks(L, self.control_dt, seed)
        ref = _ReferenceFeed(self, clip, int(cfg.replan_every), seed)
        params, norm = self.tracker.params, self.tracker.normalizer
        errors = np.zeros((L, 5), np.float32)
        qpos_trace = np.zeros((L, self.model.nq)) if cfg.record else None
        windows = [] if cfg.record_windows else None
        sim = np.empty(self.observer.sim_layout.size, np.float32)
        t0_wall = time.perf_counter()
        self._start(clip, init_qpos)
        bad0 = self.data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number
        last_action, hist = jnp.zeros(NJ), jnp.zeros((self.env_cfg.history, 93))
        t, fail_run, stopped, unstable = 0, 0, False, False
        while True:
            self.observer.sim_row(self.data, sim)
            win = ref.window(sim, t)
            if windows is not None:
                windows.append(np.array(win))
            fn = self._act[t == 0]
            out, last_action, hist = self._step(fn, params, norm, sim, clip.frames[t], win, last_action, hist)
            errors[t, :4], errors[t, 4] = out[OUT_ERRORS], out[OUT_COMPLETED]
            if qpos_trace is not None:
                qpos_trace[t] = self.data.qpos
            fail_run = 0 if out[OUT_COMPLETED] > 0.5 else fail_run + 1
            if fail_run > fall_frames:
                stopped = True
                break
            if t == L - 1:
                break
            if cfg.kinematic:
                self._pin(clip, t + 1)
            elif not self._physics_step(out[:NJ], kicks.get(t + 1), bad0):
                unstable = stopped = True  # frames from t + 1 on count as not completed
                break
            t += 1
        res = self._summary(clip, errors[:t + 1], kicks, time.perf_counter() - t0_wall)
        res.update(stopped=stopped, unstable=unstable, replans=ref.replans)
        if qpos_trace is not None:
            res["qpos"] = qpos_trace[:t + 1]
        if windows is not None:
            res["windows"] = np.stack(windows)
        return res

    def _start(self, clip: ClipRef, init_qpos: np.ndarray | None) -> None:
        """The episode's first state: the clip's first frame, or `init_qpos` at rest."""
        self._set_state(clip, 0)
        if init_qpos is not None:
            self.data.qpos[:] = init_qpos
            self.data.qvel[:] = 0.0
            mujoco.mj_forward(self.model, self.data)

    def _physics_step(self, action: np.ndarray, kick: np.ndarray | None, bad0: int) -> bool:
        """PD targets for `substeps` physics steps, then the push if due; False when the physics blew up
        (MuJoCo's bad-acceleration reset, a non-finite state or |qvel| >= 1e3)."""
        m, d = self.model, self.data
        d.ctrl[self._act_ids] = self._q0 + self._scale * action
        for _ in range(self.substeps):
            mujoco.mj_step(m, d)
        if kick is not None:
            d.qvel[:3] += kick
        return (d.warning[mujoco.mjtWarning.mjWARN_BADQACC].number == bad0
                and bool(np.all(np.isfinite(d.qpos))) and bool(np.all(np.abs(d.qvel) < 1e3)))

    def _summary(self, clip: ClipRef, errors: np.ndarray, kicks: dict, wall: float) -> dict[str, Any]:
        """metrics.summarize over the simulated frames (the rest count as not completed), plus counts."""
        n = len(errors)
        err = {k: errors[:, i].astype(np.float64) for i, k in enumerate(metrics.ERROR_KEYS)}
        err["completed"] = errors[:, 4] > 0.5
        return dict(metrics.summarize(err, clip.length), clip=clip.name, category=clip.category, simulated=n,
                    pushes=sum(1 for s in kicks if s < n), wall_s=wall, sim_s=n / clip.fps, errors=errors)


class _ReferenceFeed:
    """The window the tracker reads at step t: the clip's own frames, or (with a planner) the generator's
    densified plan, replanned every `replan_every` control steps into a buffer (`eval.heracles`)."""

    def __init__(self, runner: Runner, clip: ClipRef, replan_every: int, seed: int):
        self.planner, self.clip, self.n_exec, self.seed = runner.planner, clip, replan_every, seed
        self.W = int(runner.env_cfg.window)
        self.buf_len = hz.buffer_length(self.planner.horizon_frames, self.W, replan_every) \
            if self.planner is not None else 0
        self.buf, self.buf_t0, self.replans = None, 0, 0

    def window(self, sim: np.ndarray, t: int):
        clip = self.clip
        if self.planner is None:
            return clip.win[window_indices(t, clip.length, self.W)]
        if t % self.n_exec == 0:
            self.buf = hz.fill_buffer(self.planner(sim, clip.win, t, self.seed), clip.win, t, self.buf_len)
            self.buf_t0 = t
            self.replans += 1
        return hz.buffer_window(self.buf, self.buf_t0, t, self.W)
