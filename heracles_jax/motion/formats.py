"""Readers for G1 motion files; each returns `RawMotion`s (`raw`) in our layout (quaternions wxyz, 29 joints
in spec order, float64, source frame rate). `discover` lists the motion files under files/folders;
`read_motion` reads any of them, dispatching on the extension (and for ``.npz`` on the content).

Formats:
- LAFAN-style CSV (``.csv``): no header, 36 columns = root xyz, root quaternion **x y z w**, 29 joint angles
  in spec order; `CSV_DEFAULT_FPS` (30) unless a source fps is given.
- MuJoCo-qpos NPZ (``.npz``): either a qpos array (``qpos`` or a 36-column ``joint_pos``: root xyz,
  quaternion **w x y z**, joints) or 29-column ``joint_pos`` plus the root taken from the pelvis entry of
  ``body_pos_w`` / ``body_quat_w`` (wxyz) (the HDMI layout). Joint and body names and the fps come from the
  file (``joint_names``, ``body_names``, ``fps``) or from a sibling ``meta.json``; joints are reordered by
  name when names exist (without names, 29 joints are taken to be in spec order); extra (object) bodies
  are ignored. A clip stored as ``<name>/motion.npz`` is named after its folder.
- 23/29-DoF pickles (``.pkl``): read by `pickles.read_pkl` (see that module).
- Our own library cache (``.npz`` with a ``heracles_motion_library`` key): every clip, at the cache's rate.
"""

from __future__ import annotations

import io
import json
import pathlib
import zipfile
from collections.abc import Iterable, Sequence

import numpy as np

from heracles_jax import robot
from heracles_jax import rotations as rot
from heracles_jax.motion.library import read_cache_qpos
from heracles_jax.motion.pickles import read_pkl
from heracles_jax.motion.raw import CACHE_KEY, RawMotion, _scalar, clip_name
from heracles_jax.motion.raw import CATEGORIES as CATEGORIES  # re-exported (package API; defined here before)
from heracles_jax.motion.raw import category_from_name as category_from_name  # re-exported, likewise
from heracles_jax.motion.validate import MotionFormatError

CSV_DEFAULT_FPS = 30.0
CSV_COLUMNS = 7 + robot.NUM_JOINTS
MOTION_SUFFIXES = (".csv", ".npz", ".pkl")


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
# Our own cache


def _is_cache(p: pathlib.Path) -> bool:
    try:
        with zipfile.ZipFile(p) as zf:
            return f"{CACHE_KEY}.npy" in zf.namelist()
    except (OSError, zipfile.BadZipFile):
        return False


def read_cache(path: str | pathlib.Path) -> list[RawMotion]:
    """Clips of a library cache file as raw motions (at the cache's rate, categories kept)."""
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
