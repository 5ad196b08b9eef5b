"""Evaluation views: new libraries made of pieces of an existing one, for the evaluator to roll out.

- `eval_windows`: every clip cut into ⌈L / max⌉ consecutive windows of equal length, each ≤ `max_seconds`
  (spec §9: rollouts of up to 20 s).
- `discretize`: the "discretized" variant (spec §9): within each clip, the reference is held constant for
  `hold_seconds` at a time (the pose of the first frame of each hold) and jumps abruptly to the next pose;
  every velocity field is zero.
- `fall_recovery_segments` / `fall_recovery_view`: ground-to-standing transitions, detected on the root
  (pelvis) height with hysteresis: the pelvis goes below `low` (0.3 m), later rises above `high` (0.65 m).
  A segment starts at the fall onset (the last frame above `high` before going below `low`; the clip start
  if it starts low) and ends when the pelvis is back above `high`. The view pads each segment by
  `pad_seconds` on both sides (within the clip); a segment longer than `max_seconds` keeps its final
  `max_seconds` (the get-up). Windows of one clip may overlap; each is rolled out on its own.
- `reorder_clips`: the same clips in another order (a learner state's clip order).
Frames are copied with their fields as computed on the full clip (velocities at a window edge are the
central differences of the original), never recomputed.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import jax.numpy as jnp
import numpy as np

from heracles_jax.motion import process
from heracles_jax.motion.library import LibraryMeta, MotionLibrary, library_from_arrays

VELOCITY_FIELDS = (
    "qvel",
    "joint_vel",
    "root_linvel_w",
    "root_angvel_w",
    "root_linvel_b",
    "root_angvel_b",
    "body_linvel",
    "body_angvel",
)


@dataclasses.dataclass(frozen=True)
class Segment:
    """Frames [start, end) of clip `clip` (offsets within the clip), named `name` in a view."""

    clip: int
    start: int
    end: int
    name: str


@dataclasses.dataclass(frozen=True)
class FallSegment:
    """A ground-to-standing transition in clip `clip` (frame offsets within the clip)."""

    clip: int
    start: int  # fall onset: last frame above `high` before the pelvis went below `low` (0 if none)
    ground: int  # first frame below `low`
    end: int  # first frame above `high` after `ground`


def _host(lib: MotionLibrary) -> dict[str, np.ndarray]:
    return {k: np.asarray(getattr(lib, k)) for k in process.FRAME_FIELDS}


def sub_library(
    lib: MotionLibrary, meta: LibraryMeta, segments: Sequence[Segment], frame_map=None
) -> tuple[MotionLibrary, LibraryMeta]:
    """A new library of the given segments (in order). `frame_map(seg) -> offsets` may replace the frame
    offsets of a segment (default: start .. end − 1)."""
    if not segments:
        raise ValueError("sub_library: no segments")
    starts = np.asarray(lib.clip_start)
    lengths = np.asarray(lib.clip_length)
    idx, seg_len = [], []
    for s in segments:
        if not (0 <= s.start < s.end <= lengths[s.clip]):
            raise ValueError(f"segment {s} outside clip {s.clip} of {lengths[s.clip]} frames")
        offs = np.arange(s.start, s.end) if frame_map is None else np.asarray(frame_map(s))
        idx.append(starts[s.clip] + offs)
        seg_len.append(len(offs))
    idx = np.concatenate(idx)
    fields = {k: v[idx] for k, v in _host(lib).items()}
    cat = np.asarray(lib.clip_category)
    new_meta = LibraryMeta(
        clip_names=tuple(s.name for s in segments),
        clip_categories=tuple(meta.clip_categories[s.clip] for s in segments),
        category_names=meta.category_names,
        clip_sources=tuple(meta.clip_sources[s.clip] for s in segments),
        fps=meta.fps,
        bin_frames=meta.bin_frames,
    )
    return library_from_arrays(
        fields, seg_len, [int(cat[s.clip]) for s in segments], meta.bin_frames
    ), new_meta


def reorder_clips(
    lib: MotionLibrary, meta: LibraryMeta, names: Sequence[str], where: str = "library", allow_extra: bool = False
) -> tuple[MotionLibrary, LibraryMeta]:
    """The same clips in the order `names` (e.g. the order a learner state's bin sampler was trained in:
    a corpus rebuilt from the same files listed in another order). Frames are copied, never recomputed.
    Raises ValueError naming `where` and the clips missing or extra when the two sets differ; with
    `allow_extra`, clips not in `names` follow them in the library's order (a grown corpus)."""
    names = list(names)
    have = list(meta.clip_names)
    missing, extra = sorted(set(names) - set(have)), sorted(set(have) - set(names))
    if allow_extra and not missing and len(set(names)) == len(names):
        known = set(names)
        names, extra = names + [n for n in have if n not in known], []
    if missing or extra or len(names) != len(have):
        raise ValueError(f"{where}: other clips than expected ({len(have)} here, {len(names)} expected; "
                         f"missing {missing[:3]}{'...' if len(missing) > 3 else ''}, "
                         f"extra {extra[:3]}{'...' if len(extra) > 3 else ''})")
    if names == have:
        return lib, meta
    lengths = np.asarray(lib.clip_length)
    segs = [Segment(c, 0, int(lengths[c]), n) for c, n in ((meta.clip_id(n), n) for n in names)]
    return sub_library(lib, meta, segs)


