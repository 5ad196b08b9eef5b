"""Configuration of the G1 motion-tracking env: frozen dataclasses with named presets."""

from __future__ import annotations

import dataclasses
import math

from heracles_jax.rewards import RewardConfig


@dataclasses.dataclass(frozen=True)
class RandomizationConfig:
    """Domain randomization (spec Tab. 1b). MuJoCo has one friction coefficient per geom: we sample it in
    the static range and apply it to the floor and all robot geoms (MuJoCo takes the max of the pair).
    The paper's CoM x range (±0.5 m) is far outside the torso; we use ±0.025 m (BeyondMimic's torso range)
    for x and ±0.05 m for y, z by default — the paper's figure is an upper bound (spec §4)."""

    enabled: bool = True
    friction: tuple[float, float] = (0.3, 1.6)
    com_offset: tuple[float, float, float] = (0.025, 0.05, 0.05)
    com_body: str = "torso_link"
    default_joint_offset: float = 0.01
    ref_joint_pos: float = 0.01
    ref_angvel: float = 0.2
    ref_root_rot: float = 0.05
    push: bool = True
    push_interval_s: tuple[float, float] = (1.0, 3.0)
    push_linvel: tuple[float, float, float] = (0.5, 0.5, 0.2)
    push_angvel: tuple[float, float, float] = (0.52, 0.52, 0.78)


@dataclasses.dataclass(frozen=True)
class ObsNoiseConfig:
    """Uniform observation noise half-widths on the actor's proprioception (0 disables)."""

    scale: float = 1.0
    gravity: float = 0.05
    angvel: float = 0.2
    joint_pos: float = 0.01
    joint_vel: float = 1.5


@dataclasses.dataclass(frozen=True)
class TerminationConfig:
    """Failure terminations (relative to the reference); clip end is a truncation, never a failure."""

    root_height: float = 0.25  # |z − z_ref| (m)
    root_tilt: float = 0.8  # |g_z − g_z,ref| of projected gravity (BeyondMimic's orientation test)
    end_effector_height: float = 0.25  # |z − z_ref| of feet and hands (m)
    min_steps: int = 2  # no failure in the first steps after a reset
    # "gravity_z": the root_tilt test above. It cannot see a wrong side while lying (on the back and on the
    # belly both give g_z = 0), which the evaluator's orientation test (the angle between the two body-frame
    # gravity directions, rotations.tilt_angle_error, failed at >= 1.2 rad) counts as a failure.
    # "gravity_angle": that angle > tilt_angle (rad) instead (issue #13 item 4; not BeyondMimic's, not the paper's).
    tilt_test: str = "gravity_z"
    tilt_angle: float = 1.2
    # Near the ground (issue #13: no get-up is ever learned): while the reference pelvis is below low_ref_z m,
    # the root and end-effector height thresholds are low_ref_scale times larger. Off by default (1.0:
    # BeyondMimic's and the paper's tests). Along the shipped tracker's 118 floor-lifted get-ups these tests
    # end a training episode in all 118 before the reference stands, a median 0.08 s after its last ground
    # frame (eval.getup_test), so a rise is never practised past its start.
    low_ref_z: float = 0.0
    low_ref_scale: float = 1.0

    def __post_init__(self):
        if self.tilt_test not in ("gravity_z", "gravity_angle"):
            raise ValueError(f"termination tilt_test must be 'gravity_z' or 'gravity_angle', got {self.tilt_test!r}")
        if not 0.0 < self.tilt_angle <= math.pi:
            raise ValueError(f"termination tilt_angle must be in (0, pi] rad, got {self.tilt_angle}")
        if self.low_ref_z < 0 or self.low_ref_scale < 1:
            raise ValueError(f"termination near the ground: low_ref_z must be >= 0 m and low_ref_scale >= 1 (it "
                             f"only relaxes), got {self.low_ref_z}, {self.low_ref_scale}")


def parse_low_termination(spec: str) -> tuple[float, float]:
    """(low_ref_z, low_ref_scale) from 'Z,SCALE' (the --low-termination option of train.tracker and the
    probes), range-checked as TerminationConfig checks them; ValueError otherwise."""
    try:
        z, scale = (float(x) for x in spec.split(","))
    except ValueError as e:
        raise ValueError(f"expected Z,SCALE ({e})") from e
    TerminationConfig(low_ref_z=z, low_ref_scale=scale)  # raises on a value out of range
    return z, scale


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    impl: str = "jax"
    substeps: int = 4  # 4 × 5 ms physics per 50 Hz control step (spec §3)
    max_episode_steps: int = 500  # 10 s, then truncation
    history: int = 10
    window: int = 10
    height_obs: bool = False  # the "+H" variant: root height appended to every reference frame
    bm_obs: bool = False  # add the BeyondMimic-style 'bm' observation (MLP baseline)
    anchor_frame: str = "body"  # e_root frame (heracles_jax.observations)
    undesired_contact_height: float = 0.5  # body contacts count as undesired while the ref root is above this
    contact_margin: float = 0.005  # a geom whose lowest point is within this of the floor is in contact
    warp_contacts_per_env: int = 32  # impl='warp': size of the shared contact pool per env (sim.blank_data)
    warp_constraints_per_env: int = 128  # impl='warp': constraint rows per env
    solver: tuple[int, ...] = ()  # (iterations, ls_iterations) of the Newton solver; () = the model file's 3 / 5
    reward: RewardConfig = RewardConfig()
    randomization: RandomizationConfig = RandomizationConfig()
    noise: ObsNoiseConfig = ObsNoiseConfig()
    termination: TerminationConfig = TerminationConfig()

    @classmethod
    def smoke(cls, **kw) -> EnvConfig:
        return cls(max_episode_steps=100, **kw)

    @classmethod
    def gpu(cls, **kw) -> EnvConfig:
        return cls(impl="warp", **kw)

    @classmethod
    def paper(cls, **kw) -> EnvConfig:
        return cls(impl="warp", **kw)

    def clean(self) -> EnvConfig:
        """This config with domain randomization, training pushes and observation noise off (evaluation)."""
        return dataclasses.replace(self, randomization=dataclasses.replace(self.randomization, enabled=False,
                                                                           push=False),
                                   noise=dataclasses.replace(self.noise, scale=0.0))

    @classmethod
    def preset(cls, name: str, **kw) -> EnvConfig:
        if name not in ("smoke", "gpu", "paper"):
            raise ValueError(f"unknown env preset {name!r} (smoke | gpu | paper)")
        return getattr(cls, name)(**kw)
