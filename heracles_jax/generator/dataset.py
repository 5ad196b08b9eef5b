"""Training tuples for the flow-matching generator (Eq. 19-20).

Construction (host, numpy, once): for every clip, segment starts every `stride` frames; per start,
`lengths_per_start` segment lengths l ~ exp(U(log H, log l_max)) (H = horizon frames; l_max capped by what
is left of the clip, so every tuple lies inside one clip). Keyframe k is the motion at start + k*H/(K-1)
frames (fractional times: linear interpolation for joints and root position, slerp for the root
orientation); the condition's reference frame is the motion at start + l (also fractional, so l is a
continuous log-uniform variable). Stored in WORLD coordinates, with the Eq. 21 weights.

Batches (device, jit): the start state is perturbed (Eq. 20: joints, root position, and the root
orientation by a small body-frame rotation; the reference stays clean), every pose is expressed in the
canonical frame of the PERTURBED start (state.py), the residual target is r_k = s_k - p~ with r_0 := 0
(keyframe 0 is the perturbed start itself, which is what inpainting pins at inference), and the
condition is c = [p~, m] (+ log(l / H) with `model.cond_time`, see `time_feature`). Everything is
normalized with per-channel statistics: condition channels (2D,),
residual channels per keyframe and dimension (K, D). Standard deviations are floored (`min_std_cond`,
`min_std_res`) so that channels nearly constant in the corpus do not amplify out-of-distribution states;
constant channels (start x, y; the zero residual of keyframe 0) stay exactly 0 in normalized units.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from heracles_jax import robot
from heracles_jax import rotations as rot
from heracles_jax.generator import state as st
from heracles_jax.generator.config import GeneratorConfig

# ----------------------------------------------------------------------------------------------------------
# motion input


@dataclasses.dataclass(frozen=True)
class MotionArrays:
    """Host view of a motion corpus: flat frames plus clip boundaries (the MotionLibrary layout).

    root_pos (F, 3), root_quat (F, 4) wxyz, joint_pos (F, 29); clip_start, clip_length (C,).
    """

    root_pos: np.ndarray
    root_quat: np.ndarray
    joint_pos: np.ndarray
    clip_start: np.ndarray
    clip_length: np.ndarray
    fps: float = 50.0
    clip_names: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        f = self.root_pos.shape[0]
        if self.root_pos.shape != (f, 3) or self.root_quat.shape != (f, 4):
            raise ValueError(
                f"MotionArrays: root_pos {self.root_pos.shape} / root_quat {self.root_quat.shape} must be "
                f"(F, 3) / (F, 4)"
            )
        if self.joint_pos.shape != (f, robot.NUM_JOINTS):
            raise ValueError(
                f"MotionArrays: joint_pos has shape {self.joint_pos.shape}, expected "
                f"({f}, {robot.NUM_JOINTS})"
            )
        if self.clip_start.shape != self.clip_length.shape:
            raise ValueError("MotionArrays: clip_start and clip_length differ in shape")
        if np.any(self.clip_start + self.clip_length > f) or np.any(self.clip_length <= 0):
            raise ValueError("MotionArrays: clip boundaries outside the frame arrays")
        for name in ("root_pos", "root_quat", "joint_pos"):
            if not np.all(np.isfinite(getattr(self, name))):
                raise ValueError(f"MotionArrays: {name} contains NaN or inf")

    @property
    def num_clips(self) -> int:
        return int(self.clip_start.shape[0])

    @classmethod
    def from_library(cls, lib: Any, meta: Any = None, fps: float | None = None) -> MotionArrays:
        """From a heracles_jax.motion MotionLibrary (+ optional LibraryMeta for names and fps)."""
        if fps is None:
            fps = getattr(lib, "fps", None) or getattr(meta, "fps", None) or 50.0
        names = tuple(getattr(meta, "clip_names", ()) or ())
        f32 = lambda a: np.asarray(a, dtype=np.float32)  # noqa: E731
        return cls(
            root_pos=f32(lib.root_pos), root_quat=f32(lib.root_quat), joint_pos=f32(lib.joint_pos),
            clip_start=np.asarray(lib.clip_start, dtype=np.int64),
            clip_length=np.asarray(lib.clip_length, dtype=np.int64), fps=float(np.asarray(fps)),
            clip_names=names,
        )


def sample_motion(m: MotionArrays, clip: np.ndarray, t: np.ndarray) -> dict[str, np.ndarray]:
    """Pose of `clip` at fractional local frame `t` (broadcast shapes; t clipped to the clip)."""
    clip = np.asarray(clip)
    t = np.asarray(t, dtype=np.float64)
    clip, t = np.broadcast_arrays(clip, t)
    length = m.clip_length[clip]
    t = np.clip(t, 0.0, length - 1)
    i0 = np.floor(t).astype(np.int64)
    i0 = np.minimum(i0, length - 1)
    i1 = np.minimum(i0 + 1, length - 1)
    a = (t - i0).astype(np.float32)
    g0, g1 = m.clip_start[clip] + i0, m.clip_start[clip] + i1
    lerp = lambda x: x[g0] * (1 - a[..., None]) + x[g1] * a[..., None]  # noqa: E731
    q = rot.slerp(m.root_quat[g0], m.root_quat[g1], a).astype(np.float32)
    return dict(root_pos=lerp(m.root_pos), root_quat=q, joint_pos=lerp(m.joint_pos))


# ----------------------------------------------------------------------------------------------------------
# construction


def sample_segment_lengths(rng: np.random.Generator, lo: float, hi: np.ndarray | float,
                           size: int | tuple[int, ...] | None = None) -> np.ndarray:
    """l ~ exp(U(log lo, log hi)) (Eq. 19); `hi` may be an array (per-start cap, hi >= lo)."""
    hi = np.asarray(hi, dtype=np.float64)
    if np.any(hi < lo):
        raise ValueError(f"segment length cap {hi.min()} below the horizon {lo}")
    u = rng.uniform(size=size if size is not None else hi.shape)
    return np.exp(np.log(lo) + u * (np.log(hi) - np.log(lo)))


def split_clips(num_clips: int, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(train clip ids, validation clip ids): a seeded permutation; at least one validation clip when
    val_fraction > 0 and there are >= 2 clips."""
    if num_clips <= 0:
        raise ValueError("split_clips: no clips")
    perm = np.random.default_rng(seed).permutation(num_clips)
    n_val = 0 if (val_fraction <= 0 or num_clips < 2) else max(1, round(val_fraction * num_clips))
    n_val = min(n_val, num_clips - 1)
    return np.sort(perm[n_val:]), np.sort(perm[:n_val])