def window_segments(lib: MotionLibrary, meta: LibraryMeta, max_seconds: float = 20.0) -> list[Segment]:
    """Each clip cut into ⌈L / max⌉ consecutive windows of (nearly) equal length ≤ `max_seconds`."""
    max_frames = max(2, int(round(max_seconds * meta.fps)))
    out = []
    for c, length in enumerate(np.asarray(lib.clip_length)):
        n = int(np.ceil(length / max_frames))
        edges = np.round(np.linspace(0, length, n + 1)).astype(int)
        for w in range(n):
            name = meta.clip_names[c] if n == 1 else f"{meta.clip_names[c]}@{w}"
            out.append(Segment(c, int(edges[w]), int(edges[w + 1]), name))
    return out


def eval_windows(
    lib: MotionLibrary, meta: LibraryMeta, max_seconds: float = 20.0
) -> tuple[MotionLibrary, LibraryMeta]:
    """The library as windows of ≤ `max_seconds` (names "<clip>@<k>" when a clip is cut)."""
    return sub_library(lib, meta, window_segments(lib, meta, max_seconds))


def discretize(
    lib: MotionLibrary, meta: LibraryMeta, hold_seconds: float = 0.5
) -> tuple[MotionLibrary, LibraryMeta]:
    """Piecewise-constant variant: each clip's pose held for `hold_seconds`, then an abrupt jump; zero
    velocities. Same clips, names and lengths."""
    hold = max(1, int(round(hold_seconds * meta.fps)))
    lengths = np.asarray(lib.clip_length)
    segs = [Segment(c, 0, int(n), meta.clip_names[c]) for c, n in enumerate(lengths)]
    new, new_meta = sub_library(lib, meta, segs, frame_map=lambda s: (np.arange(s.end) // hold) * hold)
    return new.replace(**{k: jnp.zeros_like(getattr(new, k)) for k in VELOCITY_FIELDS}), new_meta


def detect_fall_recovery(z: np.ndarray, low: float = 0.3, high: float = 0.65) -> list[tuple[int, int, int]]:
    """(start, ground, end) frame triples of ground-to-standing transitions in a root-height series."""
    z = np.asarray(z)
    out = []
    down = None
    last_high = None
    for k, h in enumerate(z):
        if down is None:
            if h > high:
                last_high = k
            if h < low:
                down = k
        elif h > high:
            out.append((0 if last_high is None else last_high, down, k))
            down = None
            last_high = k
    return out


def fall_recovery_segments(
    lib: MotionLibrary, meta: LibraryMeta, low: float = 0.3, high: float = 0.65
) -> list[FallSegment]:
    """Every ground-to-standing transition in the library (pelvis below `low`, then above `high`)."""
    z = np.asarray(lib.root_pos[:, 2])
    starts, lengths = np.asarray(lib.clip_start), np.asarray(lib.clip_length)
    out = []
    for c, (s, n) in enumerate(zip(starts, lengths)):
        out += [FallSegment(c, a, g, e) for a, g, e in detect_fall_recovery(z[s : s + n], low, high)]
    return out


def fall_recovery_view(
    lib: MotionLibrary,
    meta: LibraryMeta,
    low: float = 0.3,
    high: float = 0.65,
    max_seconds: float = 20.0,
    pad_seconds: float = 1.0,
) -> tuple[MotionLibrary, LibraryMeta]:
    """The fall-and-recovery subset: one window per detected transition (names "<clip>@fall<k>")."""
    segs = fall_recovery_segments(lib, meta, low, high)
    if not segs:
        raise ValueError("fall_recovery_view: no ground-to-standing transition in the library")
    pad = int(round(pad_seconds * meta.fps))
    max_frames = int(round(max_seconds * meta.fps))
    lengths = np.asarray(lib.clip_length)
    out, count = [], {}
    for f in segs:
        end = min(int(lengths[f.clip]), f.end + pad + 1)
        start = max(0, f.start - pad, end - max_frames)
        k = count.get(f.clip, 0)
        count[f.clip] = k + 1
        out.append(Segment(f.clip, start, end, f"{meta.clip_names[f.clip]}@fall{k}"))
    return sub_library(lib, meta, out)
