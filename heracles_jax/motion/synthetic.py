"""Synthetic default corpus, generated in code (deterministic, no downloads): the embedded default motion set
for training and evaluation when no motion path is given.

Clips (50 Hz): standing, lateral/sagittal weight shifts, squats, arm motions, stepping in place, and a
lie-down/get-up sequence (stand -> crouch -> sit -> lie on the back -> sit up -> crouch -> stand). Each clip
is a joint trajectory plus a root orientation; key poses are joined by smoothstep easing (zero velocity
at each key), periodic parts are sinusoids. The root is then placed on the ground by forward kinematics:
the root height makes the lowest point of the robot's collision geoms touch z = 0 in every frame, and the
root moves horizontally so that this lowest (support) point does not slide from one frame to the next.
"""

from __future__ import annotations

import mujoco
import numpy as np

from heracles_jax import robot
from heracles_jax import rotations as rot
from heracles_jax.motion.library import Clip, LibraryMeta, MotionLibrary, library_from_clips

FPS = 50.0

# ---------------------------------------------------------------------------------------------------------
# poses


def _pose(**kw: float | tuple[float, float]) -> np.ndarray:
    """Joint vector (29,): the default pose with overrides. A key without side ("hip_pitch") sets both sides
    (a float, or a (left, right) pair); a full name without "_joint" ("waist_pitch") sets that joint."""
    q = robot.joint_arrays()["default_joint_pos"].copy()
    for k, v in kw.items():
        if f"{k}_joint" in robot.JOINT_NAMES:
            q[robot.JOINT_NAMES.index(f"{k}_joint")] = float(v)  # type: ignore[arg-type]
            continue
        left, right = v if isinstance(v, tuple) else (v, v)
        for side, val in (("left", left), ("right", right)):
            q[robot.JOINT_NAMES.index(f"{side}_{k}_joint")] = val
    return q


def _keyframes(keys: list[tuple[float, np.ndarray, float]], fps: float) -> tuple[np.ndarray, np.ndarray]:
    """Smoothstep-eased interpolation of (time, joints, root pitch) keys -> joints (T, 29), pitch (T,)."""
    times = np.array([k[0] for k in keys])
    t = np.arange(int(round(times[-1] * fps)) + 1) / fps
    i = np.clip(np.searchsorted(times, t, side="right") - 1, 0, len(keys) - 2)
    a = np.clip((t - times[i]) / (times[i + 1] - times[i]), 0.0, 1.0)
    a = a * a * (3 - 2 * a)
    joints = np.stack([k[1] for k in keys])
    pitch = np.array([k[2] for k in keys])
    return joints[i] * (1 - a)[:, None] + joints[i + 1] * a[:, None], pitch[i] * (1 - a) + pitch[i + 1] * a


def _ramp(t: np.ndarray, t_in: float = 1.0) -> np.ndarray:
    """Smooth 0 -> 1 over [0, t_in] and 1 -> 0 over the last t_in seconds."""
    up = np.clip(t / t_in, 0, 1)
    down = np.clip((t[-1] - t) / t_in, 0, 1)
    s = np.minimum(up, down)
    return s * s * (3 - 2 * s)


def _idx(name: str) -> int:
    return robot.JOINT_NAMES.index(f"{name}_joint")


def _stand(fps: float) -> tuple[np.ndarray, np.ndarray]:
    t = np.arange(int(4 * fps)) / fps
    return np.repeat(_pose()[None], len(t), axis=0), np.zeros(len(t))


def _weight_shift(fps: float) -> tuple[np.ndarray, np.ndarray]:
    t = np.arange(int(10 * fps)) / fps
    env = _ramp(t)
    lat = 0.08 * np.sin(2 * np.pi * 0.25 * t) * env  # hips and ankles roll together: pelvis moves sideways
    sag = 0.06 * np.sin(2 * np.pi * 0.2 * t + 1.0) * env  # ankles pitch: the body sways forward/back
    q = np.repeat(_pose()[None], len(t), axis=0)
    for side in ("left", "right"):
        q[:, _idx(f"{side}_hip_roll")] += lat
        q[:, _idx(f"{side}_ankle_roll")] -= lat
        q[:, _idx(f"{side}_ankle_pitch")] += sag
        q[:, _idx(f"{side}_hip_pitch")] -= sag
    return q, np.zeros(len(t))