def keyframe_offsets(cfg: GeneratorConfig) -> np.ndarray:
    """Keyframe times in frames after the start: k * H / (K - 1), k = 0..K-1."""
    return np.arange(cfg.num_keyframes) * cfg.horizon_frames / (cfg.num_keyframes - 1)


def build_tuples(m: MotionArrays, clips: Sequence[int], cfg: GeneratorConfig,
                 rng: np.random.Generator) -> dict[str, np.ndarray]:
    """World-frame tuples (host numpy): start_*, key_* (N, K, ...), end_*, plus seg_len, clip, start."""
    h = cfg.horizon_frames
    lmax = cfg.data.max_segment_s * m.fps
    if lmax < h:
        raise ValueError(f"max_segment_s * fps = {lmax} frames is shorter than the horizon {h}")
    clip_ids, starts, lens = [], [], []
    for c in clips:
        length = int(m.clip_length[c])
        if length - 1 < h:  # the keyframes must fit inside the clip
            continue
        s = np.arange(0, length - 1 - h + 1, cfg.data.stride, dtype=np.float64)
        s = np.repeat(s, cfg.data.lengths_per_start)
        cap = np.minimum(lmax, length - 1 - s)
        lens.append(sample_segment_lengths(rng, float(h), cap))
        starts.append(s)
        clip_ids.append(np.full(s.shape, c, dtype=np.int64))
    if not starts:
        raise ValueError(
            f"no clip is long enough for a {h}-frame horizon (clip lengths {m.clip_length[list(clips)]})"
        )
    clip = np.concatenate(clip_ids)
    start = np.concatenate(starts)
    seg = np.concatenate(lens)
    p0 = sample_motion(m, clip, start)
    kf = sample_motion(m, clip[:, None], start[:, None] + keyframe_offsets(cfg)[None])
    end = sample_motion(m, clip, start + seg)
    out = {f"start_{k}": v for k, v in p0.items()}
    out.update({f"key_{k}": v for k, v in kf.items()})
    out.update({f"end_{k}": v for k, v in end.items()})
    out.update(seg_len=seg, clip=clip, start=start)
    return out


