"""The Unitree G1 (29 DoF): the single source of truth for joint order, motors, gains and tracked bodies.

Everything that depends on a joint index or a body id resolves it here, by name, from the MJCF
(`models/g1/g1.xml`, generated from this file by `models/g1/generate.py`). Gains follow the
BeyondMimic recipe (spec §2): kp = armature·ω², kd = 2·ζ·armature·ω with ω = 2π·10 Hz, ζ = 2, and the
action scale s = 0.25·effort_limit/kp, so that a target q0 + s·a saturates the motor at |a| = 4.
"""

from __future__ import annotations

import dataclasses
import math
import pathlib
from collections.abc import Sequence

import mujoco
import numpy as np

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]
MODEL_DIR = REPO_ROOT / "models" / "g1"
ROBOT_XML = MODEL_DIR / "g1.xml"
SCENE_XML = MODEL_DIR / "scene.xml"

# Spec §2 joint order (LAFAN1 G1 retargeting order).
JOINT_NAMES: tuple[str, ...] = tuple(
    f"{n}_joint"
    for n in (
        "left_hip_pitch", "left_hip_roll", "left_hip_yaw", "left_knee", "left_ankle_pitch", "left_ankle_roll",
        "right_hip_pitch", "right_hip_roll", "right_hip_yaw", "right_knee", "right_ankle_pitch",
        "right_ankle_roll",
        "waist_yaw", "waist_roll", "waist_pitch",
        "left_shoulder_pitch", "left_shoulder_roll", "left_shoulder_yaw", "left_elbow", "left_wrist_roll",
        "left_wrist_pitch", "left_wrist_yaw",
        "right_shoulder_pitch", "right_shoulder_roll", "right_shoulder_yaw", "right_elbow",
        "right_wrist_roll", "right_wrist_pitch", "right_wrist_yaw",
    )
)
NUM_JOINTS = len(JOINT_NAMES)
QPOS_SIZE = 7 + NUM_JOINTS  # root xyz, root quat wxyz, joints
QVEL_SIZE = 6 + NUM_JOINTS  # root linvel (world), root angvel (body), joint velocities

# Public G1 motor figures (spec §2): reflected armature (kg·m²), effort limit (N·m), velocity limit (rad/s).
MOTORS: dict[str, tuple[float, float, float]] = {
    "5020": (0.003609725, 25.0, 37.0),
    "7520_14": (0.010177520, 88.0, 32.0),
    "7520_22": (0.025101925, 139.0, 20.0),
    "4010": (0.00425, 5.0, 22.0),
    "2x5020": (2 * 0.003609725, 50.0, 37.0),
}


def motor_of(joint: str) -> str:
    """Motor type driving a joint (by name, spec §2 table)."""
    j = joint.removesuffix("_joint")
    for side in ("left_", "right_"):
        j = j.removeprefix(side)
    table = {
        "hip_pitch": "7520_14", "hip_yaw": "7520_14", "waist_yaw": "7520_14",
        "hip_roll": "7520_22", "knee": "7520_22",
        "ankle_pitch": "2x5020", "ankle_roll": "2x5020", "waist_roll": "2x5020", "waist_pitch": "2x5020",
        "shoulder_pitch": "5020", "shoulder_roll": "5020", "shoulder_yaw": "5020", "elbow": "5020",
        "wrist_roll": "5020",
        "wrist_pitch": "4010", "wrist_yaw": "4010",
    }
    if j not in table:
        raise KeyError(f"unknown G1 joint {joint!r}")
    return table[j]


NATURAL_FREQ_HZ = 10.0
DAMPING_RATIO = 2.0
ACTION_SCALE_FRACTION = 0.25

# Default standing pose (bent knees, arms slightly out): joint name -> angle (rad); others 0.
DEFAULT_POSE: dict[str, float] = {
    "left_hip_pitch_joint": -0.312, "right_hip_pitch_joint": -0.312,
    "left_knee_joint": 0.669, "right_knee_joint": 0.669,
    "left_ankle_pitch_joint": -0.363, "right_ankle_pitch_joint": -0.363,
    "left_shoulder_pitch_joint": 0.2, "right_shoulder_pitch_joint": 0.2,
    "left_shoulder_roll_joint": 0.2, "right_shoulder_roll_joint": -0.2,
    "left_elbow_joint": 0.6, "right_elbow_joint": 0.6,
}

