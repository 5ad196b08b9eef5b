"""The CPU evaluator's rollout protocol (`eval.rollout`), batched and jitted in MJX: one env of
`envs.tracking.TrackingEnv` per (clip window, push, seed), every env started on frame 0 of its window.

Env settings (`eval_env_config`): the tracker's observation config with domain randomization off (nominal
friction/CoM/joint offsets, no training pushes, no reference perturbation), observation noise scale 0 (the
settings `tests/test_eval_parity.py` shows give the CPU evaluator's observation), failure terminations off
(thresholds ∞) and no episode cap, so nothing cuts an episode: each window is rolled out once over its full
length. The env still truncates at a window's last frame and resets a non-finite env; both happen at or
after the last frame this module reads.

Per control step t (0-based, all envs in lockstep): [Heracles: replan when t % replan_every == 0] → the
tracker's action from the current observation → `env.step` with the push due at frame t + 1 passed as the
env's external kick (the CPU evaluator adds it right after the physics, to the world linear root velocity)
→ the env's per-frame metrics (`heracles_jax.metrics.frame_errors`) of frame t + 1 against the window's
library frame. Frame 0 is the reset state. `chunk_steps` steps run in one jitted `lax.scan`; the host
stops when every env is finished (its last frame, the 2 s fall rule, or a non-finite state), and
`stop_frames` applies the CPU evaluator's early-stop rule to the recorded frames.

Heracles: every `replan_every` steps the generator's `plan_one` (vmapped over envs) reads each robot's
pose and the library frame at t + lookahead (clamped at the window end) and its frames fill the env's
reference buffer (`TrackingEnv.set_reference_buffer`), exactly as `eval.heracles.Planner` / `fill_buffer`
(the batched functions live in `heracles_jax.generator.loop`, shared with the training env `envs.generated`).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs.config import EnvConfig, TerminationConfig
from envs.tracking import TrackingEnv
from eval.observe import FRAME
from eval.sets import ClipRef
from heracles_jax import bodystate, metrics
from heracles_jax import rotations as rot
from heracles_jax.generator import loop
from heracles_jax.motion import library as mlib

MIN_PUSH_SLOTS = 64  # pushes per env the kick table holds (more only when a job needs it: a recompile)
NO_PUSH = 2**30  # push interval (steps) of an env without pushes


def eval_env_config(env_cfg: EnvConfig, impl: str = "jax") -> EnvConfig:
    """The tracker's env config at evaluation settings (module docstring)."""
    inf = float("inf")
    return dataclasses.replace(
        env_cfg.clean(), impl=impl, max_episode_steps=2**30,
        termination=TerminationConfig(root_height=inf, root_tilt=inf, end_effector_height=inf, min_steps=0),
    )


def library_from_refs(clips: Sequence[ClipRef], bin_frames: int = 50) -> mlib.MotionLibrary:
    """A motion library of exactly the frames the CPU evaluator reads (the ClipRefs' FRAME rows)."""
    rows = np.concatenate([c.frames for c in clips], axis=0)
    fields = {k: np.ascontiguousarray(v) for k, v in FRAME.unpack(rows).items()}
    return mlib.library_from_arrays(fields, [c.length for c in clips], [0] * len(clips), bin_frames)


@struct.dataclass
class Batch:
    """Per-env inputs (leading dim num_envs)."""

    start: jax.Array  # () int32 flat library index of the window's frame 0
    length: jax.Array  # () int32 frames of the window
    seed: jax.Array  # () int32 the job seed (pushes, generator noise)
    every: jax.Array  # () int32 steps between pushes (NO_PUSH: none)
    kicks: jax.Array  # (P, 3) world linear-velocity kick of push k (at frame (k + 1) * every)


@dataclasses.dataclass(frozen=True)
class EnvJob:
    """One rollout: window `clip` (index into the library's clips), kicks {frame: (3,)} and seed."""

    clip: int
    seed: int
    kicks: dict[int, np.ndarray]


