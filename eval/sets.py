"""Evaluation sets built from any motion library, and the push protocol.

Sets (spec §9), each a list of `ClipRef` (host arrays of one clip, ready for a rollout):
  full           every clip cut into windows of at most `max_seconds` (20 s) (`views.eval_windows`)
  discretized    the full set with the reference held for `hold_seconds` and then jumping
                 (`views.discretize`: piecewise-constant poses, zero velocities)
  fall_recovery  ground-to-standing transitions (`views.fall_recovery_view`; empty when there are none)

Push protocol: a horizontal root-velocity kick of `magnitude` m/s (plus an optional vertical part) every
`interval_s` seconds, first at `interval_s`, applied right after a control step (as the MJX env's training
pushes). Its direction is uniform on the circle, drawn from a generator seeded by (seed, set, clip, push
size) through CRC32, so every run and every worker sees the same pushes. A sweep evaluates one set at
several magnitudes and gives the robustness curve CR(push size).
"""

from __future__ import annotations

import dataclasses
import zlib
from collections.abc import Sequence

import numpy as np

from eval.observe import frames_to_rows
from heracles_jax.motion import process, views
from heracles_jax.motion.library import LibraryMeta, MotionLibrary

SET_NAMES = ("full", "discretized", "fall_recovery")


@dataclasses.dataclass(frozen=True)
class ClipRef:
    """One clip to roll out: FRAME rows (T, F) and WIN rows (T, 71) (see eval.observe)."""

    name: str
    category: str
    frames: np.ndarray
    win: np.ndarray
    fps: float = 50.0

    @property
    def length(self) -> int:
        return int(self.frames.shape[0])

    @property
    def seconds(self) -> float:
        return self.length / self.fps


@dataclasses.dataclass(frozen=True)
class PushConfig:
    """Velocity kicks: `magnitude` m/s horizontal (random direction), `vertical` m/s up, every
    `interval_s` s (first at `interval_s`). magnitude = vertical = 0 disables."""

    magnitude: float = 0.0
    interval_s: float = 2.0
    vertical: float = 0.0

    @property
    def enabled(self) -> bool:
        return self.magnitude > 0 or self.vertical != 0

    def interval_steps(self, control_dt: float) -> int:
        return max(1, int(round(self.interval_s / control_dt)))

    def kicks(self, num_steps: int, control_dt: float, seed: int) -> dict[int, np.ndarray]:
        """{step: (3,) world linear-velocity kick} for steps 1 .. num_steps−1."""
        if not self.enabled:
            return {}
        every = self.interval_steps(control_dt)
        steps = list(range(every, num_steps, every))
        rng = np.random.default_rng(seed)
        ang = rng.uniform(0.0, 2 * np.pi, len(steps))
        return {s: np.array([self.magnitude * np.cos(a), self.magnitude * np.sin(a), self.vertical])
                for s, a in zip(steps, ang)}


def stable_seed(*parts: object) -> int:
    """A process-independent 31-bit seed from any printable parts (CRC32 of their repr)."""
    return zlib.crc32(repr(parts).encode()) & 0x7FFFFFFF


def clip_refs(lib: MotionLibrary, meta: LibraryMeta, max_clips: int | None = None) -> list[ClipRef]:
    """Every clip of a library as a ClipRef (host copies)."""
    fields = {k: np.asarray(getattr(lib, k)) for k in process.FRAME_FIELDS}
    starts, lengths = np.asarray(lib.clip_start), np.asarray(lib.clip_length)
    frames, win = frames_to_rows(fields)
    out = []
    for c, (s, n) in enumerate(zip(starts, lengths)):
        out.append(ClipRef(meta.clip_names[c], meta.clip_categories[c], frames[s: s + n].copy(),
                           win[s: s + n].copy(), float(meta.fps)))
    return out[:max_clips] if max_clips else out


