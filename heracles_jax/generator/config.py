"""Configuration of the flow-matching generator: one frozen dataclass per part, composed into
`GeneratorConfig`, with the named presets `smoke` (CPU tests), `small` (shipping, CPU replanning),
`gpu` (one H100) and `paper` (Tab. 2 sizes).

All configs are frozen and hashable, so a `GeneratorConfig` can be a static argument of `jax.jit`.
`to_dict` / `from_dict` round-trip through JSON (the resolved config written beside each checkpoint).
"""

from __future__ import annotations

import dataclasses
import json
from typing import Any

STATE_DIMS = (38, 35)


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """AdaLN (DiT-style) transformer over the K keyframe tokens.

    `mlp_ratio` is the hidden width of each block's MLP relative to `width`. The paper gives only
    6 blocks / 4 heads / width 512 and 22.9 M parameters; with `mlp_ratio = 2` this architecture has
    23.3 M (38-D state), the closest simple choice (ratio 4 gives 29.6 M).
    """

    width: int = 128
    depth: int = 4
    heads: int = 4
    mlp_ratio: float = 2.0
    time_freq_dim: int = 256  # sinusoidal timestep features before the timestep MLP
    time_scale: float = 1000.0  # t in [0, 1] is multiplied by this before the sinusoidal embedding
    # Extension (issue #12 (a)), not in the paper: append the time to the target, log(l / H), to the
    # condition, c = [p~, m, log(l / H)]. Training pairs a start with the reference l in [H, l_max] frames
    # later (log-uniform), so without it one (p, m) stands for many l and the model averages over them
    # (the plan covers only part of the way to an m that is H frames away). At inference l is the
    # lookahead used to pick the target frame (flow.replan's `lookahead`, default H). Off (False) in
    # configs saved before the flag existed, so old checkpoints load and behave as before.
    cond_time: bool = False

    def __post_init__(self) -> None:
        if self.width <= 0 or self.depth <= 0 or self.heads <= 0:
            raise ValueError(f"ModelConfig: width, depth, heads must be positive; got {self}")
        if self.width % self.heads:
            raise ValueError(f"ModelConfig: width {self.width} is not divisible by heads {self.heads}")
        if self.time_freq_dim % 2:
            raise ValueError(f"ModelConfig: time_freq_dim must be even; got {self.time_freq_dim}")


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """Training tuples (Eq. 19), noisy-state augmentation (Eq. 20) and kinematic weights (Eq. 21).

    Segment starts every `stride` frames of each clip; `lengths_per_start` segment lengths
    l ~ exp(U(log H, log l_max)) are drawn per start (l_max = `max_segment_s`, in seconds, capped by what
    is left of the clip). Noise sigmas are per channel group: joints (rad), root position (m), root
    orientation (rad, a random rotation vector applied in the body frame); the root ones are smaller.
    The paper gives no values. The sampler draws from the learned posterior, whose spread given a clean
    state is about these sigmas: 0.05 rad on the joints made plans from an exact on-reference state
    visibly noisier (toy corpus: keyframe error 0.050 vs 0.027 rad at 0.02), hence 0.02.
    """

    stride: int = 5
    lengths_per_start: int = 2
    max_segment_s: float = 2.0
    val_fraction: float = 0.1
    noisy_state: bool = True
    sigma_joint: float = 0.02
    sigma_root_pos: float = 0.005
    sigma_root_rot: float = 0.01
    kin_weighting: bool = True
    fd_delta: float = 5e-3  # central finite-difference step (rad / m / Rot6D units)
    weight_min: float = 0.1  # clamp after the unit-mean normalization
    # Floors of the normalization standard deviations (raw units). A channel that barely varies in the
    # training data (tilt while standing, height) would otherwise blow up in normalized units as soon as
    # a state leaves the training distribution (a fall): the condition floor bounds that amplification.
    min_std_cond: float = 0.05
    min_std_res: float = 0.005

    def __post_init__(self) -> None:
        if self.stride <= 0 or self.lengths_per_start <= 0:
            raise ValueError(f"DataConfig: stride and lengths_per_start must be positive; got {self}")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(f"DataConfig.val_fraction must be in [0, 1); got {self.val_fraction}")
        if min(self.sigma_joint, self.sigma_root_pos, self.sigma_root_rot) < 0:
            raise ValueError(f"DataConfig: noise sigmas must be >= 0; got {self}")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """AdamW with cosine decay (Tab. 2: betas (0.9, 0.999), lr 1e-4, weight decay 1e-4, batch 256).

    Length: `steps` when > 0, else `epochs` passes over the training tuples (epoch = N / batch steps).
    """

    lr: float = 1e-4
    b1: float = 0.9
    b2: float = 0.999
    weight_decay: float = 1e-4
    warmup_steps: int = 0
    batch_size: int = 256
    epochs: float = 4000.0
    steps: int = 0
    log_every: int = 100
    ckpt_every: int = 0  # 0: only at the end
    val_batches: int = 4
    grad_clip: float = 1.0  # global-norm clip (0 disables)
    seed: int = 0

    def __post_init__(self) -> None:
        if self.batch_size <= 0 or self.log_every <= 0:
            raise ValueError(f"TrainConfig: batch_size and log_every must be positive; got {self}")
        if self.steps < 0 or self.epochs < 0 or self.ckpt_every < 0:
            raise ValueError(f"TrainConfig: steps, epochs and ckpt_every must be >= 0; got {self}")


