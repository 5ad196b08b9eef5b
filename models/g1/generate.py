"""Write models/g1/g1.xml from the G1's published figures and heracles_jax.robot (gains, armature).

Run `python models/g1/generate.py` after changing a motor figure in robot.py; a test checks the committed
XML is what this script writes. Body frames, masses, inertias, joint axes and ranges are the public G1
figures (29-DoF rev 1.0). Geometry is primitive only: no mesh files are needed.

Contacts: robot geoms collide with the floor only (contype 0 / conaffinity 1 on the robot, contype 1 /
conaffinity 0 on the floor), 19 floor-contact geoms: 4 spheres under each foot, and pelvis, torso, head,
thighs, shins (cover the knees), forearms (cover the elbows) and hands, so the robot can lie supine or
prone and push itself up. Everything else is visual only (contype = conaffinity = 0, density 0).
"""

from __future__ import annotations

import pathlib
import sys

ROOT = pathlib.Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from heracles_jax import robot  # noqa: E402

# name, parent, pos, quat | None, (ipos, iquat, mass, diaginertia), joint (name, axis) | None
# fmt: off
BODIES = [
    ("pelvis", None, "0 0 0.793", None, ("0 0 -0.07605", "1 0 -0.000399148 0", 3.813, "0.010549 0.0093089 0.0079184"), None),
    ("left_hip_pitch_link", "pelvis", "0 0.064452 -0.1027", None, ("0.002741 0.047791 -0.02606", "0.954862 0.293964 0.0302556 0.030122", 1.35, "0.00181517 0.00153422 0.00116212"), "0 1 0"),
    ("left_hip_roll_link", "left_hip_pitch_link", "0 0.052 -0.030465", "0.996179 0 -0.0873386 0", ("0.029812 -0.001045 -0.087934", "0.977808 -1.97119e-05 0.205576 -0.0403793", 1.52, "0.00254986 0.00241169 0.00148755"), "1 0 0"),
    ("left_hip_yaw_link", "left_hip_roll_link", "0.025001 0 -0.12412", None, ("-0.057709 -0.010981 -0.15078", "0.600598 0.15832 0.223482 0.751181", 1.702, "0.00776166 0.00717575 0.00160139"), "0 0 1"),
    ("left_knee_link", "left_hip_yaw_link", "-0.078273 0.0021489 -0.17734", "0.996179 0 0.0873386 0", ("0.005457 0.003964 -0.12074", "0.923418 -0.0327699 0.0158246 0.382067", 1.932, "0.0113804 0.0112778 0.00146458"), "0 1 0"),
    ("left_ankle_pitch_link", "left_knee_link", "0 -9.4445e-05 -0.30001", None, ("-0.007269 0 0.011137", "0.603053 0.369225 0.369225 0.603053", 0.074, "1.89e-05 1.40805e-05 6.9195e-06"), "0 1 0"),
    ("left_ankle_roll_link", "left_ankle_pitch_link", "0 0 -0.017558", None, ("0.026505 0 -0.016425", "-0.000481092 0.728482 -0.000618967 0.685065", 0.608, "0.00167218 0.0016161 0.000217621"), "1 0 0"),
    ("right_hip_pitch_link", "pelvis", "0 -0.064452 -0.1027", None, ("0.002741 -0.047791 -0.02606", "0.954862 -0.293964 0.0302556 -0.030122", 1.35, "0.00181517 0.00153422 0.00116212"), "0 1 0"),
    ("right_hip_roll_link", "right_hip_pitch_link", "0 -0.052 -0.030465", "0.996179 0 -0.0873386 0", ("0.029812 0.001045 -0.087934", "0.977808 1.97119e-05 0.205576 0.0403793", 1.52, "0.00254986 0.00241169 0.00148755"), "1 0 0"),
    ("right_hip_yaw_link", "right_hip_roll_link", "0.025001 0 -0.12412", None, ("-0.057709 0.010981 -0.15078", "0.751181 0.223482 0.15832 0.600598", 1.702, "0.00776166 0.00717575 0.00160139"), "0 0 1"),
    ("right_knee_link", "right_hip_yaw_link", "-0.078273 -0.0021489 -0.17734", "0.996179 0 0.0873386 0", ("0.005457 -0.003964 -0.12074", "0.923439 0.0345276 0.0116333 -0.382012", 1.932, "0.011374 0.0112843 0.00146452"), "0 1 0"),
    ("right_ankle_pitch_link", "right_knee_link", "0 9.4445e-05 -0.30001", None, ("-0.007269 0 0.011137", "0.603053 0.369225 0.369225 0.603053", 0.074, "1.89e-05 1.40805e-05 6.9195e-06"), "0 1 0"),
    ("right_ankle_roll_link", "right_ankle_pitch_link", "0 0 -0.017558", None, ("0.026505 0 -0.016425", "0.000481092 0.728482 0.000618967 0.685065", 0.608, "0.00167218 0.0016161 0.000217621"), "1 0 0"),
    ("waist_yaw_link", "pelvis", "0 0 0", None, ("0.003494 0.000233 0.018034", "0.289697 0.591001 -0.337795 0.672821", 0.214, "0.000163531 0.000107714 0.000102205"), "0 0 1"),
    ("waist_roll_link", "waist_yaw_link", "-0.0039635 0 0.044", None, ("0 2.3e-05 0", "0.5 0.5 -0.5 0.5", 0.086, "8.245e-06 7.079e-06 6.339e-06"), "1 0 0"),
    ("torso_link", "waist_roll_link", "0 0 0", None, ("0.00203158 0.000339683 0.184568", "0.999803 -6.03319e-05 0.0198256 0.00131986", 7.818, "0.121847 0.109825 0.0273735"), "0 1 0"),
    ("left_shoulder_pitch_link", "torso_link", "0.0039563 0.10022 0.24778", "0.990264 0.139201 1.38722e-05 -9.86868e-05", ("0 0.035892 -0.011628", "0.654152 0.0130458 -0.326267 0.68225", 0.718, "0.000465864 0.000432842 0.000406394"), "0 1 0"),
    ("left_shoulder_roll_link", "left_shoulder_pitch_link", "0 0.038 -0.013831", "0.990268 -0.139172 0 0", ("-0.000227 0.00727 -0.063243", "0.701256 -0.0196223 -0.00710317 0.712604", 0.643, "0.000691311 0.000618011 0.000388977"), "1 0 0"),
    ("left_shoulder_yaw_link", "left_shoulder_roll_link", "0 0.00624 -0.1032", None, ("0.010773 -0.002949 -0.072009", "0.716879 -0.0964829 -0.0679942 0.687134", 0.734, "0.00106187 0.00103217 0.000400661"), "0 0 1"),
    ("left_elbow_link", "left_shoulder_yaw_link", "0.015783 0 -0.080518", None, ("0.064956 0.004454 -0.010062", "0.541765 0.636132 0.388821 0.388129", 0.6, "0.000443035 0.000421612 0.000259353"), "0 1 0"),
    ("left_wrist_roll_link", "left_elbow_link", "0.1 0.00188791 -0.01", None, ("0.0171394 0.000537591 4.8864e-07", "0.575338 0.411667 -0.574906 0.411094", 0.085445, "5.48211e-05 4.96646e-05 3.57798e-05"), "1 0 0"),
    ("left_wrist_pitch_link", "left_wrist_roll_link", "0.038 0 0", None, ("0.0229999 -0.00111685 -0.00111658", "0.249998 0.661363 0.293036 0.643608", 0.48405, "0.000430353 0.000429873 0.000164648"), "0 1 0"),
    ("left_wrist_yaw_link", "left_wrist_pitch_link", "0.046 0 0", None, ("0.0708244 0.000191745 0.00161742", "0.510571 0.526295 0.468078 0.493188", 0.254576, "0.000646113 0.000559993 0.000147566"), "0 0 1"),
    ("right_shoulder_pitch_link", "torso_link", "0.0039563 -0.10021 0.24778", "0.990264 -0.139201 1.38722e-05 9.86868e-05", ("0 -0.035892 -0.011628", "0.68225 -0.326267 0.0130458 0.654152", 0.718, "0.000465864 0.000432842 0.000406394"), "0 1 0"),
    ("right_shoulder_roll_link", "right_shoulder_pitch_link", "0 -0.038 -0.013831", "0.990268 0.139172 0 0", ("-0.000227 -0.00727 -0.063243", "0.712604 -0.00710317 -0.0196223 0.701256", 0.643, "0.000691311 0.000618011 0.000388977"), "1 0 0"),
    ("right_shoulder_yaw_link", "right_shoulder_roll_link", "0 -0.00624 -0.1032", None, ("0.010773 0.002949 -0.072009", "0.687134 -0.0679942 -0.0964829 0.716879", 0.734, "0.00106187 0.00103217 0.000400661"), "0 0 1"),
    ("right_elbow_link", "right_shoulder_yaw_link", "0.015783 0 -0.080518", None, ("0.064956 -0.004454 -0.010062", "0.388129 0.388821 0.636132 0.541765", 0.6, "0.000443035 0.000421612 0.000259353"), "0 1 0"),
    ("right_wrist_roll_link", "right_elbow_link", "0.1 -0.00188791 -0.01", None, ("0.0171394 -0.000537591 4.8864e-07", "0.411667 0.575338 -0.411094 0.574906", 0.085445, "5.48211e-05 4.96646e-05 3.57798e-05"), "1 0 0"),
    ("right_wrist_pitch_link", "right_wrist_roll_link", "0.038 0 0", None, ("0.0229999 0.00111685 -0.00111658", "0.643608 0.293036 0.661363 0.249998", 0.48405, "0.000430353 0.000429873 0.000164648"), "0 1 0"),
    ("right_wrist_yaw_link", "right_wrist_pitch_link", "0.046 0 0", None, ("0.0708244 -0.000191745 0.00161742", "0.493188 0.468078 0.526295 0.510571", 0.254576, "0.000646113 0.000559993 0.000147566"), "0 0 1"),
]

