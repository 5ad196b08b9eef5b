"""What a steady joint offset costs in tracking reward (issue #13 item 4): reference frames against the same
frames with per-joint offsets added, the root raised or lowered so that the lowest foot stays where the
reference's is (a straighter leg lifts the pelvis). Kinematics only (CPU MuJoCo), pose terms only: the
offsets are constant, so the velocity terms do not see them.

    python -m eval.offset_cost --motions data_cache/test_real.npz \
        --offset left_knee=-0.57,right_knee=-0.39,left_hip_pitch=0.20

For each pose term of Tab. 1a (root position, relative body position, relative body orientation, anchored
as in `heracles_jax.rewards`) it prints the mean squared error and the reward lost, w·(1 − exp(−e/σ²)),
averaged over the sampled frames, and the total as a share of the tracking score's maximum Σw.
"""

from __future__ import annotations

import argparse
from collections.abc import Mapping

import mujoco
import numpy as np

from heracles_jax import rewards, robot
from heracles_jax.motion.library import read_cache_qpos

POSE_TERMS = ("root_pos", "body_pos", "body_ori")
FEET = ("left_ankle_roll_link", "right_ankle_roll_link")


def parse_offsets(text: str) -> dict[str, float]:
    """`left_knee=-0.5,right_knee=-0.4` -> {"left_knee_joint": -0.5, ...}; unknown joints are an error."""
    out = {}
    for kv in filter(None, (s.strip() for s in text.split(","))):
        name, eq, val = kv.partition("=")
        joint = name.strip() if name.strip().endswith("_joint") else f"{name.strip()}_joint"
        if not eq or joint not in robot.JOINT_NAMES:
            raise ValueError(f"offset {kv!r}: expected JOINT=RAD with JOINT one of "
                             f"{[j.removesuffix('_joint') for j in robot.JOINT_NAMES]}")
        out[joint] = float(val)
    return out


class PoseFK:
    """Tracked-body poses and the lowest foot height of a qpos (36,), by mujoco.mj_kinematics."""

    def __init__(self, model: mujoco.MjModel):
        self.m, self.d = model, mujoco.MjData(model)
        body = lambda n: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, n)  # noqa: E731
        self.ids, self.feet = [body(b) for b in robot.TRACKED_BODIES], [body(b) for b in FEET]
        self.qadr = {j: int(model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, j)])
                     for j in robot.JOINT_NAMES}

    def __call__(self, qpos: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        self.d.qpos[:] = qpos
        mujoco.mj_kinematics(self.m, self.d)
        return self.d.xpos[self.ids].copy(), self.d.xquat[self.ids].copy(), float(self.d.xpos[self.feet, 2].min())


def _angle(qa: np.ndarray, qb: np.ndarray) -> np.ndarray:
    return 2.0 * np.arccos(np.clip(np.abs(np.sum(qa * qb, -1)), 0.0, 1.0))


def frame_errors(fk: PoseFK, qpos: np.ndarray, offsets: Mapping[str, float]) -> dict[str, float]:
    """The squared errors of the pose terms between a reference qpos and it with `offsets`, feet level."""
    p0, r0, f0 = fk(qpos)
    q1 = np.array(qpos, np.float64)
    for j, v in offsets.items():
        q1[fk.qadr[j]] += v
    p1, r1, f1 = fk(q1)
    dz = f0 - f1  # the root moves so that the lowest foot is back at the reference's height
    # same root xy and heading: the anchored reference is the reference itself
    return dict(root_pos=dz ** 2, body_pos=float(np.mean(np.sum((p1 + [0.0, 0.0, dz] - p0) ** 2, -1))),
                body_ori=float(np.mean(_angle(r1, r0) ** 2)))


def offset_cost(qpos: np.ndarray, offsets: Mapping[str, float], model: mujoco.MjModel,
                cfg: rewards.RewardConfig | None = None) -> dict[str, tuple[float, float]]:
    """{term: (mean squared error, mean reward lost)} over the frames `qpos` (N, 36)."""
    cfg = rewards.RewardConfig() if cfg is None else cfg
    fk = PoseFK(model)
    errs = [frame_errors(fk, q, offsets) for q in qpos]
    w, s = dict(zip(rewards.TERMS, cfg.weights)), dict(zip(rewards.TERMS, cfg.sigmas))
    out = {}
    for k in POSE_TERMS:
        e = np.array([x[k] for x in errs])
        out[k] = (float(e.mean()), float(np.mean(w[k] * (1.0 - np.exp(-e / s[k] ** 2)))))
    return out


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--motions", required=True, help="a motion library cache (.npz)")
    p.add_argument("--offset", required=True, metavar="JOINT=RAD,...")
    p.add_argument("--frames", type=int, default=2000, help="frames sampled from the cache (seed 0)")
    a = p.parse_args(argv)
    try:
        offsets = parse_offsets(a.offset)
    except ValueError as e:
        raise SystemExit(f"offset_cost: {e}") from None
    qpos, _ = read_cache_qpos(a.motions)
    idx = np.random.default_rng(0).choice(len(qpos), min(a.frames, len(qpos)), replace=False)
    cfg = rewards.RewardConfig()
    res = offset_cost(qpos[idx].astype(np.float64), offsets, robot.load_mj_model(scene=False), cfg)
    print("| term | mean squared error | reward lost per step |\n|---|---|---|")
    for k, (e, lost) in res.items():
        print(f"| {k} | {e:.4f} | {lost:.4f} |")
    total = sum(v[1] for v in res.values())
    print(f"\ntotal {total:.4f} of Σw = {cfg.total_weight:.1f} ({100 * total / cfg.total_weight:.2f} % of the tracking "
          f"score), {len(idx)} frames of {a.motions}")


if __name__ == "__main__":
    main()