# Tracked links for rewards and metrics (BeyondMimic's 14).
TRACKED_BODIES: tuple[str, ...] = (
    "pelvis",
    "left_hip_roll_link", "left_knee_link", "left_ankle_roll_link",
    "right_hip_roll_link", "right_knee_link", "right_ankle_roll_link",
    "torso_link",
    "left_shoulder_roll_link", "left_elbow_link", "left_wrist_yaw_link",
    "right_shoulder_roll_link", "right_elbow_link", "right_wrist_yaw_link",
)
ROOT_BODY = "pelvis"
FOOT_BODIES: tuple[str, str] = ("left_ankle_roll_link", "right_ankle_roll_link")
HAND_BODIES: tuple[str, str] = ("left_wrist_yaw_link", "right_wrist_yaw_link")
END_EFFECTOR_BODIES: tuple[str, ...] = FOOT_BODIES + HAND_BODIES
FOOT_GEOM_PREFIXES: tuple[str, str] = ("left_foot", "right_foot")
FLOOR_GEOM = "floor"


def joint_arrays() -> dict[str, np.ndarray]:
    """Per-joint motor figures and gains in spec order (float64, shape (29,))."""
    arm = np.array([MOTORS[motor_of(j)][0] for j in JOINT_NAMES])
    effort = np.array([MOTORS[motor_of(j)][1] for j in JOINT_NAMES])
    vel = np.array([MOTORS[motor_of(j)][2] for j in JOINT_NAMES])
    w = 2.0 * math.pi * NATURAL_FREQ_HZ
    kp = arm * w**2
    kd = 2.0 * DAMPING_RATIO * arm * w
    return dict(
        armature=arm, effort_limit=effort, velocity_limit=vel, kp=kp, kd=kd,
        action_scale=ACTION_SCALE_FRACTION * effort / kp,
        default_joint_pos=np.array([DEFAULT_POSE.get(j, 0.0) for j in JOINT_NAMES]),
    )


@dataclasses.dataclass(frozen=True)
class RobotSpec:
    """Ids and per-joint arrays resolved from a compiled model (all numpy, spec joint order)."""

    qpos_adr: np.ndarray
    dof_adr: np.ndarray
    actuator_ids: np.ndarray
    default_joint_pos: np.ndarray
    default_root_height: float
    kp: np.ndarray
    kd: np.ndarray
    effort_limit: np.ndarray
    velocity_limit: np.ndarray
    armature: np.ndarray
    action_scale: np.ndarray
    joint_lower: np.ndarray
    joint_upper: np.ndarray
    tracked_body_ids: np.ndarray
    root_body_id: int
    foot_body_ids: np.ndarray
    hand_body_ids: np.ndarray
    end_effector_body_ids: np.ndarray
    foot_geom_ids: np.ndarray
    body_contact_geom_ids: np.ndarray  # non-foot robot geoms that collide with the floor
    floor_geom_id: int

    @property
    def default_qpos(self) -> np.ndarray:
        """Full qpos (36,) of the default standing pose with the feet on the floor."""
        q = np.zeros(QPOS_SIZE)
        q[2] = self.default_root_height
        q[3] = 1.0
        q[7:] = self.default_joint_pos
        return q


def load_mj_model(scene: bool = True, solver: Sequence[int] = ()) -> mujoco.MjModel:
    """Compile the G1 (with floor and light when `scene`). `solver` = (iterations, ls_iterations) overrides
    the model file's Newton budget (3 / 5, chosen for training speed); () keeps it."""
    path = SCENE_XML if scene else ROBOT_XML
    if not path.exists():
        raise FileNotFoundError(f"G1 model not found: {path}")
    m = mujoco.MjModel.from_xml_path(str(path))
    if solver:
        it, ls = check_solver(solver)
        m.opt.iterations, m.opt.ls_iterations = it, ls
    return m