def stop_frames(completed: np.ndarray, nonfinite: np.ndarray, lengths: np.ndarray, recorded: int,
                fall_frames: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The CPU evaluator's stop rule on (T, n) per-frame flags of `recorded` frames: (simulated frames,
    stopped, unstable, decided). A fall stops after frame f, the first with more than `fall_frames`
    consecutive failed frames (f + 1 simulated); a non-finite state at frame u ends the rollout before it
    (u simulated); otherwise the window's length. `decided`: the outcome is known from `recorded` frames."""
    T, n = completed.shape
    t = np.arange(T)[:, None]
    last_ok = np.maximum.accumulate(np.where(completed, t, -1), axis=0)
    valid = t < lengths[None]
    fell = ((t - last_ok) > fall_frames) & valid
    bad = nonfinite.astype(bool) & valid & (t >= 1)
    big = np.iinfo(np.int64).max // 2
    f = np.where(fell.any(0), fell.argmax(0), big)
    u = np.where(bad.any(0), bad.argmax(0), big)
    sim = np.minimum(np.minimum(f + 1, u), lengths)
    unstable = u < np.minimum(f + 1, lengths)
    stopped = unstable | (f < lengths)
    decided = stopped | (recorded >= lengths)
    return sim, stopped, unstable, decided


class BatchRunner:
    """A tracker (+ generator) over batches of `num_envs` envs, its jitted reset and chunk reused."""

    def __init__(self, tracker: Any, num_envs: int, impl: str = "jax", generator: Any = None,
                 replan_every: int = 2, lookahead: int | None = None, chunk_steps: int = 50,
                 gate: tuple[float, float] | None = None):
        if generator is not None and replan_every < 1:
            raise ValueError(f"replan_every must be >= 1, got {replan_every}")
        self.tracker, self.generator = tracker, generator
        self.gate = None if gate is None else (float(gate[0]), float(gate[1]))  # (height m, tilt rad)
        self.num_envs, self.chunk_steps = int(num_envs), int(chunk_steps)
        self.replan_every = int(replan_every)
        cfg = eval_env_config(tracker.env_cfg, impl)
        if generator is not None:
            self.horizon = int(generator.cfg.horizon_frames)
            self.lookahead = self.horizon if lookahead is None else int(lookahead)
            buf = loop.buffer_length(self.horizon, cfg.window, self.replan_every)
            self.env = TrackingEnv(cfg, self.num_envs, reference="buffer", buffer_len=buf)
        else:
            self.env = TrackingEnv(cfg, self.num_envs)
        self.control_dt = self.env.control_dt
        self._qadr = jnp.asarray(np.asarray(self.env.spec.qpos_adr))
        self._reset = jax.jit(self._reset_fn)
        self._chunk = jax.jit(self._chunk_fn)

    # ------------------------------------------------------------------ jitted pieces
    def _reset_fn(self, params, batch: Batch):
        state = self.env.reset_at(jax.random.PRNGKey(0), batch.start, params)
        qpos, qvel = state.data.qpos, state.data.qvel  # the reset state (RSI: the window's frame 0)
        quat = qpos[:, 3:7]
        ref = bodystate.from_frame(mlib.get_frame(params.lib, batch.start))
        ev = metrics.frame_errors(qpos[:, :3], quat, rot.quat_rotate_inv(quat, qvel[:, :3]),
                                  qpos[:, self._qadr], ref.root_pos, ref.root_quat, ref.root_linvel_b,
                                  ref.joint_pos)
        row = jnp.stack([ev[k] for k in metrics.ERROR_KEYS] + [jnp.zeros_like(ev["joint_err"])], -1)
        return state, row

    def _kick(self, batch: Batch, frame: jax.Array) -> jax.Array:
        """(n, 6) the push due at `frame` (the CPU schedule: frames every, 2·every, ... < length)."""
        k = frame // batch.every - 1
        due = (frame % batch.every == 0) & (k >= 0) & (frame < batch.length)
        lin = jnp.take_along_axis(batch.kicks, jnp.clip(k, 0, batch.kicks.shape[1] - 1)[:, None, None], 1)[:, 0]
        return jnp.concatenate([jnp.where(due[:, None], lin, 0.0), jnp.zeros_like(lin)], -1)

    def _replan(self, state, t, lib, batch: Batch, gen):
        """The generator writes every env's reference buffer (eval.heracles.Planner + fill_buffer; with a
        gate, only off the reference: eval.heracles.GatedPlanner)."""
        cfg, qpos = self.generator.cfg, state.data.qpos
        frame, last = batch.start + t, batch.start + batch.length - 1
        frames, _ = loop.planned_buffer(gen, cfg, qpos, self._qadr, lib, frame, last,
                                        loop.episode_keys(cfg, batch.seed, t), self.lookahead,
                                        self.env.buffer_len, self.gate)
        return self.env.set_reference_buffer(state, frames)

    def _chunk_fn(self, params, tparams, gen, batch: Batch, state, t0):
        tr, probs = self.tracker, mlib.uniform_bin_probs(params.lib)

        def body(carry, _):
            state, t = carry
            if self.generator is not None:
                state = jax.lax.cond(t % self.replan_every == 0,
                                     lambda s: self._replan(s, t, params.lib, batch, gen), lambda s: s, state)
            action = tr.policy_fn(tparams[0], tparams[1], state.obs)
            state = self.env.step(state, action, probs, params, self._kick(batch, t + 1))
            m = state.metrics
            row = jnp.stack([m[f"track/{k}"] for k in metrics.ERROR_KEYS] + [m["nonfinite"]], -1)
            return (state, t + 1), row

        (state, t), rows = jax.lax.scan(body, (state, t0), None, length=self.chunk_steps)
        return state, t, rows

    # ------------------------------------------------------------------ host loop
    def make_batch(self, lib: mlib.MotionLibrary, jobs: Sequence[EnvJob]) -> Batch:
        """Device inputs of up to num_envs jobs (padded with copies of the first)."""
        if not 0 < len(jobs) <= self.num_envs:
            raise ValueError(f"a batch holds 1..{self.num_envs} jobs, got {len(jobs)}")
        jobs = list(jobs) + [jobs[0]] * (self.num_envs - len(jobs))
        starts, lens = np.asarray(lib.clip_start), np.asarray(lib.clip_length)
        slots = max(MIN_PUSH_SLOTS, max(len(j.kicks) for j in jobs))
        kicks = np.zeros((self.num_envs, slots, 3), np.float32)
        every = np.full(self.num_envs, NO_PUSH, np.int32)
        for i, j in enumerate(jobs):
            if j.kicks:
                steps = sorted(j.kicks)
                every[i] = steps[0]
                if steps != list(range(steps[0], steps[0] * (len(steps) + 1), steps[0])):
                    raise ValueError(f"kicks must be periodic from their interval, got steps {steps}")
                kicks[i, : len(steps)] = [j.kicks[s] for s in steps]
        return Batch(start=jnp.asarray(starts[[j.clip for j in jobs]], jnp.int32),
                     length=jnp.asarray(lens[[j.clip for j in jobs]], jnp.int32),
                     seed=jnp.asarray([j.seed for j in jobs], jnp.int32), every=jnp.asarray(every),
                     kicks=jnp.asarray(kicks))

    def _args(self) -> tuple[Any, Any]:
        tr, g = self.tracker, self.generator
        return (tr.params, tr.normalizer), ((g.params, g.stats) if g is not None else None)

    def warmup(self, params, batch: Batch) -> float:
        """Compile the reset and the chunk (one chunk is run); returns the seconds spent."""
        t0 = time.perf_counter()
        state, _ = self._reset(params, batch)
        jax.block_until_ready(self._chunk(params, *self._args(), batch, state, jnp.int32(0)))
        return time.perf_counter() - t0

    def run(self, params, batch: Batch, fall_frames: float, log=None,
            log_every_s: float = 30.0) -> tuple[np.ndarray, ...]:
        """Roll out one batch: errors (T, n, 5) (4 errors + completed), then per env the simulated frames,
        stopped and unstable (`stop_frames`). `log(str)`, when given, hears the progress every `log_every_s`."""
        tparams, gen = self._args()
        lengths = np.asarray(batch.length)
        state, row0 = self._reset(params, batch)
        rows = [np.asarray(row0)[None]]
        t, recorded = jnp.int32(0), 1
        t0 = t_log = time.perf_counter()
        while True:
            err = np.concatenate(rows, 0)
            completed = (err[..., 1] < metrics.HEIGHT_LIMIT) & (err[..., 2] < metrics.ORIENTATION_LIMIT)
            sim, stopped, unstable, decided = stop_frames(completed, err[..., 4], lengths, recorded,
                                                          fall_frames)
            if decided.all():
                break
            if log is not None and time.perf_counter() - t_log > log_every_s:
                t_log = time.perf_counter()
                log(f"    frame {recorded - 1} of {int(lengths.max())}: {int((~decided).sum())} of "
                    f"{len(lengths)} rollouts running ({t_log - t0:.0f} s)")
            state, t, out = self._chunk(params, tparams, gen, batch, state, t)
            rows.append(np.asarray(out))
            recorded += self.chunk_steps
        out = err.copy()
        out[..., 4] = completed
        return out, sim, stopped, unstable


def fall_frames(fall_seconds: float, fps: float) -> float:
    return float(round(fall_seconds * fps)) if math.isfinite(fall_seconds) else math.inf