@dataclasses.dataclass(frozen=True)
class SamplerConfig:
    """Inference (Eq. 8-10): directional warm start at t_start, `steps` Euler steps to 0, first-token
    inpainting. Ablations: `warm_start=False` starts from pure Gaussian noise at t = 1; `inpaint=False`
    leaves the first token free. `noise_scale` multiplies the Gaussian draws (0: deterministic: x starts at
    (1 - t_start) * prior, the inpainted token at (1 - t) * r0, so the key is ignored).
    `fixed_noise` (plan-to-plan consistency, issue #12 (e)): the closed loop draws one noise sample per
    episode (the key of the episode seed, not folded with the step), so consecutive replans share eps;
    the default (False) draws fresh noise at every replan, as in the paper."""

    steps: int = 5
    t_start: float = 0.9
    warm_start: bool = True
    inpaint: bool = True
    noise_scale: float = 1.0
    fixed_noise: bool = False

    def __post_init__(self) -> None:
        if self.noise_scale < 0:
            raise ValueError(f"SamplerConfig.noise_scale must be >= 0; got {self.noise_scale}")
        if self.steps <= 0:
            raise ValueError(f"SamplerConfig.steps must be positive; got {self.steps}")
        if not 0.0 < self.t_start <= 1.0:
            raise ValueError(f"SamplerConfig.t_start must be in (0, 1]; got {self.t_start}")


