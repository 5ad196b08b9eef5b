"""The on-device motion library: one flat pytree of frames (all clips concatenated) plus clip and bin tables;
jit-friendly lookups; the cache file.

Frames are at the control rate (`LibraryMeta.fps`, 50 Hz). Per-frame fields (N frames, B = 14 tracked
bodies in `robot.TRACKED_BODIES` order; float32):
  qpos (N, 36)  root xyz, root quat wxyz, 29 joints
  qvel (N, 35)  root linvel WORLD, root angvel BODY (MuJoCo free-joint convention), 29 joint velocities
  joint_pos, joint_vel (N, 29)      root_pos (N, 3)     root_quat (N, 4) wxyz
  root_linvel_w, root_angvel_w, root_linvel_b, root_angvel_b (N, 3)  (world / root-body frame)
  body_pos (N, B, 3), body_quat (N, B, 4), body_linvel (N, B, 3), body_angvel (N, B, 3)  (world frame)
  frame_clip (N,) int32
Per clip (C): clip_start, clip_length, clip_category (int32, an index into `LibraryMeta.category_names`).
Per bin (B bins): bin_start, bin_length, bin_clip (int32). Bins are cut per clip, so a bin never straddles
two clips: a clip of L frames gives L // bin_frames bins of `bin_frames` frames; a remainder of at least
half a bin becomes one more (shorter) bin, a smaller one is merged into the clip's last bin (so bins hold
between bin_frames/2 and 1.5·bin_frames frames, except clips shorter than half a bin: one bin each).

Cache file (``.npz``): the control-rate qpos only, quantized and delta-coded per column (wrap-around
int arithmetic, so decoding is exact), byte-shuffled and zlib-compressed: root position int32 at
`ROOT_POS_SCALE` (1e-5 m), root quaternion int16 at 1/32767, joints int16 at `JOINT_SCALE` (1e-4 rad; larger
if a joint exceeds ±3.2767 rad). Quantization errors: ≤ 5e-6 m, ≤ 1.6e-5 per quaternion component,
≤ 5e-5 rad. Loading decodes qpos and recomputes FK (`kinematics.host_forward_kinematics`, numpy, no compile)
and the velocities; the derived fields are not stored (they would not compress below the size budget).
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import zlib
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from heracles_jax import robot
from heracles_jax.motion import process, raw
from heracles_jax.motion.validate import MotionFormatError

FORMAT_VERSION = 1
ROOT_POS_SCALE = 1e-5  # m per LSB (int32)
QUAT_SCALE = 1.0 / 32767.0  # per LSB (int16)
JOINT_SCALE = 1e-4  # rad per LSB (int16), the default


@struct.dataclass
class MotionFrame:
    """One frame's fields (or a batch of frames: every field gets the index's leading shape)."""

    qpos: jax.Array
    qvel: jax.Array
    joint_pos: jax.Array
    joint_vel: jax.Array
    root_pos: jax.Array
    root_quat: jax.Array
    root_linvel_w: jax.Array
    root_angvel_w: jax.Array
    root_linvel_b: jax.Array
    root_angvel_b: jax.Array
    body_pos: jax.Array
    body_quat: jax.Array
    body_linvel: jax.Array
    body_angvel: jax.Array
    clip: jax.Array


@struct.dataclass
class MotionLibrary:
    """All frames of all clips, flat (see the module docstring for shapes and frames of reference)."""

    qpos: jax.Array
    qvel: jax.Array
    joint_pos: jax.Array
    joint_vel: jax.Array
    root_pos: jax.Array
    root_quat: jax.Array
    root_linvel_w: jax.Array
    root_angvel_w: jax.Array
    root_linvel_b: jax.Array
    root_angvel_b: jax.Array
    body_pos: jax.Array
    body_quat: jax.Array
    body_linvel: jax.Array
    body_angvel: jax.Array
    frame_clip: jax.Array
    clip_start: jax.Array
    clip_length: jax.Array
    clip_category: jax.Array
    bin_start: jax.Array
    bin_length: jax.Array
    bin_clip: jax.Array

    @property
    def num_frames(self) -> int:
        return self.qpos.shape[0]

    @property
    def num_clips(self) -> int:
        return self.clip_start.shape[0]

    @property
    def num_bins(self) -> int:
        return self.bin_start.shape[0]


@dataclasses.dataclass(frozen=True)
class LibraryMeta:
    """Host-side metadata, kept out of the jitted pytree."""

    clip_names: tuple[str, ...]
    clip_categories: tuple[str, ...]  # category name per clip (= category_names[lib.clip_category[c]])
    category_names: tuple[str, ...]
    clip_sources: tuple[str, ...]  # file each clip came from ("" for generated clips)
    fps: float = process.CONTROL_FPS
    bin_frames: int = 50

    @property
    def num_clips(self) -> int:
        return len(self.clip_names)

    def clip_id(self, name: str) -> int:
        """Index of the clip called `name`."""
        try:
            return self.clip_names.index(name)
        except ValueError:
            raise KeyError(f"no clip named {name!r}") from None


@dataclasses.dataclass(frozen=True)
class Clip:
    """A processed clip on the host: control-rate qpos (T, 36), float64."""

    name: str
    category: str
    source: str
    qpos: np.ndarray


# ---------------------------------------------------------------------------------------------------------
# construction


def make_bins(clip_length: Sequence[int], bin_frames: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(bin_start, bin_length, bin_clip) int32 for clips of the given lengths (rule: module docstring)."""
    if bin_frames < 1:
        raise ValueError(f"bin_frames must be >= 1, got {bin_frames}")
    starts, lengths, clips = [], [], []
    offset = 0
    for c, length in enumerate(int(x) for x in clip_length):
        n_full, rem = divmod(length, bin_frames)
        sizes = [bin_frames] * n_full
        if rem:
            if not sizes or 2 * rem >= bin_frames:
                sizes.append(rem)
            else:
                sizes[-1] += rem
        s = offset
        for size in sizes:
            starts.append(s)
            lengths.append(size)
            clips.append(c)
            s += size
        offset += length
    i32 = lambda a: np.asarray(a, np.int32)  # noqa: E731
    return i32(starts), i32(lengths), i32(clips)


