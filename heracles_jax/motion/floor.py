"""Sunk frames lifted to the floor. Retargeted ground motions (lying, kneeling, getting up) put knees, elbows
and the pelvis below z = 0 (in the LAFAN1 G1 get-ups of `../shared/motions`: 52 of 65 sink more than 2 cm,
down to 16 cm; `eval.getup_test`), poses the simulated robot cannot take, so its tracker is asked for a root
height and tilt it cannot reach. `lift` raises the root of each frame by what its lowest floor-colliding
geom sinks below the floor, smoothed in time so that the lift adds no jerk: the per-frame need is max-filtered
over ±`smooth` frames and then box-averaged over the same window, which is never below the need (every frame
in the box has a max window that covers the centre frame) and changes by at most max(need)/(2·smooth+1) per
frame. Joints and the root's orientation and horizontal position are untouched.
"""

from __future__ import annotations

import mujoco
import numpy as np


def lowest_point(mj_model: mujoco.MjModel, qpos: np.ndarray, data: mujoco.MjData | None = None) -> float:
    """The lowest point (m) of the robot's floor-colliding geoms (spheres and capsules, the ones `models/g1`
    has) at pose `qpos`; negative where the pose sinks into the floor."""
    d = mujoco.MjData(mj_model) if data is None else data
    d.qpos[:] = qpos
    mujoco.mj_kinematics(mj_model, d)
    low = np.inf
    for g in range(mj_model.ngeom):
        if mj_model.geom_bodyid[g] == 0 or not (mj_model.geom_contype[g] or mj_model.geom_conaffinity[g]):
            continue
        z, r = d.geom_xpos[g, 2], mj_model.geom_size[g, 0]
        if mj_model.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE:  # the lower end of its segment
            z -= abs(d.geom_xmat[g].reshape(3, 3)[2, 2] * mj_model.geom_size[g, 1])
        elif mj_model.geom_type[g] != mujoco.mjtGeom.mjGEOM_SPHERE:
            raise ValueError(f"lowest_point: geom {g} is a {mujoco.mjtGeom(mj_model.geom_type[g]).name}; only "
                             "spheres and capsules are handled")
        low = min(low, z - r)
    return float(low)


def lowest_points(mj_model: mujoco.MjModel, qpos: np.ndarray) -> np.ndarray:
    """`lowest_point` of every frame of a (T, nq) clip."""
    d = mujoco.MjData(mj_model)
    return np.array([lowest_point(mj_model, q, d) for q in np.asarray(qpos, np.float64)])


def smoothed_need(need: np.ndarray, smooth: int) -> np.ndarray:
    """Max filter then box average over ±smooth frames (module docstring): >= need everywhere."""
    need = np.asarray(need, np.float64)
    if smooth <= 0 or len(need) == 0:
        return need.copy()
    pad = np.pad(need, smooth, mode="edge")
    w = 2 * smooth + 1
    mx = np.lib.stride_tricks.sliding_window_view(pad, w).max(axis=1)
    return np.lib.stride_tricks.sliding_window_view(np.pad(mx, smooth, mode="edge"), w).mean(axis=1)


def lift(qpos: np.ndarray, mj_model: mujoco.MjModel, smooth: int = 5) -> tuple[np.ndarray, np.ndarray]:
    """(lifted qpos, root-height offset per frame): every frame raised so that no floor-colliding geom sinks
    below z = 0; frames farther than 2·smooth frames from one that sinks keep their height exactly."""
    qpos = np.asarray(qpos, np.float64)
    need = np.maximum(0.0, -lowest_points(mj_model, qpos))
    offset = smoothed_need(need, smooth)
    out = qpos.copy()
    out[:, 2] += offset
    return out, offset
