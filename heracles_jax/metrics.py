"""Evaluation metrics (spec §9), shared by the MJX env's logging and the CPU evaluator.

Per frame: `frame_errors` gives the joint position error (L2 norm of the 29-D error, rad), the root height
error (|z − z_ref|, m), the root orientation error excluding yaw (rad) and the root linear velocity error
in the body frame (m/s); a frame is "completed" when the height error < 0.3 m and the orientation error
< 1.2 rad. Per clip: `summarize` over the reference frames of the clip; frames after an early stop count
as not completed and do not enter the error means.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from heracles_jax import rotations as rot

HEIGHT_LIMIT = 0.3
ORIENTATION_LIMIT = 1.2
ERROR_KEYS = ("joint_err", "height_err", "ori_err", "linvel_err")


def frame_errors(robot_root_pos, robot_root_quat, robot_linvel_b, robot_joint_pos,
                 ref_root_pos, ref_root_quat, ref_linvel_b, ref_joint_pos) -> dict:
    """Per-frame errors (any leading batch shape; jnp or numpy in → jnp out)."""
    joint = jnp.linalg.norm(jnp.asarray(robot_joint_pos) - ref_joint_pos, axis=-1)
    height = jnp.abs(jnp.asarray(robot_root_pos)[..., 2] - jnp.asarray(ref_root_pos)[..., 2])
    ori = rot.tilt_angle_error(jnp.asarray(robot_root_quat), jnp.asarray(ref_root_quat))
    lin = jnp.linalg.norm(jnp.asarray(robot_linvel_b) - ref_linvel_b, axis=-1)
    completed = (height < HEIGHT_LIMIT) & (ori < ORIENTATION_LIMIT)
    return dict(joint_err=joint, height_err=height, ori_err=ori, linvel_err=lin, completed=completed)


def summarize(errors: dict, num_ref_frames: int) -> dict:
    """Clip summary from per-frame errors of the frames actually simulated (≤ num_ref_frames).

    CR = completed simulated frames / reference frames (an early stop fails the rest).
    """
    done = np.asarray(errors["completed"], bool)
    if num_ref_frames <= 0:
        raise ValueError("a clip needs at least one reference frame")
    if done.shape[0] > num_ref_frames:
        raise ValueError(f"{done.shape[0]} simulated frames for a {num_ref_frames}-frame reference")
    out = {"cr": float(done.sum()) / num_ref_frames, "frames": int(num_ref_frames)}
    for k in ERROR_KEYS:
        v = np.asarray(errors[k], np.float64)
        out[k] = float(v.mean()) if v.size else float("nan")
    return out


def aggregate(clips: list[dict]) -> dict:
    """Frame-weighted aggregate over clips (CR and errors weighted by reference frames)."""
    if not clips:
        raise ValueError("no clips to aggregate")
    w = np.array([c["frames"] for c in clips], np.float64)
    out = {"cr": float(np.sum(w * [c["cr"] for c in clips]) / w.sum()), "frames": int(w.sum()), "clips": len(clips)}
    for k in ERROR_KEYS:
        v = np.array([c[k] for c in clips], np.float64)
        ok = np.isfinite(v)
        out[k] = float(np.sum(w[ok] * v[ok]) / w[ok].sum()) if ok.any() else float("nan")
    return out
