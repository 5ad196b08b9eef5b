"""Motion library: readers, validation, resampling + FK, the on-device library, evaluation views, the
synthetic default corpus. ``python -m heracles_jax.motion {build,info}`` is the CLI."""

from __future__ import annotations

import pathlib
from collections.abc import Sequence

from heracles_jax.motion.build import BuildConfig, BuildReport, build_library, load_clips
from heracles_jax.motion.formats import read_motion
from heracles_jax.motion.library import (
    Clip,
    LibraryMeta,
    MotionFrame,
    MotionLibrary,
    bin_of_frame,
    clip_last_index,
    frame_index,
    frames_remaining,
    future_window_indices,
    get_frame,
    library_from_clips,
    load_library,
    sample_start,
    save_library,
    uniform_bin_probs,
)
from heracles_jax.motion.raw import CATEGORIES, RawMotion, category_from_name
from heracles_jax.motion.synthetic import default_library, synthetic_clips
from heracles_jax.motion.validate import MotionFormatError
from heracles_jax.motion.views import (
    Segment,
    discretize,
    eval_windows,
    fall_recovery_segments,
    fall_recovery_view,
    reorder_clips,
    sub_library,
)


def is_cache_file(path: str | pathlib.Path) -> bool:
    """True for a library cache written by `save_library`."""
    from heracles_jax.motion.formats import _is_cache

    p = pathlib.Path(path)
    return p.is_file() and p.suffix == ".npz" and _is_cache(p)


def load_motions(
    source: str | pathlib.Path | Sequence[str | pathlib.Path] | None = None, cfg: BuildConfig | None = None
) -> tuple[MotionLibrary, LibraryMeta]:
    """The library for a run: the synthetic default when `source` is None, a cache file as saved, anything
    else (files/folders) built (MJX FK)."""
    cfg = BuildConfig() if cfg is None else cfg
    if source is None:
        return default_library(cfg.bin_seconds)
    if isinstance(source, (str, pathlib.Path)):
        if is_cache_file(source):
            return load_library(source, bin_frames=cfg.bin_frames)
        source = [source]
    lib, meta, _ = build_library(source, cfg)
    return lib, meta


__all__ = [
    "CATEGORIES",
    "BuildConfig",
    "BuildReport",
    "Clip",
    "LibraryMeta",
    "MotionFormatError",
    "MotionFrame",
    "MotionLibrary",
    "RawMotion",
    "Segment",
    "bin_of_frame",
    "build_library",
    "category_from_name",
    "clip_last_index",
    "default_library",
    "discretize",
    "eval_windows",
    "fall_recovery_segments",
    "fall_recovery_view",
    "frame_index",
    "frames_remaining",
    "future_window_indices",
    "get_frame",
    "is_cache_file",
    "library_from_clips",
    "load_clips",
    "load_library",
    "reorder_clips",
    "load_motions",
    "read_motion",
    "sample_start",
    "save_library",
    "sub_library",
    "synthetic_clips",
    "uniform_bin_probs",
]