def _squat(fps: float) -> tuple[np.ndarray, np.ndarray]:
    t = np.arange(int(10 * fps)) / fps
    depth = 0.5 * (1 - np.cos(2 * np.pi * t / 3.0))
    depth *= _ramp(t, 0.5)
    q = np.repeat(_pose()[None], len(t), axis=0)
    for side in ("left", "right"):
        q[:, _idx(f"{side}_hip_pitch")] += -0.9 * depth
        q[:, _idx(f"{side}_knee")] += 1.3 * depth
        q[:, _idx(f"{side}_ankle_pitch")] += -0.4 * depth  # hip + knee + ankle unchanged: feet stay flat
        q[:, _idx(f"{side}_shoulder_pitch")] += -0.9 * depth  # arms forward for balance
    q[:, _idx("waist_pitch")] += 0.3 * depth
    return q, np.zeros(len(t))


def _arms(fps: float) -> tuple[np.ndarray, np.ndarray]:
    t = np.arange(int(10 * fps)) / fps
    env = _ramp(t)
    q = np.repeat(_pose()[None], len(t), axis=0)
    w = 2 * np.pi * 0.3
    q[:, _idx("left_shoulder_pitch")] += -1.2 * (0.5 - 0.5 * np.cos(w * t)) * env
    q[:, _idx("right_shoulder_pitch")] += -1.2 * (0.5 - 0.5 * np.cos(w * t + np.pi)) * env
    q[:, _idx("left_shoulder_roll")] += 0.8 * (0.5 - 0.5 * np.cos(0.5 * w * t)) * env
    q[:, _idx("right_shoulder_roll")] += -0.8 * (0.5 - 0.5 * np.cos(0.5 * w * t + 1.0)) * env
    q[:, _idx("left_elbow")] += 0.5 * np.sin(2 * w * t) * env
    q[:, _idx("right_elbow")] += 0.5 * np.sin(2 * w * t + 2.0) * env
    q[:, _idx("left_shoulder_yaw")] += 0.4 * np.sin(w * t) * env
    q[:, _idx("right_shoulder_yaw")] += -0.4 * np.sin(w * t) * env
    q[:, _idx("waist_yaw")] += 0.3 * np.sin(0.5 * w * t) * env
    return q, np.zeros(len(t))


def _step_in_place(fps: float) -> tuple[np.ndarray, np.ndarray]:
    t = np.arange(int(10 * fps)) / fps
    env = _ramp(t)
    ph = 2 * np.pi * t / 1.2  # one left + one right step per 1.2 s
    lift = {"left": np.maximum(0, np.sin(ph)) ** 2 * env, "right": np.maximum(0, -np.sin(ph)) ** 2 * env}
    shift = 0.06 * np.sin(ph) * env  # lean onto the stance leg (right while the left foot is up)
    q = np.repeat(_pose()[None], len(t), axis=0)
    for side in ("left", "right"):
        q[:, _idx(f"{side}_hip_pitch")] += -0.5 * lift[side]
        q[:, _idx(f"{side}_knee")] += 0.9 * lift[side]
        q[:, _idx(f"{side}_ankle_pitch")] += -0.4 * lift[side]
        q[:, _idx(f"{side}_hip_roll")] += -shift
        q[:, _idx(f"{side}_ankle_roll")] += shift
    q[:, _idx("left_shoulder_pitch")] += 0.3 * np.sin(ph) * env  # arm swing opposite to the legs
    q[:, _idx("right_shoulder_pitch")] += -0.3 * np.sin(ph) * env
    return q, np.zeros(len(t))


def _lie_down_get_up(fps: float) -> tuple[np.ndarray, np.ndarray]:
    stand = _pose()
    crouch = _pose(
        hip_pitch=-1.6, knee=2.2, ankle_pitch=-0.8, waist_pitch=0.3, shoulder_pitch=-0.7, elbow=0.6
    )
    sit = _pose(
        hip_pitch=-1.4, knee=1.6, ankle_pitch=-0.2, shoulder_pitch=0.4, shoulder_roll=(0.3, -0.3), elbow=0.3
    )
    lie = _pose(
        hip_pitch=-0.1, knee=0.2, ankle_pitch=0.0, shoulder_pitch=0.0, shoulder_roll=(0.15, -0.15), elbow=0.3
    )
    sit_up = _pose(hip_pitch=-1.3, knee=1.8, ankle_pitch=-0.3, shoulder_pitch=-0.8, elbow=0.5)
    keys = [
        (0.0, stand, 0.0),
        (1.0, stand, 0.0),
        (2.5, crouch, 0.2),
        (4.0, sit, -0.2),
        (5.5, lie, -1.45),
        (7.5, lie, -1.45),
        (9.0, sit_up, -0.3),
        (10.5, crouch, 0.25),
        (12.5, stand, 0.0),
        (13.5, stand, 0.0),
    ]
    return _keyframes(keys, fps)


