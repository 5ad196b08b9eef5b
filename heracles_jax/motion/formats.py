"""Readers for G1 motion files; each returns `RawMotion`s in our layout (quaternions wxyz, 29 joints in spec
order, float64, source frame rate).

Formats (chosen by extension, and for ``.npz`` by content):
- LAFAN-style CSV (``.csv``): no header, 36 columns = root xyz, root quaternion **x y z w**, 29 joint angles
  in spec order; `CSV_DEFAULT_FPS` (30) unless a source fps is given.
- MuJoCo-qpos NPZ (``.npz``): either a qpos array (``qpos`` or a 36-column ``joint_pos``: root xyz,
  quaternion **w x y z**, joints) or 29-column ``joint_pos`` plus the root taken from the pelvis entry of
  ``body_pos_w`` / ``body_quat_w`` (wxyz) (the HDMI layout). Joint and body names and the fps come from the
  file (``joint_names``, ``body_names``, ``fps``) or from a sibling ``meta.json``; joints are reordered by
  name when names exist (without names, 29 joints are taken to be in spec order); extra (object) bodies
  are ignored. A clip stored as ``<name>/motion.npz`` is named after its folder.
- 23/29-DoF pickles (``.pkl``): dict with ``root_pos`` (or ``root_trans_offset``), ``root_rot`` (**xyzw**),
  ``dof`` or ``dof_pos`` and ``fps``; also a dict of such dicts (one clip per entry). 23-DoF data follows
  the G1 23-DoF order = the 29 order without the six wrist joints (legs 12, waist 3, each arm shoulder
  pitch/roll/yaw + elbow; verified on the real files by FK against their stored body positions); the
  wrist joints are held at 0. Some public pickles carry per-component-filtered root rotations (norms
  0.95-0.997): for pickles, norms off by up to `PKL_QUAT_NORM_TOL` are renormalized with a warning (the
  validation's 1e-2 rule applies to everything else). Plain and joblib-written pickles are read by a
  restricted unpickler (numpy arrays and builtins only; nothing else is imported).
- Our own library cache (``.npz`` with a ``heracles_motion_library`` key): every clip, at the cache's rate.
"""

from __future__ import annotations

import dataclasses
import importlib
import io
import json
import pathlib
import pickle
import re
import zipfile
from collections.abc import Iterable, Sequence

import numpy as np

from heracles_jax import robot
from heracles_jax import rotations as rot
from heracles_jax.motion.validate import QUAT_NORM_TOL, MotionFormatError

CSV_DEFAULT_FPS = 30.0
CSV_COLUMNS = 7 + robot.NUM_JOINTS
MOTION_SUFFIXES = (".csv", ".npz", ".pkl")
GENERIC_STEMS = ("motion", "motions", "data", "clip", "qpos")  # such files are named after their folder
CACHE_KEY = "heracles_motion_library"  # marker array in our own cache files
PKL_QUAT_NORM_TOL = 0.1  # pickles only: norms off by up to this are renormalized with a warning

# G1 23-DoF joint order: the 29-DoF order without wrist roll/pitch/yaw on both arms.
JOINT_NAMES_23DOF: tuple[str, ...] = tuple(j for j in robot.JOINT_NAMES if "wrist" not in j)
assert len(JOINT_NAMES_23DOF) == 23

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


def discover(sources: Iterable[str | pathlib.Path]) -> list[pathlib.Path]:
    """Motion files under the given files/folders (folders searched recursively, sorted; each file once)."""
    out: list[pathlib.Path] = []
    for s in sources:
        p = pathlib.Path(s)
        if p.is_dir():
            out.extend(sorted(f for f in p.rglob("*") if f.is_file() and f.suffix.lower() in MOTION_SUFFIXES))
        elif p.exists():
            out.append(p)
        else:
            raise MotionFormatError(p, "no such file or folder")
    seen: set[pathlib.Path] = set()
    uniq = []
    for f in out:
        r = f.resolve()
        if r not in seen:
            seen.add(r)
            uniq.append(f)
    return uniq