def category_table(categories: Sequence[str]) -> tuple[str, ...]:
    """Category names present, in `raw.CATEGORIES` order, then any others sorted."""
    present = set(categories)
    known = [c for c in raw.CATEGORIES if c in present]
    return tuple(known + sorted(present - set(known)))


def library_from_arrays(
    fields: dict[str, np.ndarray], clip_length: Sequence[int], clip_category: Sequence[int], bin_frames: int
) -> MotionLibrary:
    """Device library from per-frame fields (`process.FRAME_FIELDS`) and the clip table. On CPU the device
    arrays may alias the given (aligned float32) numpy arrays: do not modify them afterwards."""
    clip_length = np.asarray(clip_length, np.int32)
    clip_start = np.concatenate([[0], np.cumsum(clip_length)[:-1]]).astype(np.int32)
    bin_start, bin_length, bin_clip = make_bins(clip_length, bin_frames)
    frame_clip = np.repeat(np.arange(len(clip_length), dtype=np.int32), clip_length)
    # may_alias: on CPU an aligned, contiguous float32 array becomes a device array without a copy
    dev = {
        k: jax.device_put(np.ascontiguousarray(fields[k], np.float32), may_alias=True)
        for k in process.FRAME_FIELDS
    }
    return MotionLibrary(
        **dev,
        frame_clip=jnp.asarray(frame_clip),
        clip_start=jnp.asarray(clip_start),
        clip_length=jnp.asarray(clip_length),
        clip_category=jnp.asarray(np.asarray(clip_category, np.int32)),
        bin_start=jnp.asarray(bin_start),
        bin_length=jnp.asarray(bin_length),
        bin_clip=jnp.asarray(bin_clip),
    )


def library_from_clips(
    clips: Sequence[Clip],
    *,
    fps: float = process.CONTROL_FPS,
    bin_frames: int = 50,
    fk: str = "mjx",
    mj_model: mujoco.MjModel | None = None,
) -> tuple[MotionLibrary, LibraryMeta]:
    """Library (FK by MJX unless ``fk="host"``, velocities by finite differences) and its metadata."""
    if not clips:
        raise ValueError("library_from_clips: no clips")
    qpos = np.concatenate([c.qpos for c in clips]).astype(np.float32)
    lengths = [len(c.qpos) for c in clips]
    fields = process.fields_from_qpos(qpos, lengths, fps=fps, fk=fk, mj_model=mj_model)
    cats = category_table([c.category for c in clips])
    meta = LibraryMeta(
        clip_names=tuple(c.name for c in clips),
        clip_categories=tuple(c.category for c in clips),
        category_names=cats,
        clip_sources=tuple(c.source for c in clips),
        fps=float(fps),
        bin_frames=int(bin_frames),
    )
    lib = library_from_arrays(fields, lengths, [cats.index(c.category) for c in clips], bin_frames)
    return lib, meta


def to_clips(lib: MotionLibrary, meta: LibraryMeta) -> list[Clip]:
    """The library's clips back on the host (qpos float64)."""
    qpos = np.asarray(lib.qpos, np.float64)
    starts, lengths = np.asarray(lib.clip_start), np.asarray(lib.clip_length)
    return [
        Clip(meta.clip_names[c], meta.clip_categories[c], meta.clip_sources[c], qpos[s : s + n])
        for c, (s, n) in enumerate(zip(starts, lengths))
    ]