CLIPS = {
    "stand": ("stand", _stand),
    "weight_shift": ("weightShift", _weight_shift),
    "squat": ("squat", _squat),
    "arm_motions": ("arms", _arms),
    "step_in_place": ("step", _step_in_place),
    "lie_down_get_up": ("fallAndGetUp", _lie_down_get_up),
}


# ---------------------------------------------------------------------------------------------------------
# grounding


def _lowest_point(m: mujoco.MjModel, d: mujoco.MjData, g: int) -> np.ndarray:
    """World point of geom g with the smallest z (sphere, capsule, cylinder, box, ellipsoid)."""
    c = d.geom_xpos[g]
    R = d.geom_xmat[g].reshape(3, 3)
    s = m.geom_size[g]
    t = int(m.geom_type[g])
    down = np.array([0.0, 0.0, -1.0])
    if t == int(mujoco.mjtGeom.mjGEOM_SPHERE):
        return c + s[0] * down
    if t in (int(mujoco.mjtGeom.mjGEOM_CAPSULE), int(mujoco.mjtGeom.mjGEOM_CYLINDER)):
        axis = R[:, 2]
        end = c - np.sign(axis[2] or 1.0) * s[1] * axis
        if t == int(mujoco.mjtGeom.mjGEOM_CAPSULE):
            return end + s[0] * down
        radial = down - axis * (down @ axis)
        n = np.linalg.norm(radial)
        return end + (s[0] * radial / n if n > 1e-9 else 0.0)
    if t == int(mujoco.mjtGeom.mjGEOM_BOX):
        return c - R @ (np.sign(R[2]) * s[:3])
    if t == int(mujoco.mjtGeom.mjGEOM_ELLIPSOID):
        # support point in direction -z: x = -S² Rᵀ z / |S Rᵀ z|
        v = R.T @ np.array([0.0, 0.0, 1.0])
        sv = s[:3] * v
        return c - R @ (s[:3] * sv / np.linalg.norm(sv))
    raise ValueError(f"unsupported collision geom type {t} (geom {g})")


def ground_root(
    joints: np.ndarray, root_quat: np.ndarray, mj_model: mujoco.MjModel | None = None
) -> np.ndarray:
    """Root positions (T, 3) putting the lowest collision-geom point on z = 0 with no support-point slip.

    Root height: −min over the robot's floor-colliding geoms of their lowest point's z with the root at the
    origin. Horizontal: the root moves opposite to the (origin-relative) motion of the frame's lowest geom
    point between consecutive frames, so the supporting point stays put in the world."""
    m = robot.load_mj_model() if mj_model is None else mj_model
    spec = robot.robot_spec(m)
    geoms = np.concatenate([spec.foot_geom_ids, spec.body_contact_geom_ids]).astype(int)
    d = mujoco.MjData(m)
    n = len(joints)
    low = np.zeros((n, len(geoms), 3))
    for k in range(n):
        d.qpos[:] = 0.0
        d.qpos[3:7] = root_quat[k]
        d.qpos[spec.qpos_adr] = joints[k]
        mujoco.mj_kinematics(m, d)
        low[k] = [_lowest_point(m, d, g) for g in geoms]
    support = np.argmin(low[:, :, 2], axis=1)
    root = np.zeros((n, 3))
    root[:, 2] = -low[np.arange(n), support, 2]
    for k in range(1, n):
        s = support[k]
        root[k, :2] = root[k - 1, :2] - (low[k, s, :2] - low[k - 1, s, :2])
    return root


def synthetic_clips(fps: float = FPS, mj_model: mujoco.MjModel | None = None) -> list[Clip]:
    """The default corpus as host clips (qpos at `fps`)."""
    m = robot.load_mj_model() if mj_model is None else mj_model
    out = []
    for name, (category, fn) in CLIPS.items():
        joints, pitch = fn(fps)
        quat = rot.quat_from_axis_angle(np.array([0.0, 1.0, 0.0]), pitch)
        root = ground_root(joints, quat, m)
        out.append(Clip(name, category, "", np.concatenate([root, quat, joints], axis=1)))
    return out


def default_library(
    bin_seconds: float = 1.0, fk: str = "mjx", mj_model: mujoco.MjModel | None = None
) -> tuple[MotionLibrary, LibraryMeta]:
    """The synthetic default corpus as a library (50 Hz)."""
    m = robot.load_mj_model() if mj_model is None else mj_model
    clips = synthetic_clips(FPS, m)
    return library_from_clips(
        clips, fps=FPS, bin_frames=max(1, int(round(bin_seconds * FPS))), fk=fk, mj_model=m
    )