def read_motion(path: str | pathlib.Path, source_fps: float | None = None) -> list[RawMotion]:
    """Read any supported motion file. `source_fps` is the rate for files that carry none (CSV: default 30);
    a rate stored in the file (or its meta.json) takes precedence."""
    p = pathlib.Path(path)
    if not p.is_file():
        raise MotionFormatError(p, "no such file")
    suffix = p.suffix.lower()
    if suffix == ".csv":
        return [read_csv(p, CSV_DEFAULT_FPS if source_fps is None else source_fps)]
    if suffix == ".npz":
        if _is_cache(p):
            return read_cache(p)
        return [read_npz(p, source_fps)]
    if suffix == ".pkl":
        return read_pkl(p, source_fps)
    raise MotionFormatError(p, f"unsupported file type {p.suffix!r} (expected one of {MOTION_SUFFIXES})")


# ---------------------------------------------------------------------------------------------------------
# CSV


def read_csv(path: str | pathlib.Path, fps: float = CSV_DEFAULT_FPS) -> RawMotion:
    """LAFAN-style CSV: no header, 36 columns (root xyz, quat xyzw, 29 joints)."""
    p = pathlib.Path(path)
    try:
        text = p.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise MotionFormatError(p, f"cannot read as text ({e})") from None
    if not text.strip():
        raise MotionFormatError(p, "empty file (0 frames)")
    try:
        a = np.loadtxt(io.StringIO(text), delimiter=",", dtype=np.float64, ndmin=2)
    except ValueError:
        raise MotionFormatError(p, _csv_problem(text)) from None
    if a.shape[1] != CSV_COLUMNS:
        raise MotionFormatError(
            p, f"{a.shape[1]} columns, expected {CSV_COLUMNS} (root xyz, quaternion xyzw, 29 joints)"
        )
    return RawMotion(
        name=clip_name(p),
        path=str(p),
        fps=float(fps),
        root_pos=a[:, :3],
        root_quat=rot.xyzw_to_wxyz(a[:, 3:7]),
        joint_pos=a[:, 7:],
        fmt="csv",
    )


def _csv_problem(text: str) -> str:
    """Locate the first malformed line of a CSV that numpy refused (error path only)."""
    for i, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        cells = line.split(",")
        if len(cells) != CSV_COLUMNS:
            return (
                f"line {i} has {len(cells)} columns, expected {CSV_COLUMNS} "
                "(root xyz, quaternion xyzw, 29 joints)"
            )
        for j, c in enumerate(cells, start=1):
            try:
                float(c)
            except ValueError:
                return f"non-numeric cell {c.strip()!r} at line {i}, column {j}"
    return "malformed CSV"


# ---------------------------------------------------------------------------------------------------------
# NPZ (MuJoCo qpos layout)