@struct.dataclass
class GeneratorData:
    """Device-side training tuples (leading axis N): world poses, kinematic weights (N, K, D) and the
    segment length l in frames (N,) (the time to the target, read with `model.cond_time`)."""

    start: st.RobotState
    keys: st.RobotState
    end: st.RobotState
    weights: jax.Array
    seg_len: jax.Array

    @property
    def size(self) -> int:
        return int(self.weights.shape[0])


def _state_of(t: dict[str, np.ndarray], prefix: str) -> st.RobotState:
    return st.RobotState(root_pos=jnp.asarray(t[f"{prefix}_root_pos"]),
                         root_quat=jnp.asarray(t[f"{prefix}_root_quat"]),
                         joint_pos=jnp.asarray(t[f"{prefix}_joint_pos"]))


def canonical_keyframe_states(tuples: dict[str, np.ndarray], state_dim: int) -> np.ndarray:
    """Keyframe states (N, K, D) in the canonical frame of the CLEAN start: the poses at which the
    Eq. 21 weights are evaluated."""
    return np.asarray(_canonical_keys(_state_of(tuples, "start"), _state_of(tuples, "key"), state_dim),
                      dtype=np.float32)


@functools.partial(jax.jit, static_argnums=2)
def _canonical_keys(start: st.RobotState, keys: st.RobotState, state_dim: int) -> jax.Array:
    origin, heading = st.canonical_frame(start.root_pos, start.root_quat)
    return st.encode(keys, origin[:, None], heading[:, None], state_dim)


def to_device(tuples: dict[str, np.ndarray], weights: np.ndarray) -> GeneratorData:
    return GeneratorData(start=_state_of(tuples, "start"), keys=_state_of(tuples, "key"),
                         end=_state_of(tuples, "end"), weights=jnp.asarray(weights, dtype=jnp.float32),
                         seg_len=jnp.asarray(tuples["seg_len"], dtype=jnp.float32))


def time_feature(seg_len: Any, cfg: GeneratorConfig) -> jax.Array:
    """The condition's time-to-target channel (`model.cond_time`): log(l / H), l in frames (clamped to
    >= 1 frame). 0 at l = H (the replanning default), log(l_max / H) at the longest training segment."""
    ell = jnp.maximum(jnp.asarray(seg_len, jnp.float32), 1.0)
    return jnp.log(ell / cfg.horizon_frames)


def condition(p: jax.Array, m: jax.Array, seg_len: Any, cfg: GeneratorConfig) -> jax.Array:
    """Raw condition (..., C): [p, m], plus `time_feature(seg_len)` when cfg.model.cond_time."""
    parts = [p, m]
    if cfg.model.cond_time:
        parts.append(jnp.broadcast_to(time_feature(seg_len, cfg), p.shape[:-1])[..., None])
    return jnp.concatenate(parts, axis=-1)


# ----------------------------------------------------------------------------------------------------------
# batches


@struct.dataclass
class NormStats:
    """Per-channel normalization: condition (2D,), residual (K, D). Saved with the model."""

    cond_mean: jax.Array
    cond_std: jax.Array
    res_mean: jax.Array
    res_std: jax.Array

    @classmethod
    def identity(cls, cfg: GeneratorConfig) -> NormStats:
        c, k, d = cfg.cond_dim, cfg.num_keyframes, cfg.state_dim
        return cls(jnp.zeros((c,)), jnp.ones((c,)), jnp.zeros((k, d)), jnp.ones((k, d)))

    def norm_cond(self, c: jax.Array) -> jax.Array:
        return (c - self.cond_mean) / self.cond_std

    def norm_res(self, r: jax.Array) -> jax.Array:
        return (r - self.res_mean) / self.res_std

    def denorm_res(self, x: jax.Array) -> jax.Array:
        return x * self.res_std + self.res_mean