# Joint ranges (rad) of the 29-DoF rev 1.0 G1.
RANGES = {
    "left_hip_pitch": "-2.5307 2.8798", "left_hip_roll": "-0.5236 2.9671", "left_hip_yaw": "-2.7576 2.7576",
    "left_knee": "-0.087267 2.8798", "left_ankle_pitch": "-0.87267 0.5236", "left_ankle_roll": "-0.2618 0.2618",
    "right_hip_pitch": "-2.5307 2.8798", "right_hip_roll": "-2.9671 0.5236", "right_hip_yaw": "-2.7576 2.7576",
    "right_knee": "-0.087267 2.8798", "right_ankle_pitch": "-0.87267 0.5236", "right_ankle_roll": "-0.2618 0.2618",
    "waist_yaw": "-2.618 2.618", "waist_roll": "-0.52 0.52", "waist_pitch": "-0.52 0.52",
    "left_shoulder_pitch": "-3.0892 2.6704", "left_shoulder_roll": "-1.5882 2.2515", "left_shoulder_yaw": "-2.618 2.618",
    "left_elbow": "-1.0472 2.0944", "left_wrist_roll": "-1.97222 1.97222", "left_wrist_pitch": "-1.61443 1.61443",
    "left_wrist_yaw": "-1.61443 1.61443",
    "right_shoulder_pitch": "-3.0892 2.6704", "right_shoulder_roll": "-2.2515 1.5882", "right_shoulder_yaw": "-2.618 2.618",
    "right_elbow": "-1.0472 2.0944", "right_wrist_roll": "-1.97222 1.97222", "right_wrist_pitch": "-1.61443 1.61443",
    "right_wrist_yaw": "-1.61443 1.61443",
}