def build_sets(lib: MotionLibrary, meta: LibraryMeta, names: Sequence[str] = SET_NAMES,
               max_seconds: float = 20.0, hold_seconds: float = 0.5,
               max_clips: int | None = None) -> dict[str, list[ClipRef]]:
    """The requested evaluation sets (see the module docstring); a set with no clips maps to []."""
    unknown = [n for n in names if n not in SET_NAMES]
    if unknown:
        raise ValueError(f"unknown evaluation set(s) {unknown}; choose from {SET_NAMES}")
    out: dict[str, list[ClipRef]] = {}
    full = None
    if "full" in names or "discretized" in names:
        full = views.eval_windows(lib, meta, max_seconds)
    if "full" in names:
        out["full"] = clip_refs(*full, max_clips=max_clips)
    if "discretized" in names:
        disc = views.discretize(*full, hold_seconds=hold_seconds)
        out["discretized"] = clip_refs(*disc, max_clips=max_clips)
    if "fall_recovery" in names:
        try:
            out["fall_recovery"] = clip_refs(*views.fall_recovery_view(lib, meta, max_seconds=max_seconds),
                                             max_clips=max_clips)
        except ValueError:  # no ground-to-standing transition in this library
            out["fall_recovery"] = []
    return {n: out[n] for n in names}


def _solver_arg(text: str) -> tuple[int, int]:
    """`--solver I,LS` -> (I, LS) (robot.parse_solver), as an argparse type."""
    import argparse

    from heracles_jax import robot

    try:
        return robot.parse_solver(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def solver_note(solver) -> str:
    """The report header's note of a `--solver` budget ('' for the model's own)."""
    return f" Newton solver: {solver[0]} iterations, {solver[1]} line-search (--solver)." if solver else ""


def add_protocol_args(p, sweep_help: str = "push sizes (m/s) for the robustness curve") -> None:
    """The evaluation-protocol flags shared by eval.sim2sim and eval.mjx_eval (one definition, so the two
    evaluators cannot drift apart): methods, corpus, sets, windows, pushes, early stop, baseline."""
    import pathlib

    root = pathlib.Path(__file__).resolve().parents[1]
    p.add_argument("--method", action="append", default=[], metavar="NAME=TRACKER[+GEN][@k=v]",
                   help="a method to evaluate (repeatable); default: the checkpoints in --checkpoints")
    p.add_argument("--checkpoints", default=str(root / "checkpoints"), help="shipped checkpoints folder")
    p.add_argument("--rows", nargs="+", default=None, metavar="NAME",
                   help="only these rows of the --checkpoints methods, in this order (e.g. iFSQ 'Heracles gated')")
    p.add_argument("--motions", nargs="*", default=None, help="motion files/folders or a library cache "
                   "(default: the synthetic corpus)")
    p.add_argument("--sets", nargs="+", default=list(SET_NAMES), choices=SET_NAMES)
    p.add_argument("--max-seconds", type=float, default=20.0, help="rollout windows of at most this long")
    p.add_argument("--hold-seconds", type=float, default=0.5, help="hold time of the discretized variant")
    p.add_argument("--max-clips", type=int, default=None, help="at most this many clips per set")
    p.add_argument("--push-sweep", nargs="*", type=float, default=[0.5, 1.0, 1.5],
                   help=f"{sweep_help} (0 = the unpushed set; none: no sweep)")
    p.add_argument("--push-interval", type=float, default=2.0, help="seconds between pushes")
    p.add_argument("--push-set", default="full", choices=SET_NAMES, help="set the push sweep runs on")
    p.add_argument("--fall-seconds", type=float, default=2.0,
                   help="stop an episode after this long continuously not completed (inf: never)")
    p.add_argument("--baseline", default=None, help="method the relative changes refer to (default: first)")
    p.add_argument("--solver", type=_solver_arg, default=(), metavar="I,LS",
                   help="Newton iterations and line-search iterations of the simulator for every method "
                        "(default: the model's 3,5, the training budget)")