def read_npz(path: str | pathlib.Path, fps: float | None = None) -> RawMotion:
    """MuJoCo-qpos NPZ (see the module docstring for the accepted keys)."""
    p = pathlib.Path(path)
    try:
        with np.load(p, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as e:
        raise MotionFormatError(p, f"not a readable .npz file ({e})") from None
    meta: dict = {}
    meta_path = p.parent / "meta.json"
    if meta_path.is_file():
        try:
            meta = json.loads(meta_path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise MotionFormatError(meta_path, f"invalid meta.json ({e})") from None
    names = _names(data, meta, "joint_names")
    body_names = _names(data, meta, "body_names")
    file_fps = _scalar(data.get("fps", data.get("framerate", data.get("frame_rate", meta.get("fps")))))
    rate = file_fps if file_fps is not None else fps
    if rate is None:
        raise MotionFormatError(
            p, "no frame rate: no 'fps' in the file or in a sibling meta.json; give the source fps"
        )
    qpos = data.get("qpos")
    jp = data.get("joint_pos")
    if (
        qpos is None
        and jp is not None
        and jp.ndim == 2
        and names is not None
        and jp.shape[1] == 7 + len(names)
    ):
        qpos = jp
    if qpos is None and jp is not None and jp.ndim == 2 and names is None and jp.shape[1] == CSV_COLUMNS:
        qpos = jp
    if qpos is not None:
        qpos = _float2d(p, "qpos", qpos)
        if qpos.shape[1] < 8:
            raise MotionFormatError(p, f"qpos has {qpos.shape[1]} columns; expected root (7) + joints")
        root_pos, root_quat, joints = qpos[:, :3], qpos[:, 3:7], qpos[:, 7:]
    else:
        if jp is None:
            raise MotionFormatError(p, f"no 'qpos' or 'joint_pos' array (keys: {sorted(data)})")
        joints = _float2d(p, "joint_pos", jp)
        if "body_pos_w" not in data or "body_quat_w" not in data:
            raise MotionFormatError(
                p,
                "joint_pos has no root columns and there is no body_pos_w/body_quat_w to take the root from",
            )
        if body_names is None:
            raise MotionFormatError(p, "body_pos_w without body names (in the file or meta.json)")
        if robot.ROOT_BODY not in body_names:
            raise MotionFormatError(p, f"no {robot.ROOT_BODY!r} in body_names; cannot find the root")
        b = body_names.index(robot.ROOT_BODY)
        bp, bq = np.asarray(data["body_pos_w"], np.float64), np.asarray(data["body_quat_w"], np.float64)
        if bp.ndim != 3 or bq.ndim != 3 or bp.shape[1] != len(body_names) or bq.shape[1] != len(body_names):
            raise MotionFormatError(
                p, f"body arrays {bp.shape}, {bq.shape} do not match {len(body_names)} body names"
            )
        root_pos, root_quat = bp[:, b], bq[:, b]
    if len(root_pos) != len(joints):
        raise MotionFormatError(p, f"root has {len(root_pos)} frames but joints have {len(joints)}")
    joints = _reorder(p, joints, names)
    return RawMotion(
        name=clip_name(p),
        path=str(p),
        fps=float(rate),
        root_pos=root_pos,
        root_quat=root_quat,
        joint_pos=joints,
        fmt="npz",
    )


def _names(data: dict, meta: dict, key: str) -> list[str] | None:
    v = data.get(key, meta.get(key))
    return None if v is None else [str(x) for x in np.asarray(v).ravel()]


def _scalar(v) -> float | None:
    if v is None:
        return None
    a = np.asarray(v).ravel()
    return float(a[0]) if a.size else None


def _float2d(p: pathlib.Path, key: str, a) -> np.ndarray:
    a = np.asarray(a)
    if a.ndim != 2:
        raise MotionFormatError(p, f"{key!r} has shape {a.shape}, expected (frames, columns)")
    if not np.issubdtype(a.dtype, np.number):
        raise MotionFormatError(p, f"{key!r} is not numeric (dtype {a.dtype})")
    return a.astype(np.float64)


def _reorder(p: pathlib.Path, joints: np.ndarray, names: Sequence[str] | None) -> np.ndarray:
    """Joints (T, J) in the file's order -> (T, 29) spec order, by name when names exist."""
    if names is None:
        if joints.shape[1] != robot.NUM_JOINTS:
            raise MotionFormatError(
                p, f"{joints.shape[1]} joints without joint names; expected {robot.NUM_JOINTS} in spec order"
            )
        return joints
    if len(names) != joints.shape[1]:
        raise MotionFormatError(p, f"{len(names)} joint names but {joints.shape[1]} joint columns")
    full = [n if n.endswith("_joint") else n + "_joint" for n in names]
    unknown = [n for n, f in zip(names, full) if f not in robot.JOINT_NAMES]
    missing = [j for j in robot.JOINT_NAMES if j not in full]
    dup = sorted({n for n in full if full.count(n) > 1})
    if unknown or missing or dup:
        parts = []
        if unknown:
            parts.append(f"unknown joint names {unknown}")
        if missing:
            parts.append(f"missing joints {missing}")
        if dup:
            parts.append(f"duplicate joints {dup}")
        raise MotionFormatError(p, "; ".join(parts))
    return joints[:, [full.index(j) for j in robot.JOINT_NAMES]]


# ---------------------------------------------------------------------------------------------------------
# Pickles (plain or joblib), 23 or 29 DoF


class _JoblibArray:
    """Stand-in for joblib's NumpyArrayWrapper: its state says how to read the raw array that follows."""


class _SafeUnpickler(pickle._Unpickler):  # the pure-Python unpickler: its dispatch table can be extended
    """Unpickler restricted to numpy arrays/dtypes and builtins; understands joblib's array records."""

    _ALLOWED = {
        ("numpy", "ndarray"),
        ("numpy", "dtype"),
        ("numpy.core.multiarray", "_reconstruct"),
        ("numpy._core.multiarray", "_reconstruct"),
        ("numpy.core.multiarray", "scalar"),
        ("numpy._core.multiarray", "scalar"),
        ("numpy.core.numeric", "_frombuffer"),
        ("numpy._core.numeric", "_frombuffer"),
        ("builtins", "list"),
        ("builtins", "dict"),
        ("builtins", "tuple"),
        ("builtins", "set"),
        ("builtins", "frozenset"),
        ("collections", "OrderedDict"),
        ("_codecs", "encode"),
    }

    def find_class(self, module: str, name: str):
        if (module, name) == ("joblib.numpy_pickle", "NumpyArrayWrapper"):
            return _JoblibArray
        if (module, name) in self._ALLOWED:
            if module.startswith("numpy"):
                for mod in (
                    module.replace("numpy.core", "numpy._core"),
                    module.replace("numpy._core", "numpy.core"),
                ):
                    try:
                        return getattr(importlib.import_module(mod), name)
                    except (ImportError, AttributeError):
                        continue
            return super().find_class(module, name)
        raise pickle.UnpicklingError(f"refusing to load {module}.{name} (only numpy arrays and builtins)")

    def _load_build(self):
        pickle._Unpickler.load_build(self)
        obj = self.stack[-1]
        if isinstance(obj, _JoblibArray):
            self.stack[-1] = self._read_joblib_array(obj.__dict__)

    def _read_joblib_array(self, st: dict) -> np.ndarray:
        dtype = np.dtype(st["dtype"])
        shape = tuple(int(s) for s in st["shape"])
        if dtype.hasobject:
            raise pickle.UnpicklingError("object arrays are not supported")
        if st.get("numpy_array_alignment_bytes") is not None:
            pad = self.read(1)[0]
            self.read(pad)
        count = int(np.prod(shape)) if shape else 1
        raw = self.read(count * dtype.itemsize)
        if len(raw) != count * dtype.itemsize:
            raise pickle.UnpicklingError("truncated array data")
        a = np.frombuffer(raw, dtype=dtype, count=count)
        a = a.reshape(shape[::-1]).T if st.get("order") == "F" else a.reshape(shape)
        return a.copy()

    dispatch = dict(pickle._Unpickler.dispatch)
    dispatch[pickle.BUILD[0]] = _load_build


def load_pickle(path: str | pathlib.Path):
    """Load a (joblib or plain) pickle holding numpy arrays and builtins only."""
    with open(path, "rb") as fh:
        return _SafeUnpickler(fh).load()


def read_pkl(path: str | pathlib.Path, fps: float | None = None) -> list[RawMotion]:
    """23- or 29-DoF pickle dict (or dict of dicts); see the module docstring."""
    p = pathlib.Path(path)
    try:
        obj = load_pickle(p)
    except (
        pickle.UnpicklingError,
        EOFError,
        ValueError,
        TypeError,
        AttributeError,
        ImportError,
        IndexError,
    ) as e:
        raise MotionFormatError(p, f"not a readable motion pickle ({e})") from None
    if not isinstance(obj, dict):
        raise MotionFormatError(p, f"pickle holds a {type(obj).__name__}, expected a dict")
    if _is_motion_dict(obj):
        entries = [(None, obj)]
    else:
        entries = [(str(k), v) for k, v in obj.items() if isinstance(v, dict) and _is_motion_dict(v)]
        if not entries:
            raise MotionFormatError(
                p,
                f"no motion found: expected keys root_pos/root_trans_offset, root_rot, dof/dof_pos, fps "
                f"(got {sorted(map(str, obj))[:10]})",
            )
    single = len(entries) == 1
    base = clip_name(p)
    out = []
    for key, d in entries:
        where = p if key is None else f"{p} [{key}]"
        name = base if single else f"{base}/{pathlib.PurePosixPath(key).name}"
        out.append(_pkl_motion(p, where, name, None if single else key, d, fps))
    return out


def _is_motion_dict(d: dict) -> bool:
    return (
        ("root_pos" in d or "root_trans_offset" in d) and "root_rot" in d and ("dof" in d or "dof_pos" in d)
    )


def _pkl_motion(p, where, name, key, d: dict, fps: float | None) -> RawMotion:
    root_pos = np.asarray(d["root_pos"] if "root_pos" in d else d["root_trans_offset"], np.float64)
    root_rot = np.asarray(d["root_rot"], np.float64)
    dof = np.asarray(d["dof"] if "dof" in d else d["dof_pos"], np.float64)
    if root_pos.ndim != 2 or root_pos.shape[1] != 3:
        raise MotionFormatError(where, f"root_pos has shape {root_pos.shape}, expected (frames, 3)")
    if root_rot.ndim != 2 or root_rot.shape[1] != 4:
        raise MotionFormatError(where, f"root_rot has shape {root_rot.shape}, expected (frames, 4) xyzw")
    if dof.ndim != 2:
        raise MotionFormatError(where, f"dof has shape {dof.shape}, expected (frames, 23 or 29)")
    if not (len(root_pos) == len(root_rot) == len(dof)):
        raise MotionFormatError(
            where, f"frame counts differ: root_pos {len(root_pos)}, root_rot {len(root_rot)}, dof {len(dof)}"
        )
    if dof.shape[1] == 23:
        joints = np.zeros((len(dof), robot.NUM_JOINTS))
        joints[:, [robot.JOINT_NAMES.index(j) for j in JOINT_NAMES_23DOF]] = dof
    elif dof.shape[1] == robot.NUM_JOINTS:
        joints = dof
    else:
        raise MotionFormatError(where, f"{dof.shape[1]} DoF; expected 23 (G1 23-DoF order) or 29")
    rate = _scalar(d.get("fps"))
    rate = rate if rate is not None else fps
    if rate is None:
        raise MotionFormatError(where, "no frame rate: no 'fps' entry; give the source fps")
    notes = ()
    norm = np.linalg.norm(root_rot, axis=1)
    off = np.abs(norm - 1)
    if (
        len(norm)
        and np.all(np.isfinite(norm))
        and off.max() > QUAT_NORM_TOL
        and off.max() <= PKL_QUAT_NORM_TOL
    ):
        # Filtered rotation tracks (seen in public 23-DoF pickles: norms 0.95-0.997, varying smoothly; their
        # stored body positions match FK with the rotation scaled by |q|^2): keep the direction.
        root_rot = root_rot / norm[:, None]
        notes = (
            f"{where}: root quaternion norms {norm.min():.3f}-{norm.max():.3f} (filtered rotation "
            f"track); renormalized",
        )
    return RawMotion(
        name=name,
        path=str(p),
        fps=float(rate),
        root_pos=root_pos,
        root_quat=rot.xyzw_to_wxyz(root_rot),
        joint_pos=joints,
        fmt="pkl",
        name_in_file=key,
        notes=notes,
    )


# ---------------------------------------------------------------------------------------------------------
# Our own cache


def _is_cache(p: pathlib.Path) -> bool:
    try:
        with zipfile.ZipFile(p) as zf:
            return f"{CACHE_KEY}.npy" in zf.namelist()
    except (OSError, zipfile.BadZipFile):
        return False


def read_cache(path: str | pathlib.Path) -> list[RawMotion]:
    """Clips of a library cache file as raw motions (at the cache's rate, categories kept)."""
    from heracles_jax.motion.library import read_cache_qpos  # local: library imports this module

    p = pathlib.Path(path)
    qpos, meta = read_cache_qpos(p)
    out = []
    starts = np.concatenate([[0], np.cumsum(meta["clip_length"])])
    for c, name in enumerate(meta["clip_names"]):
        q = qpos[starts[c] : starts[c + 1]].astype(np.float64)
        out.append(
            RawMotion(
                name=name,
                path=str(p),
                fps=float(meta["fps"]),
                root_pos=q[:, :3],
                root_quat=q[:, 3:7],
                joint_pos=q[:, 7:],
                fmt="cache",
                category=meta["category_names"][meta["clip_category"][c]],
                name_in_file=name,
            )
        )
    return out
