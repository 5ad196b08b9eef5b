"""Validation of raw motions: one exception class, clear messages that start with the file path.

Hard errors (raise `MotionFormatError`): wrong column count, non-numeric cells (raised by the readers),
NaN/inf, fewer than 2 frames, a root quaternion whose norm is off by more than `QUAT_NORM_TOL`, unknown or
missing joint names, a missing frame rate (readers). Soft problems (fixed, reported as warnings): quaternion
norms off by less than the tolerance are normalized silently; joint angles beyond the model's limits are
counted and clipped.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from heracles_jax import robot
from heracles_jax.motion.raw import RawMotion

QUAT_NORM_TOL = 1e-2  # |‖q‖ − 1| above this is an error; below it q is normalized silently
LIMIT_TOL = 1e-6  # joint values within this of a limit are not counted as violations
MIN_FRAMES = 2


class MotionFormatError(ValueError):
    """A motion file that cannot be used; the message is ``"<path>: <problem>"``."""

    def __init__(self, path: object, problem: str):
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")

    def __reduce__(self):  # keep picklable (multiprocessing, pytest-xdist)
        return (type(self), (self.path, self.problem))


def column_names() -> tuple[str, ...]:
    """Names of the 36 columns of a motion frame in our qpos layout (root xyz, quat wxyz, joints)."""
    return ("root_x", "root_y", "root_z", "quat_w", "quat_x", "quat_y", "quat_z") + robot.JOINT_NAMES


@dataclasses.dataclass(frozen=True)
class JointLimits:
    """Per-joint lower/upper bounds (29,) in spec order."""

    lower: np.ndarray
    upper: np.ndarray

    @classmethod
    def from_model(cls, mj_model=None) -> JointLimits:
        m = robot.load_mj_model() if mj_model is None else mj_model
        spec = robot.robot_spec(m)
        return cls(np.asarray(spec.joint_lower, np.float64), np.asarray(spec.joint_upper, np.float64))


def validate_motion(raw: RawMotion, limits: JointLimits | None) -> tuple[RawMotion, list[str]]:
    """Check a raw motion; return a cleaned copy (unit quaternions, joints clipped) and warnings.

    Raises `MotionFormatError` naming ``raw.path`` (and the clip when a file holds several) on hard errors.
    """
    where = raw.path if raw.name_in_file is None else f"{raw.path} [{raw.name_in_file}]"
    t = raw.root_pos.shape[0]
    if raw.root_pos.shape != (t, 3) or raw.root_quat.shape != (t, 4):
        raise MotionFormatError(where, f"root arrays have shapes {raw.root_pos.shape}, {raw.root_quat.shape}")
    if raw.joint_pos.shape != (t, robot.NUM_JOINTS):
        raise MotionFormatError(
            where, f"joint array has shape {raw.joint_pos.shape}, expected ({t}, {robot.NUM_JOINTS})"
        )
    if t == 0:
        raise MotionFormatError(where, "empty motion (0 frames)")
    if t < MIN_FRAMES:
        raise MotionFormatError(where, f"only {t} frame; at least {MIN_FRAMES} are needed")
    if not (np.isfinite(raw.fps) and raw.fps > 0):
        raise MotionFormatError(where, f"invalid frame rate {raw.fps!r}")
    qpos = np.concatenate([raw.root_pos, raw.root_quat, raw.joint_pos], axis=1)
    bad = ~np.isfinite(qpos)
    if bad.any():
        f, c = np.argwhere(bad)[0]
        kinds = sorted({"nan" if np.isnan(v) else "inf" for v in qpos[bad]})
        raise MotionFormatError(
            where,
            f"{int(bad.sum())} non-finite values ({'/'.join(kinds)}); first at frame {f}, "
            f"column {column_names()[c]!r}",
        )
    norm = np.linalg.norm(raw.root_quat, axis=1)
    off = np.abs(norm - 1.0)
    if (off > QUAT_NORM_TOL).any():
        f = int(np.argmax(off > QUAT_NORM_TOL))
        raise MotionFormatError(
            where,
            f"root quaternion norm {norm[f]:.4g} at frame {f} is off by more than {QUAT_NORM_TOL} "
            f"({int((off > QUAT_NORM_TOL).sum())} frames); wrong column order or not a quaternion?",
        )
    warnings: list[str] = list(raw.notes)
    quat = raw.root_quat / norm[:, None]
    joints = raw.joint_pos
    if limits is not None:
        below = joints < limits.lower - LIMIT_TOL
        above = joints > limits.upper + LIMIT_TOL
        n_bad = int(below.sum() + above.sum())
        if n_bad:
            excess = np.maximum(limits.lower - joints, joints - limits.upper)
            f, j = np.unravel_index(np.argmax(excess), excess.shape)
            per_joint = (below | above).sum(axis=0)
            worst = ", ".join(
                f"{robot.JOINT_NAMES[i].removesuffix('_joint')}: {per_joint[i]}"
                for i in np.argsort(-per_joint)[:3]
                if per_joint[i]
            )
            warnings.append(
                f"{where}: {n_bad} joint values beyond the model's limits ({worst}); largest excess "
                f"{excess[f, j]:.3f} rad at frame {f}, {robot.JOINT_NAMES[j]}; clipped to the limits"
            )
            joints = np.clip(joints, limits.lower, limits.upper)
    return dataclasses.replace(raw, root_quat=quat, joint_pos=joints), warnings
