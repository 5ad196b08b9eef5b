"""The raw motion every reader returns and what the readers share.

`RawMotion`: one clip as read from a file, in our layout (quaternions wxyz, 29 joints in spec order, float64,
source frame rate), not yet validated. Clip names (`clip_name`: the file's stem, or its folder's name for
generic stems like ``motion.npz``) and motion categories parsed from them (`CATEGORIES`,
`category_from_name`); `CACHE_KEY`, the marker array of our library cache files; `_scalar`, a number from a
file entry. The readers are in `formats` (CSV, NPZ, our cache; `read_motion` dispatches) and `pickles`.
"""

from __future__ import annotations

import dataclasses
import pathlib
import re

import numpy as np

GENERIC_STEMS = ("motion", "motions", "data", "clip", "qpos")  # such files are named after their folder
CACHE_KEY = "heracles_motion_library"  # marker array in our own cache files

# Categories parsed from clip names: (category, regex on the lower-cased name). The leading alphabetic run
# of the name is tried first (LAFAN convention "walk1_subject1", "fallAndGetUp2_subject3"); then these
# patterns are searched anywhere in the name, in order; nothing matching gives "other".
CATEGORIES: tuple[str, ...] = (
    "walk",
    "run",
    "sprint",
    "jog",
    "dance",
    "fight",
    "fightAndSports",
    "jumps",
    "fallAndGetUp",
    "flip",
    "turn",
    "kick",
    "punch",
    "squat",
    "stand",
    "weightShift",
    "arms",
    "step",
    "carry",
    "climb",
    "other",
)
_CATEGORY_PATTERNS: tuple[tuple[str, str], ...] = (
    ("fallAndGetUp", r"fallandgetup|get_?up|lie_?down|lie_to_stand|stand_to_lie|prone|supine"),
    ("fightAndSports", r"fightandsports"),
    ("flip", r"flip|somersault|backflip"),
    ("sprint", r"sprint"),
    ("jog", r"jog"),
    ("run", r"(^|[^a-z])run"),
    ("dance", r"dance|waltz|charleston"),
    ("jumps", r"jump|hop"),
    ("kick", r"kick"),
    ("punch", r"punch|hook|jab"),
    ("carry", r"carry|lift|suitcase|box(?!ing)"),
    ("fight", r"fight|boxing|martial|wushu"),
    ("squat", r"squat"),
    ("turn", r"turn|rotate|spin"),
    ("climb", r"climb|stair"),
    ("weightShift", r"weight_?shift|sway"),
    ("arms", r"arm_|arms"),
    ("step", r"step"),
    ("walk", r"walk"),
    ("stand", r"stand|idle|pose"),
)


@dataclasses.dataclass(frozen=True)
class RawMotion:
    """One clip as read from a file (float64, source frame rate, not yet validated)."""

    name: str
    path: str
    fps: float
    root_pos: np.ndarray  # (T, 3)
    root_quat: np.ndarray  # (T, 4) wxyz
    joint_pos: np.ndarray  # (T, 29) spec order
    fmt: str  # "csv" | "npz" | "pkl" | "cache"
    category: str | None = None  # None: parsed from the name
    name_in_file: str | None = None  # entry name for files holding several clips
    notes: tuple[str, ...] = ()  # reader warnings (passed on by validation)

    @property
    def num_frames(self) -> int:
        return int(self.root_pos.shape[0])

    @property
    def duration(self) -> float:
        return (self.num_frames - 1) / self.fps


def category_from_name(name: str) -> str:
    """Motion category of a clip name (see `CATEGORIES`); "other" when nothing matches."""
    lead = re.match(r"[A-Za-z]+", name)
    if lead:
        low = lead.group(0).lower()
        for c in sorted(CATEGORIES, key=len, reverse=True):
            if low == c.lower():
                return c
    low = name.lower()
    for cat, pat in _CATEGORY_PATTERNS:
        if re.search(pat, low):
            return cat
    return "other"


def clip_name(path: pathlib.Path) -> str:
    """Clip name of a file: its stem, or its folder's name for generic stems like ``motion.npz``."""
    return path.parent.name if path.stem.lower() in GENERIC_STEMS and path.parent.name else path.stem


def _scalar(v) -> float | None:
    if v is None:
        return None
    a = np.asarray(v).ravel()
    return float(a[0]) if a.size else None