def perturb_start(s: st.RobotState, key: jax.Array, cfg: GeneratorConfig) -> st.RobotState:
    """Eq. 20: channel-wise Gaussian noise on the start state only (identity when noisy_state is off)."""
    d = cfg.data
    if not d.noisy_state:
        return s
    kj, kp, kr = jax.random.split(key, 3)
    jp = s.joint_pos + d.sigma_joint * jax.random.normal(kj, s.joint_pos.shape)
    pos = s.root_pos + d.sigma_root_pos * jax.random.normal(kp, s.root_pos.shape)
    dq = rot.rotvec_to_quat(d.sigma_root_rot * jax.random.normal(kr, s.root_pos.shape))
    return st.RobotState(root_pos=pos, root_quat=rot.quat_normalize(rot.quat_mul(s.root_quat, dq)),
                         joint_pos=jp)


def make_pairs(batch: GeneratorData, key: jax.Array, cfg: GeneratorConfig) -> tuple[jax.Array, jax.Array]:
    """Raw (un-normalized) condition (B, C) and residual target (B, K, D) of a batch of tuples."""
    p_raw = perturb_start(batch.start, key, cfg)
    origin, heading = st.canonical_frame(p_raw.root_pos, p_raw.root_quat)
    p = st.encode(p_raw, origin, heading, cfg.state_dim)
    keys = st.encode(batch.keys, origin[:, None], heading[:, None], cfg.state_dim)
    m = st.encode(batch.end, origin, heading, cfg.state_dim)
    res = (keys - p[:, None]).at[:, 0].set(0.0)
    return condition(p, m, batch.seg_len, cfg), res


_pairs_jit = jax.jit(make_pairs, static_argnames=("cfg",))


def take(data: GeneratorData, idx: jax.Array) -> GeneratorData:
    return jax.tree_util.tree_map(lambda a: a[idx], data)


def compute_stats(data: GeneratorData, key: jax.Array, cfg: GeneratorConfig,
                  chunk: int = 4096) -> NormStats:
    """Per-channel mean / std over one (noise-augmented, as in training) pass of the tuples."""
    fn = functools.partial(_pairs_jit, cfg=cfg)
    n = data.size
    s1c = s2c = s1r = s2r = 0.0
    for i, lo in enumerate(range(0, n, chunk)):
        b = take(data, jnp.arange(lo, min(lo + chunk, n)))
        c, r = fn(b, jax.random.fold_in(key, i))
        c, r = np.asarray(c, np.float64), np.asarray(r, np.float64)
        s1c, s2c = s1c + c.sum(0), s2c + (c * c).sum(0)
        s1r, s2r = s1r + r.sum(0), s2r + (r * r).sum(0)

    def ms(s1, s2, floor):
        mean = s1 / n
        std = np.sqrt(np.maximum(s2 / n - mean * mean, 0.0))
        mean = np.where(std < 1e-6, np.round(mean, 6), mean)  # constant channels: exact constants (0)
        return jnp.asarray(mean, jnp.float32), jnp.asarray(np.maximum(std, floor), jnp.float32)

    cm, cs = ms(s1c, s2c, cfg.data.min_std_cond)
    rm, rs = ms(s1r, s2r, cfg.data.min_std_res)
    rm = rm.at[0].set(0.0)  # the residual of keyframe 0 is identically 0
    return NormStats(cond_mean=cm, cond_std=cs, res_mean=rm, res_std=rs)