# ---------------------------------------------------------------------------------------------------------
# jit-friendly lookups


def frame_index(lib: MotionLibrary, clip: jax.Array, t: jax.Array) -> jax.Array:
    """Flat index of frame `t` (int, frames from the clip start, clamped to the clip) of clip `clip`."""
    clip = jnp.asarray(clip, jnp.int32)
    t = jnp.clip(jnp.asarray(t, jnp.int32), 0, lib.clip_length[clip] - 1)
    return lib.clip_start[clip] + t


def get_frame(lib: MotionLibrary, idx: jax.Array) -> MotionFrame:
    """The fields of frame(s) `idx` (any integer shape; every field gets that leading shape)."""
    idx = jnp.asarray(idx, jnp.int32)
    return MotionFrame(**{k: getattr(lib, k)[idx] for k in process.FRAME_FIELDS}, clip=lib.frame_clip[idx])


def clip_last_index(lib: MotionLibrary, idx: jax.Array) -> jax.Array:
    """Flat index of the last frame of the clip that frame `idx` belongs to."""
    c = lib.frame_clip[jnp.asarray(idx, jnp.int32)]
    return lib.clip_start[c] + lib.clip_length[c] - 1


def frames_remaining(lib: MotionLibrary, idx: jax.Array) -> jax.Array:
    """Frames after `idx` until the end of its clip (0 at the last frame)."""
    return clip_last_index(lib, idx) - jnp.asarray(idx, jnp.int32)


def future_window_indices(lib: MotionLibrary, idx: jax.Array, window: int = 10, stride: int = 1) -> jax.Array:
    """Indices idx + stride·k for k = 0 .. window−1 (shape idx.shape + (window,)), clamped at the clip end."""
    idx = jnp.asarray(idx, jnp.int32)
    offs = jnp.arange(window, dtype=jnp.int32) * stride
    return jnp.minimum(idx[..., None] + offs, clip_last_index(lib, idx)[..., None])


def sample_start(
    lib: MotionLibrary, key: jax.Array, bin_probs: jax.Array, shape: tuple[int, ...] = ()
) -> tuple[jax.Array, jax.Array]:
    """(bin, frame_idx): a bin drawn with probabilities `bin_probs` (B,), then a frame uniform inside it."""
    kb, kf = jax.random.split(key)
    logits = jnp.log(jnp.asarray(bin_probs, jnp.float32))
    b = jax.random.categorical(kb, logits, shape=shape).astype(jnp.int32)
    u = jax.random.uniform(kf, shape)
    off = jnp.minimum(jnp.floor(u * lib.bin_length[b]).astype(jnp.int32), lib.bin_length[b] - 1)
    return b, lib.bin_start[b] + off


def bin_of_frame(lib: MotionLibrary, frame_idx: jax.Array) -> jax.Array:
    """The bin (int32, any shape) that holds each library frame index."""
    return jnp.searchsorted(lib.bin_start, jnp.asarray(frame_idx, jnp.int32), side="right").astype(jnp.int32) - 1


def uniform_bin_probs(lib: MotionLibrary) -> jax.Array:
    """Uniform bin probabilities (B,)."""
    return jnp.full((lib.num_bins,), 1.0 / lib.num_bins, jnp.float32)


# ---------------------------------------------------------------------------------------------------------
# cache file


def _encode(q: np.ndarray, dtype) -> np.ndarray:
    """Per-column delta (wrap-around) + byte shuffle + zlib -> uint8 blob."""
    d = np.diff(q.astype(dtype), axis=0, prepend=np.zeros((1, q.shape[1]), dtype))
    planes = d.view(np.uint8).reshape(d.shape + (d.itemsize,))
    return np.frombuffer(
        zlib.compress(np.ascontiguousarray(np.moveaxis(planes, -1, 0)).tobytes(), 6), np.uint8
    )


def _decode_into(out: np.ndarray, blob: np.ndarray, dtype, scale: float) -> None:
    """Inverse of `_encode`, scaled, written into the float32 columns `out` (n, c)."""
    n, c = out.shape
    size = np.dtype(dtype).itemsize
    planes = np.frombuffer(zlib.decompress(memoryview(blob)), np.uint8).reshape(size, n, c)
    d = process.aligned_empty((n, c), dtype)
    d.view(np.uint8).reshape(n, c, size)[...] = planes.transpose(1, 2, 0)
    np.cumsum(d, axis=0, dtype=dtype, out=d)
    np.multiply(d, scale, out=out, casting="unsafe")


