"""Reader for 23/29-DoF motion pickles (``.pkl``), plain or joblib-written; `read_pkl` returns `RawMotion`s.

A pickle holds a dict with ``root_pos`` (or ``root_trans_offset``), ``root_rot`` (**xyzw**), ``dof`` or
``dof_pos`` and ``fps``; or a dict of such dicts (one clip per entry). 23-DoF data follows the G1 23-DoF
order = the 29 order without the six wrist joints (legs 12, waist 3, each arm shoulder pitch/roll/yaw +
elbow; verified on the real files by FK against their stored body positions); the wrist joints are held at
0. Some public pickles carry per-component-filtered root rotations (norms 0.95-0.997): for pickles, norms
off by up to `PKL_QUAT_NORM_TOL` are renormalized with a warning (the validation's 1e-2 rule applies to
everything else). Plain and joblib-written pickles are read by a restricted unpickler (`load_pickle`: numpy
arrays and builtins only; nothing else is imported).
"""

from __future__ import annotations

import importlib
import pathlib
import pickle

import numpy as np

from heracles_jax import robot
from heracles_jax import rotations as rot
from heracles_jax.motion.raw import RawMotion, _scalar, clip_name
from heracles_jax.motion.validate import QUAT_NORM_TOL, MotionFormatError

PKL_QUAT_NORM_TOL = 0.1  # pickles only: norms off by up to this are renormalized with a warning

# G1 23-DoF joint order: the 29-DoF order without wrist roll/pitch/yaw on both arms.
JOINT_NAMES_23DOF: tuple[str, ...] = tuple(j for j in robot.JOINT_NAMES if "wrist" not in j)
assert len(JOINT_NAMES_23DOF) == 23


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