# Floor-contact geoms: body -> list of (name, xml attributes).
FOOT_SPHERES = [(-0.05, 0.025), (-0.05, -0.025), (0.12, 0.025), (0.12, -0.025)]
CONTACT = {
    "pelvis": [("pelvis_collision", 'type="sphere" size="0.07" pos="0 0 -0.08"')],
    "torso_link": [("torso_collision", 'type="capsule" size="0.09" fromto="0.01 0 0.08 0.01 0 0.2"'),
                   ("head_collision", 'type="sphere" size="0.06" pos="0 0 0.43"')],
}
for s in ("left", "right"):
    CONTACT[f"{s}_hip_yaw_link"] = [(f"{s}_thigh_collision", 'type="capsule" size="0.055" fromto="0 0 -0.03 -0.06 0 -0.17"')]
    CONTACT[f"{s}_knee_link"] = [(f"{s}_shin_collision", 'type="capsule" size="0.045" fromto="0.01 0 0 0.01 0 -0.15"')]
    CONTACT[f"{s}_elbow_link"] = [(f"{s}_forearm_collision", 'type="capsule" size="0.035" fromto="-0.01 0 -0.01 0.08 0 -0.01"')]
    CONTACT[f"{s}_wrist_yaw_link"] = [(f"{s}_hand_collision", 'type="sphere" size="0.04" pos="0.1 0 0"')]
    CONTACT[f"{s}_ankle_roll_link"] = [(f"{s}_foot{i}_collision", f'type="sphere" size="0.01" pos="{x:g} {y:g} -0.025"')
                                        for i, (x, y) in enumerate(FOOT_SPHERES, 1)]

# Visual-only primitives (no collision, no mass).
VISUAL = {
    "pelvis": ['type="box" size="0.06 0.1 0.05" pos="0 0 -0.06"'],
    "left_hip_roll_link": ['type="capsule" size="0.05" fromto="0.02 0 0 0.02 0 -0.08"'],
    "right_hip_roll_link": ['type="capsule" size="0.05" fromto="0.02 0 0 0.02 0 -0.08"'],
    "left_knee_link": ['type="capsule" size="0.03" fromto="0.01 0 -0.15 0.01 0 -0.28"'],
    "right_knee_link": ['type="capsule" size="0.03" fromto="0.01 0 -0.15 0.01 0 -0.28"'],
    "left_ankle_roll_link": ['type="box" size="0.093 0.03 0.01" pos="0.039 0 -0.025"'],
    "right_ankle_roll_link": ['type="box" size="0.093 0.03 0.01" pos="0.039 0 -0.025"'],
    "torso_link": ['type="box" size="0.07 0.11 0.1" pos="0 0 0.18"'],
    "left_shoulder_yaw_link": ['type="capsule" size="0.03" fromto="0 0 -0.08 0 0 0.05"'],
    "right_shoulder_yaw_link": ['type="capsule" size="0.03" fromto="0 0 -0.08 0 0 0.05"'],
}
# fmt: on


