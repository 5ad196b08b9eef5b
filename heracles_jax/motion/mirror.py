"""Left-right mirroring of G1 motions (the sagittal plane y = 0 of the clip's world frame): a data augmentation
that doubles scarce motions, e.g. the four fall-and-get-up clips of the training corpus (issue #13).

A mirrored pose swaps every left joint with its right counterpart and negates the roll and yaw angles (the
waist's roll and yaw too): a rotation about x or z changes sign under the reflection y -> -y, one about y
(pitch, knees, elbows) does not. The root moves to (x, -y, z) and its orientation R to M R M with
M = diag(1, -1, 1), which for a quaternion (w, x, y, z) is (w, -x, y, -z). `tests/test_motion_mirror.py` checks
this against MuJoCo's forward kinematics of `models/g1`: every body of the mirrored pose sits at the reflection
of its counterpart's position, with the reflected orientation.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from heracles_jax import robot
from heracles_jax.motion.raw import RawMotion

REFLECT = np.array([1.0, -1.0, 1.0])


def counterpart(name: str) -> str:
    """The name of the other side ('left_knee_joint' <-> 'right_knee_joint'); unsided names map to themselves."""
    for a, b in (("left_", "right_"), ("right_", "left_")):
        if name.startswith(a):
            return b + name[len(a):]
    return name


def joint_map(names=robot.JOINT_NAMES) -> tuple[np.ndarray, np.ndarray]:
    """-> (perm, sign) with mirrored q = sign * q[perm]: perm[i] is the counterpart of joint i, sign -1 for roll
    and yaw joints (rotations about x or z), +1 for pitch joints, knees and elbows (about y)."""
    index = {n: i for i, n in enumerate(names)}
    perm, sign = [], []
    for n in names:
        other = counterpart(n)
        if other not in index:
            raise ValueError(f"joint {n!r} has no counterpart {other!r} among the joints")
        perm.append(index[other])
        if any(k in n for k in ("_roll", "_yaw")):
            sign.append(-1.0)
        elif any(k in n for k in ("_pitch", "_knee", "_elbow")):
            sign.append(1.0)
        else:
            raise ValueError(f"joint {n!r}: no roll / yaw / pitch / knee / elbow in its name, so no mirror sign")
    return np.array(perm), np.array(sign)


def mirror_quat(q: np.ndarray) -> np.ndarray:
    """M R M for R = quat (wxyz, ..., 4), M = diag(1, -1, 1): (w, -x, y, -z)."""
    return np.asarray(q) * np.array([1.0, -1.0, 1.0, -1.0])


def mirror_qpos(qpos: np.ndarray) -> np.ndarray:
    """A (..., 36) MuJoCo qpos of the G1 (root xyz, root quat wxyz, 29 joints in spec order), mirrored."""
    qpos = np.asarray(qpos, np.float64)
    perm, sign = joint_map()
    return np.concatenate([qpos[..., :3] * REFLECT, mirror_quat(qpos[..., 3:7]), sign * qpos[..., 7:][..., perm]],
                          axis=-1)


def mirror_motion(raw: RawMotion, suffix: str = "_mirror") -> RawMotion:
    """The clip mirrored, named `raw.name + suffix` (same fps, frames, category and source path)."""
    perm, sign = joint_map()
    return dataclasses.replace(raw, name=raw.name + suffix, root_pos=np.asarray(raw.root_pos) * REFLECT,
                               root_quat=mirror_quat(raw.root_quat),
                               joint_pos=sign * np.asarray(raw.joint_pos)[:, perm],
                               notes=raw.notes + ("mirrored left-right",))