def check_solver(solver: Sequence[int]) -> tuple[int, int]:
    """(iterations, ls_iterations) as positive ints, or a ValueError naming what is wrong."""
    vals = tuple(solver)
    if len(vals) != 2 or not all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v >= 1
                                 for v in vals):
        raise ValueError(f"solver must be (iterations, ls_iterations), two integers >= 1; got {solver!r}")
    return int(vals[0]), int(vals[1])


def parse_solver(text: str) -> tuple[int, int]:
    """`I,LS` (the `--solver` flag of the trainers and evaluators) -> check_solver's (iterations, ls_iterations)."""
    try:
        vals = tuple(int(x) for x in text.split(","))
    except ValueError:
        raise ValueError(f"{text!r}: expected I,LS, two integers (e.g. 10,20)") from None
    return check_solver(vals)


def _id(m: mujoco.MjModel, obj: mujoco.mjtObj, name: str) -> int:
    i = mujoco.mj_name2id(m, obj, name)
    if i < 0:
        raise KeyError(f"{obj.name} {name!r} not found in the model")
    return i


def robot_spec(m: mujoco.MjModel) -> RobotSpec:
    """Resolve every id by name and read joint limits from the model."""
    jids = np.array([_id(m, mujoco.mjtObj.mjOBJ_JOINT, j) for j in JOINT_NAMES])
    act = np.array([_id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, j.removesuffix("_joint")) for j in JOINT_NAMES])
    if not np.all(m.actuator_trnid[act, 0] == jids):
        raise ValueError("actuator transmission does not match the joint of the same name")
    arrays = joint_arrays()
    body = lambda n: _id(m, mujoco.mjtObj.mjOBJ_BODY, n)  # noqa: E731
    geom_names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) or "" for g in range(m.ngeom)]
    colliding = [g for g in range(m.ngeom) if m.geom_conaffinity[g] or m.geom_contype[g]]
    floor = geom_names.index(FLOOR_GEOM) if FLOOR_GEOM in geom_names else -1
    foot = [g for g in colliding if geom_names[g].startswith(FOOT_GEOM_PREFIXES)]
    other = [g for g in colliding if g not in foot and g != floor and m.geom_bodyid[g] != 0]
    # Default root height: the lowest foot point touches z = 0 in the default pose.
    d = mujoco.MjData(m)
    d.qpos[:] = 0
    d.qpos[3] = 1.0
    d.qpos[m.jnt_qposadr[jids]] = arrays["default_joint_pos"]
    mujoco.mj_kinematics(m, d)
    lowest = min(d.geom_xpos[g, 2] - m.geom_size[g, 0] for g in foot) if foot else 0.0
    return RobotSpec(
        qpos_adr=m.jnt_qposadr[jids].copy(),
        dof_adr=m.jnt_dofadr[jids].copy(),
        actuator_ids=act,
        default_joint_pos=arrays["default_joint_pos"],
        default_root_height=float(-lowest),
        kp=arrays["kp"], kd=arrays["kd"], effort_limit=arrays["effort_limit"],
        velocity_limit=arrays["velocity_limit"], armature=arrays["armature"],
        action_scale=arrays["action_scale"],
        joint_lower=m.jnt_range[jids, 0].copy(), joint_upper=m.jnt_range[jids, 1].copy(),
        tracked_body_ids=np.array([body(b) for b in TRACKED_BODIES]),
        root_body_id=body(ROOT_BODY),
        foot_body_ids=np.array([body(b) for b in FOOT_BODIES]),
        hand_body_ids=np.array([body(b) for b in HAND_BODIES]),
        end_effector_body_ids=np.array([body(b) for b in END_EFFECTOR_BODIES]),
        foot_geom_ids=np.array(foot, dtype=np.int64),
        body_contact_geom_ids=np.array(other, dtype=np.int64),
        floor_geom_id=floor,
    )
