"""Flow-matching trajectory generator (spec §7): dataset (Eq. 19-20), kinematic weights (Eq. 21), AdaLN
transformer velocity field, loss (Eq. 7), sampler with warm start and inpainting (Eq. 8-10), densification
into the tracker's reference frames, and the closed-loop `replan`.

    params, stats, cfg = load_generator("runs/generator_small_38")
    plan = replan(params, stats, cfg, RobotState(root_pos, root_quat, joint_pos), ref_frame, key)
    plan.frames  # RefFrames, horizon_frames + 1 frames at 50 Hz, frame 0 = the current state
"""

from heracles_jax.generator.config import (
    PRESETS,
    DataConfig,
    GeneratorConfig,
    ModelConfig,
    SamplerConfig,
    TrainConfig,
)
from heracles_jax.generator.dataset import GeneratorData, MotionArrays, NormStats, build_dataset, toy_motion
from heracles_jax.generator.densify import Keyframes, RefFrames, densify
from heracles_jax.generator.flow import (
    Plan,
    flow_matching_loss,
    frame_times,
    keyframe_times,
    plan_one,
    replan,
    replan_batch,
    sample,
)
from heracles_jax.generator.io import load_generator, save_generator
from heracles_jax.generator.state import RobotState, canonical_frame, decode, encode, heading_yaw
from heracles_jax.generator.transformer import VelocityTransformer, init_params, make_model, param_count

__all__ = [
    "PRESETS",
    "DataConfig",
    "GeneratorConfig",
    "GeneratorData",
    "Keyframes",
    "ModelConfig",
    "MotionArrays",
    "NormStats",
    "Plan",
    "RefFrames",
    "RobotState",
    "SamplerConfig",
    "TrainConfig",
    "VelocityTransformer",
    "build_dataset",
    "canonical_frame",
    "decode",
    "densify",
    "encode",
    "flow_matching_loss",
    "frame_times",
    "heading_yaw",
    "init_params",
    "keyframe_times",
    "load_generator",
    "make_model",
    "param_count",
    "plan_one",
    "replan",
    "replan_batch",
    "sample",
    "save_generator",
    "toy_motion",
]