def make_batch(data: GeneratorData, idx: jax.Array, key: jax.Array, cfg: GeneratorConfig,
               stats: NormStats) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Normalized (x0 (B, K, D), cond (B, 2D), weights (B, K, D)) for the tuples `idx` (jit-able)."""
    b = take(data, idx)
    c, r = make_pairs(b, key, cfg)
    return stats.norm_res(r), stats.norm_cond(c), b.weights


# ----------------------------------------------------------------------------------------------------------
# all together


@dataclasses.dataclass(frozen=True)
class DatasetInfo:
    num_train: int
    num_val: int
    train_clips: tuple[int, ...]
    val_clips: tuple[int, ...]
    weights_cache: str | None


def build_dataset(m: MotionArrays, cfg: GeneratorConfig, seed: int = 0, cache_dir: Any = None,
                  progress: bool = False) -> tuple[GeneratorData, GeneratorData | None, DatasetInfo]:
    """Train / validation tuples split by clip, with their Eq. 21 weights (cached, see weights.py)."""
    from heracles_jax.generator import weights as wmod

    if abs(m.fps - cfg.fps) > 1e-6:
        raise ValueError(f"motion corpus is at {m.fps} Hz but the generator config expects {cfg.fps} Hz")
    train_ids, val_ids = split_clips(m.num_clips, cfg.data.val_fraction, seed)
    rng = np.random.default_rng(seed)
    tuples = [build_tuples(m, train_ids, cfg, rng)]
    if len(val_ids):
        try:
            tuples.append(build_tuples(m, val_ids, cfg, rng))
        except ValueError:  # validation clips too short for one horizon: no validation set
            pass
    path = None
    if cfg.data.kin_weighting:
        raws = []
        for t in tuples:
            x = canonical_keyframe_states(t, cfg.state_dim)
            w, path = wmod.cached_raw_weights(x, cfg, cache_dir=cache_dir, progress=progress)
            raws.append(w)
        means = wmod.weight_means(raws[0])  # unit mean over the TRAINING poses, applied to both splits
        ws = [wmod.normalize_weights(r, means, cfg.data.weight_min) for r in raws]
    else:
        ws = [np.ones((t["clip"].shape[0], cfg.num_keyframes, cfg.state_dim), np.float32) for t in tuples]
    train = to_device(tuples[0], ws[0])
    val = to_device(tuples[1], ws[1]) if len(tuples) > 1 else None
    info = DatasetInfo(
        num_train=train.size, num_val=0 if val is None else val.size,
        train_clips=tuple(int(i) for i in train_ids), val_clips=tuple(int(i) for i in val_ids),
        weights_cache=path,
    )
    return train, val, info


def epoch_steps(num_tuples: int, batch_size: int) -> int:
    return max(1, math.ceil(num_tuples / batch_size))


def toy_motion(num_clips: int = 4, seconds: float = 8.0, fps: float = 50.0, seed: int = 0) -> MotionArrays:
    """A smooth toy corpus for tests and benchmarks: per clip, joints = default pose + sinusoids
    (0.1-0.5 rad, 0.2-0.8 Hz), the root walks at 0.2-0.8 m/s while turning slowly, with a small height and
    pitch oscillation. (The project's synthetic default corpus is heracles_jax.motion.default_library.)"""
    rng = np.random.default_rng(seed)
    n = int(round(seconds * fps))
    t = np.arange(n) / fps
    default = robot.joint_arrays()["default_joint_pos"]
    pos, quat, joints = [], [], []
    for _ in range(num_clips):
        amp = rng.uniform(0.1, 0.5, robot.NUM_JOINTS)
        freq = rng.uniform(0.2, 0.8, robot.NUM_JOINTS)
        phase = rng.uniform(0, 2 * np.pi, robot.NUM_JOINTS)
        joints.append(default + amp * np.sin(2 * np.pi * freq * t[:, None] + phase))
        speed, yaw_rate, yaw0 = rng.uniform(0.2, 0.8), rng.uniform(-0.4, 0.4), rng.uniform(-np.pi, np.pi)
        yaw = yaw0 + yaw_rate * t
        xy = np.cumsum(speed / fps * np.stack([np.cos(yaw), np.sin(yaw)], -1), axis=0) + rng.normal(0, 1, 2)
        z = 0.75 + 0.03 * np.sin(2 * np.pi * rng.uniform(0.5, 1.5) * t)
        pos.append(np.concatenate([xy, z[:, None]], -1))
        pitch = 0.1 * np.sin(2 * np.pi * rng.uniform(0.2, 0.6) * t)
        q_yaw = rot.quat_from_axis_angle(np.array([0.0, 0.0, 1.0]), yaw)
        q_pitch = rot.quat_from_axis_angle(np.array([0.0, 1.0, 0.0]), pitch)
        quat.append(rot.quat_mul(q_yaw, q_pitch))
    f32 = lambda x: np.concatenate(x).astype(np.float32)  # noqa: E731
    return MotionArrays(root_pos=f32(pos), root_quat=f32(quat), joint_pos=f32(joints),
                        clip_start=np.arange(num_clips, dtype=np.int64) * n,
                        clip_length=np.full(num_clips, n, dtype=np.int64), fps=fps,
                        clip_names=tuple(f"toy_{i}" for i in range(num_clips)))