def save_library(path: str | pathlib.Path, lib: MotionLibrary, meta: LibraryMeta) -> pathlib.Path:
    """Write the cache file (format: module docstring). Returns the path."""
    p = pathlib.Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    qpos = np.asarray(lib.qpos, np.float64)
    joint_max = float(np.abs(qpos[:, 7:]).max(initial=0.0))
    jscale = max(JOINT_SCALE, joint_max / 32000.0)
    quat = qpos[:, 3:7] / np.linalg.norm(qpos[:, 3:7], axis=1, keepdims=True)
    if np.abs(qpos[:, :3]).max(initial=0.0) / ROOT_POS_SCALE >= 2**31 - 1:
        raise ValueError(f"save_library: root positions beyond ±{(2**31 - 1) * ROOT_POS_SCALE:.0f} m")
    header = dict(
        version=FORMAT_VERSION,
        num_frames=len(qpos),
        clip_names=list(meta.clip_names),
        clip_categories=list(meta.clip_categories),
        category_names=list(meta.category_names),
        clip_sources=list(meta.clip_sources),
        clip_length=[int(x) for x in np.asarray(lib.clip_length)],
        fps=meta.fps,
        bin_frames=meta.bin_frames,
        joint_names=list(robot.JOINT_NAMES),
        root_pos_scale=ROOT_POS_SCALE,
        quat_scale=QUAT_SCALE,
        joint_scale=jscale,
    )
    arrays = {
        raw.CACHE_KEY: np.asarray(FORMAT_VERSION),
        "header": np.frombuffer(json.dumps(header).encode(), np.uint8),
        "root_pos": _encode(np.round(qpos[:, :3] / ROOT_POS_SCALE), np.int32),
        "root_quat": _encode(np.round(quat / QUAT_SCALE), np.int16),
        "joint_pos": _encode(np.round(qpos[:, 7:] / jscale), np.int16),
    }
    tmp = p.with_name(p.name + ".tmp")
    with open(tmp, "wb") as fh:
        np.savez(fh, **arrays)
    tmp.replace(p)
    return p


def read_cache_qpos(path: str | pathlib.Path) -> tuple[np.ndarray, dict]:
    """Decode a cache file: qpos (N, 36) float32 and its header dict."""
    p = pathlib.Path(path)
    try:
        with np.load(p, allow_pickle=False) as z:
            if raw.CACHE_KEY not in z.files:
                raise MotionFormatError(p, "not a heracles motion library cache")
            header = json.loads(z["header"].tobytes().decode())
            if header.get("version") != FORMAT_VERSION:
                raise MotionFormatError(
                    p, f"cache format version {header.get('version')}, expected {FORMAT_VERSION}"
                )
            if tuple(header["joint_names"]) != robot.JOINT_NAMES:
                raise MotionFormatError(p, "cache joint order differs from robot.JOINT_NAMES")
            n = int(header["num_frames"])
            qpos = process.aligned_empty((n, 7 + robot.NUM_JOINTS), np.float32)
            _decode_into(qpos[:, :3], z["root_pos"], np.int32, header["root_pos_scale"])
            _decode_into(qpos[:, 3:7], z["root_quat"], np.int16, header["quat_scale"])
            _decode_into(qpos[:, 7:], z["joint_pos"], np.int16, header["joint_scale"])
    except (OSError, ValueError, KeyError, zlib.error) as e:
        if isinstance(e, MotionFormatError):
            raise
        raise MotionFormatError(p, f"unreadable cache file ({e})") from None
    qpos[:, 3:7] /= np.linalg.norm(qpos[:, 3:7], axis=1, keepdims=True)
    header["clip_category"] = [header["category_names"].index(c) for c in header["clip_categories"]]
    if sum(header["clip_length"]) != n:
        raise MotionFormatError(p, "clip lengths do not add up to the frame count")
    return qpos, header


def load_library(
    path: str | pathlib.Path, *, bin_frames: int | None = None, mj_model: mujoco.MjModel | None = None
) -> tuple[MotionLibrary, LibraryMeta]:
    """Load a cache file: decode qpos, recompute FK and velocities on the host, put it on the device."""
    qpos, h = read_cache_qpos(path)
    bf = int(h["bin_frames"] if bin_frames is None else bin_frames)
    fields = process.fields_from_qpos(qpos, h["clip_length"], fps=h["fps"], fk="host", mj_model=mj_model)
    meta = LibraryMeta(
        clip_names=tuple(h["clip_names"]),
        clip_categories=tuple(h["clip_categories"]),
        category_names=tuple(h["category_names"]),
        clip_sources=tuple(h["clip_sources"]),
        fps=float(h["fps"]),
        bin_frames=bf,
    )
    return library_from_arrays(fields, h["clip_length"], h["clip_category"], bf), meta