@dataclasses.dataclass(frozen=True)
class GeneratorConfig:
    """Everything the generator needs, from dataset construction to replanning.

    Keyframe k (k = 0..K-1) lies at time k * horizon / (K - 1) after the current state, so keyframe 0 is
    the current state (inpainted) and keyframe K-1 the end of the 0.2 s horizon; the densified buffer has
    horizon_frames + 1 frames at 1 / fps spacing, frame 0 being the current state.
    """

    name: str = "small"
    state_dim: int = 38
    num_keyframes: int = 8
    horizon_frames: int = 10
    fps: float = 50.0
    model: ModelConfig = ModelConfig()
    data: DataConfig = DataConfig()
    train: TrainConfig = TrainConfig()
    sampler: SamplerConfig = SamplerConfig()

    def __post_init__(self) -> None:
        if self.state_dim not in STATE_DIMS:
            raise ValueError(f"GeneratorConfig.state_dim must be one of {STATE_DIMS}; got {self.state_dim}")
        if self.num_keyframes < 2 or self.horizon_frames < 1 or self.fps <= 0:
            raise ValueError(
                f"GeneratorConfig: need num_keyframes >= 2, horizon_frames >= 1, fps > 0; got "
                f"K={self.num_keyframes}, H={self.horizon_frames}, fps={self.fps}"
            )

    @property
    def horizon_s(self) -> float:
        """Planning horizon in seconds (H / fps; 0.2 s in the paper)."""
        return self.horizon_frames / self.fps

    @property
    def cond_dim(self) -> int:
        """Condition c = [p~_t, m_t] (two state vectors), plus log(l / H) with `model.cond_time`."""
        return 2 * self.state_dim + int(self.model.cond_time)

    def replace(self, **kw: Any) -> GeneratorConfig:
        return dataclasses.replace(self, **kw)

    # ---------------------------------------------------------------------------------------------------
    # presets

    @classmethod
    def smoke(cls, state_dim: int = 38) -> GeneratorConfig:
        """Tiny model and short run for CPU tests (seconds)."""
        return cls(
            name="smoke", state_dim=state_dim,
            model=ModelConfig(width=32, depth=2, heads=2, mlp_ratio=2.0, time_freq_dim=32),
            data=DataConfig(stride=4, lengths_per_start=2, max_segment_s=1.0),
            train=TrainConfig(lr=1e-3, batch_size=64, steps=400, log_every=50, warmup_steps=20),
        )

    @classmethod
    def small(cls, state_dim: int = 38) -> GeneratorConfig:
        """Shipping CPU model: ~1 M parameters (full checkpoint with AdamW moments well under 16 MiB),
        batch-1 replanning in a few ms on a CPU. The default schedule (600 steps of 256, lr 1e-3: the
        paper's 1e-4 is meant for 4000 epochs) trains in about 1-2 minutes on a 2-core CPU; pass
        --steps / --epochs for a longer run (e.g. on a GPU)."""
        return cls(
            name="small", state_dim=state_dim,
            model=ModelConfig(width=128, depth=4, heads=4, mlp_ratio=2.0, time_freq_dim=128),
            train=TrainConfig(lr=1e-3, batch_size=256, steps=600, log_every=50, warmup_steps=50,
                              ckpt_every=200),
        )

    @classmethod
    def gpu(cls, state_dim: int = 38) -> GeneratorConfig:
        """One H100: width 256, 6 blocks, paper optimizer settings."""
        return cls(
            name="gpu", state_dim=state_dim,
            model=ModelConfig(width=256, depth=6, heads=4, mlp_ratio=4.0, time_freq_dim=256),
            data=DataConfig(stride=2, lengths_per_start=4),
            train=TrainConfig(lr=1e-4, batch_size=256, epochs=400.0, log_every=500, ckpt_every=20000),
        )

    @classmethod
    def paper(cls, state_dim: int = 38) -> GeneratorConfig:
        """Tab. 2: 6 blocks / 4 heads / width 512, AdamW lr 1e-4 cosine, wd 1e-4, batch 256, 4000 epochs."""
        return cls(
            name="paper", state_dim=state_dim,
            model=ModelConfig(width=512, depth=6, heads=4, mlp_ratio=2.0, time_freq_dim=256),
            data=DataConfig(stride=2, lengths_per_start=4),
            train=TrainConfig(lr=1e-4, batch_size=256, epochs=4000.0, log_every=1000, ckpt_every=50000),
        )

    @classmethod
    def preset(cls, name: str, state_dim: int = 38) -> GeneratorConfig:
        if name not in PRESETS:
            raise ValueError(f"unknown generator preset {name!r}; choose one of {PRESETS}")
        return getattr(cls, name)(state_dim)

    # ---------------------------------------------------------------------------------------------------
    # JSON

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> GeneratorConfig:
        parts = {"model": ModelConfig, "data": DataConfig, "train": TrainConfig, "sampler": SamplerConfig}
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"GeneratorConfig.from_dict: unknown keys {sorted(unknown)}")
        kw = {k: (parts[k](**v) if k in parts else v) for k, v in d.items()}
        return cls(**kw)


PRESETS = ("smoke", "small", "gpu", "paper")
