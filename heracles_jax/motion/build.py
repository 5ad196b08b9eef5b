"""Batch build: motion files/folders -> validated, resampled clips -> library.

A batch stops at the first bad file (raising its `MotionFormatError`) unless ``skip_bad``; either way the
report lists every file skipped and why, and every warning (e.g. joints clipped to the model's limits).
"""

from __future__ import annotations

import dataclasses
import fnmatch
import pathlib
from collections.abc import Callable, Iterable

import mujoco
import numpy as np

from heracles_jax import robot
from heracles_jax.motion import floor, formats, mirror, process
from heracles_jax.motion.library import Clip, LibraryMeta, MotionLibrary, library_from_clips
from heracles_jax.motion.raw import category_from_name
from heracles_jax.motion.validate import JointLimits, MotionFormatError, validate_motion


@dataclasses.dataclass(frozen=True)
class BuildConfig:
    """How files become a library."""

    fps: float = process.CONTROL_FPS  # library (control) rate
    bin_seconds: float = 1.0  # adaptive-sampling bin length
    source_fps: float | None = None  # rate of files that carry none (CSV default: 30)
    skip_bad: bool = False  # skip bad files (listed in the report) instead of stopping
    interp: process.Interp = "linear"  # positions and joints; root orientation always slerp
    fk: str = "mjx"  # "mjx" or "host"
    # clip-name patterns (fnmatch, e.g. "fallAndGetUp*") whose clips also enter left-right mirrored, named
    # NAME_mirror (`motion.mirror`): an augmentation for scarce motions
    mirror: tuple[str, ...] = ()
    # clip-name patterns whose clips (mirrored copies included) get their sunk frames lifted to the floor
    # (`motion.floor`: retargeted ground motions put knees and elbows below z = 0)
    floor: tuple[str, ...] = ()

    @property
    def bin_frames(self) -> int:
        return max(1, int(round(self.bin_seconds * self.fps)))


@dataclasses.dataclass
class BuildReport:
    """What a batch read: files, clips, skipped files (path, problem) and warnings."""

    files: list[str] = dataclasses.field(default_factory=list)
    clips: int = 0
    skipped: list[tuple[str, str]] = dataclasses.field(default_factory=list)
    warnings: list[str] = dataclasses.field(default_factory=list)

    def summary(self) -> str:
        lines = [f"read {len(self.files)} files, {self.clips} clips; skipped {len(self.skipped)}"]
        lines += [f"  skipped {p}: {why}" for p, why in self.skipped]
        lines += [f"  warning: {w}" for w in self.warnings]
        return "\n".join(lines)


def load_clips(
    sources: Iterable[str | pathlib.Path],
    cfg: BuildConfig = BuildConfig(),
    *,
    mj_model: mujoco.MjModel | None = None,
    log: Callable[[str], None] | None = None,
) -> tuple[list[Clip], BuildReport]:
    """Read, validate and resample every motion under `sources` (files or folders)."""
    m = robot.load_mj_model() if mj_model is None else mj_model
    limits = JointLimits.from_model(m)
    report = BuildReport()
    clips: list[Clip] = []
    mirrored: set[str] = set()  # the mirror patterns that matched a clip
    try:
        paths = formats.discover(sources)
    except MotionFormatError as e:
        if not cfg.skip_bad:
            raise
        report.skipped.append((e.path, e.problem))
        paths = formats.discover(s for s in sources if pathlib.Path(s).exists())
    for path in paths:
        try:
            raws = formats.read_motion(path, cfg.source_fps)
            new = []
            # mirrored copies are validated and resampled as clips of their own
            matches = [{pat for pat in cfg.mirror if fnmatch.fnmatchcase(r.name, pat)} for r in raws]
            mirrored.update(*matches)
            raws = list(raws) + [mirror.mirror_motion(r) for r, pats in zip(raws, matches) if pats]
            for raw in raws:
                raw, warns = validate_motion(raw, limits)
                qpos = process.resample(raw, cfg.fps, cfg.interp)
                if any(fnmatch.fnmatchcase(raw.name, pat) for pat in cfg.floor):
                    qpos, warn = _lift(raw.name, qpos, m)
                    report.warnings.extend(warn)
                cat = raw.category or category_from_name(raw.name)
                new.append(Clip(raw.name, cat, str(path), qpos))
                report.warnings.extend(warns)
        except MotionFormatError as e:
            if not cfg.skip_bad:
                raise
            report.skipped.append((e.path, e.problem))
            if log:
                log(f"skipped {e}")
            continue
        report.files.append(str(path))
        clips.extend(new)
    report.clips = len(clips)
    report.warnings.extend(f"mirror pattern {pat!r} matched no clip" for pat in cfg.mirror if pat not in mirrored)
    if not clips:
        raise MotionFormatError(", ".join(str(s) for s in sources), "no usable motion clips found")
    return _unique_names(clips), report


def _lift(name: str, qpos: np.ndarray, m: mujoco.MjModel) -> tuple[np.ndarray, list[str]]:
    """`floor.lift` of one clip, with a report line when it moved any frame."""
    lifted, offset = floor.lift(qpos, m)
    moved = offset > 1e-6
    if not moved.any():
        return qpos, []
    return lifted.astype(qpos.dtype), [f"{name}: {int(moved.sum())} of {len(qpos)} frames lifted to the floor, by up "
                                       f"to {100 * offset.max():.1f} cm (motion.floor)"]


def _unique_names(clips: list[Clip]) -> list[Clip]:
    """Suffix repeated clip names with #2, #3, ... (names are lookup keys)."""
    seen: dict[str, int] = {}
    out = []
    for c in clips:
        k = seen.get(c.name, 0) + 1
        seen[c.name] = k
        out.append(c if k == 1 else dataclasses.replace(c, name=f"{c.name}#{k}"))
    return out


def build_library(
    sources: Iterable[str | pathlib.Path],
    cfg: BuildConfig = BuildConfig(),
    *,
    mj_model: mujoco.MjModel | None = None,
    log: Callable[[str], None] | None = None,
) -> tuple[MotionLibrary, LibraryMeta, BuildReport]:
    """Files/folders -> library (see `load_clips` and `library.library_from_clips`)."""
    m = robot.load_mj_model() if mj_model is None else mj_model
    sources = list(sources)
    clips, report = load_clips(sources, cfg, mj_model=m, log=log)
    lib, meta = library_from_clips(clips, fps=cfg.fps, bin_frames=cfg.bin_frames, fk=cfg.fk, mj_model=m)
    return lib, meta, report