def _actuators() -> list[str]:
    a = robot.joint_arrays()
    lines = []
    for i, j in enumerate(robot.JOINT_NAMES):
        e = a["effort_limit"][i]
        lines.append(
            f'    <position name="{j.removesuffix("_joint")}" joint="{j}" kp="{a["kp"][i]:.6g}" '
            f'kv="{a["kd"][i]:.6g}" forcerange="{-e:g} {e:g}" inheritrange="1"/>'
        )
    return lines


def generate() -> str:
    arrays = robot.joint_arrays()
    arm = {j: arrays["armature"][i] for i, j in enumerate(robot.JOINT_NAMES)}
    children: dict[str | None, list] = {}
    for b in BODIES:
        children.setdefault(b[1], []).append(b)

    def body_xml(b, depth: int) -> list[str]:
        name, _, pos, quat, (ipos, iquat, mass, diag), axis = b
        pad = "  " * depth
        q = f' quat="{quat}"' if quat else ""
        out = [f'{pad}<body name="{name}" pos="{pos}"{q}>']
        out.append(f'{pad}  <inertial pos="{ipos}" quat="{iquat}" mass="{mass}" diaginertia="{diag}"/>')
        if axis is None:
            out.append(f'{pad}  <freejoint name="floating_base_joint"/>')
            out.append(f'{pad}  <site name="imu" pos="0.04525 0 -0.08339" size="0.01"/>')
        else:
            j = {"torso_link": "waist_pitch_joint"}.get(name, name.removesuffix("_link") + "_joint")
            out.append(
                f'{pad}  <joint name="{j}" axis="{axis}" range="{RANGES[j.removesuffix("_joint")]}" '
                f'armature="{arm[j]:.9g}"/>'
            )
        for v in VISUAL.get(name, []):
            out.append(f'{pad}  <geom class="visual" {v}/>')
        for gname, attrs in CONTACT.get(name, []):
            cls = "foot" if "_foot" in gname else "collision"
            out.append(f'{pad}  <geom name="{gname}" class="{cls}" {attrs}/>')
        for c in children.get(name, []):
            out += body_xml(c, depth + 1)
        out.append(f"{pad}</body>")
        return out

    key_qpos = " ".join(["0 0 0.8 1 0 0 0"] + [f"{v:g}" for v in arrays["default_joint_pos"]])
    lines = [
        "<!-- Generated by models/g1/generate.py from heracles_jax/robot.py and the public G1 figures. -->",
        '<mujoco model="heracles_g1_29dof">',
        '  <compiler angle="radian" autolimits="true"/>',
        "  <!-- Timestep and solver chosen by measurement (README, 'Model'): 5 ms, implicitfast, Newton 3/5. -->",
        '  <option timestep="0.005" integrator="implicitfast" solver="Newton" iterations="3" ls_iterations="5">',
        '    <flag eulerdamp="disable"/>',
        "  </option>",
        "  <default>",
        '    <geom contype="0" conaffinity="0" density="0"/>',
        '    <default class="visual">',
        '      <geom group="1" rgba="0.7 0.7 0.75 1"/>',
        "    </default>",
        '    <default class="collision">',
        '      <geom group="3" contype="0" conaffinity="1" condim="3" friction="1 0.005 0.0001" rgba="0.2 0.6 0.2 0.5"/>',
        "    </default>",
        '    <default class="foot">',
        '      <geom group="3" contype="0" conaffinity="1" condim="3" friction="1 0.005 0.0001" rgba="0.8 0.3 0.2 1"/>',
        "    </default>",
        "  </default>",
        "  <worldbody>",
        *body_xml(children[None][0], 2),
        "  </worldbody>",
        "  <actuator>",
        *_actuators(),
        "  </actuator>",
        "  <keyframe>",
        f'    <key name="stand" qpos="{key_qpos}" ctrl="{" ".join(f"{v:g}" for v in arrays["default_joint_pos"])}"/>',
        "  </keyframe>",
        "</mujoco>",
        "",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    out = ROOT / "models" / "g1" / "g1.xml"
    out.write_text(generate())
    print(f"wrote {out}")
