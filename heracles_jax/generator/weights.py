"""Kinematics-aware loss weights (Eq. 21).

w_d(x) = sum_b || (p_b(x + delta e_d) - p_b(x - delta e_d)) / (2 delta) ||^2 over the tracked bodies
(robot.TRACKED_BODIES), i.e. the diagonal of J^T J at the pose x, by central finite differences through
`mjx.kinematics` (vmapped over poses x dimensions). x is a generator state vector in the canonical frame.

Rot6D channels: the perturbed 6-D vector is re-orthonormalized by Gram-Schmidt (rotations.rot6d_to_mat,
then to the free-joint quaternion) before the kinematics, so w_d is the sensitivity of the body positions
to that Rot6D coordinate along the projection onto SO(3). Root-position channels give w = 14 (every body
translates with the root). A joint that moves no tracked body ORIGIN (e.g. the ankle roll and wrist yaw
joints, whose child link origins lie on their own axes) has w = 0 at every pose.

Normalization (after caching the raw weights): each dimension is divided by its mean over all training
poses and keyframes (unit mean per dimension); dimensions whose mean is zero get weight 1; then the
weights are clamped below at `weight_min`.

Cache: raw weights in data_cache/generator_weights/<sha1>.npz, keyed by the poses, state_dim, delta, the
MJCF text and the tracked body list.
"""

from __future__ import annotations

import functools
import hashlib
import os
import pathlib
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from heracles_jax import robot
from heracles_jax import rotations as rot
from heracles_jax.generator import state as st
from heracles_jax.generator.config import GeneratorConfig

CACHE_VERSION = "v1"
DEFAULT_CACHE_DIR = robot.REPO_ROOT / "data_cache"
PoseFn = Callable[[jax.Array], jax.Array]


def make_body_pos_fn(state_dim: int, mj_model: mujoco.MjModel | None = None) -> PoseFn:
    """f(x (D,)) -> tracked body positions (14, 3) via mjx.kinematics (35-D states: root at (0, 0, 0))."""
    st.check_state_dim(state_dim)
    m = mj_model if mj_model is not None else robot.load_mj_model()
    spec = robot.robot_spec(m)
    mx = mjx.put_model(m)
    d0 = mjx.make_data(mx)
    qadr = jnp.asarray(spec.qpos_adr)
    ids = jnp.asarray(spec.tracked_body_ids)
    rs = st.rot_slice(state_dim)

    def body_pos(x: jax.Array) -> jax.Array:
        qpos = jnp.zeros_like(d0.qpos).at[qadr].set(x[: robot.NUM_JOINTS].astype(d0.qpos.dtype))
        if state_dim == 38:
            qpos = qpos.at[0:3].set(x[st.pos_slice(38)])
        qpos = qpos.at[3:7].set(rot.mat_to_quat(rot.rot6d_to_mat(x[rs])))
        return mjx.kinematics(mx, d0.replace(qpos=qpos)).xpos[ids]

    return body_pos


def fd_weights_fn(body_pos: PoseFn, delta: float) -> PoseFn:
    """f(x (D,)) -> raw weights (D,) by central differences (2D kinematics calls, one vmap)."""

    def w(x: jax.Array) -> jax.Array:
        d = x.shape[-1]
        e = delta * jnp.eye(d, dtype=x.dtype)
        p = jax.vmap(body_pos)(jnp.concatenate([x + e, x - e]))
        g = (p[:d] - p[d:]) / (2 * delta)
        return jnp.sum(g * g, axis=(1, 2))

    return w


def jac_weights_fn(body_pos: PoseFn) -> PoseFn:
    """Reference: diag(J^T J) with J = jax.jacfwd(body_pos) (D,)."""

    def w(x: jax.Array) -> jax.Array:
        j = jax.jacfwd(body_pos)(x)  # (14, 3, D)
        return jnp.sum(j * j, axis=(0, 1))

    return w


@functools.lru_cache(maxsize=8)
def _batched_fd(state_dim: int, delta: float) -> PoseFn:
    """Jitted (M, D) -> (M, D); built once per process for each (state_dim, delta)."""
    return jax.jit(jax.vmap(fd_weights_fn(make_body_pos_fn(state_dim), delta)))


def raw_kinematic_weights(x: np.ndarray, state_dim: int, delta: float, chunk: int = 64,
                          progress: bool = False) -> np.ndarray:
    """Raw Eq. 21 weights for poses x (..., D), computed in fixed-size chunks (one compilation)."""
    x = np.asarray(x, np.float32)
    flat = x.reshape(-1, x.shape[-1])
    fn = _batched_fd(state_dim, float(delta))
    n = flat.shape[0]
    out = np.empty_like(flat)
    it = range(0, n, chunk)
    if progress:
        from tqdm.auto import tqdm

        it = tqdm(it, desc="kinematic weights", unit="chunk", total=-(-n // chunk))
    for lo in it:
        blk = flat[lo: lo + chunk]
        pad = chunk - blk.shape[0]
        if pad:
            blk = np.concatenate([blk, np.repeat(blk[-1:], pad, axis=0)])
        out[lo: lo + chunk] = np.asarray(fn(jnp.asarray(blk)))[: chunk - pad]
    return out.reshape(x.shape)


def cache_key(x: np.ndarray, state_dim: int, delta: float) -> str:
    h = hashlib.sha1()
    h.update(CACHE_VERSION.encode())
    h.update(np.ascontiguousarray(x, np.float32).tobytes())
    h.update(repr((x.shape, state_dim, float(delta), robot.TRACKED_BODIES, robot.JOINT_NAMES)).encode())
    for p in (robot.ROBOT_XML, robot.SCENE_XML):
        h.update(pathlib.Path(p).read_bytes())
    return h.hexdigest()


def cached_raw_weights(x: np.ndarray, cfg: GeneratorConfig, cache_dir: Any = None,
                       progress: bool = False) -> tuple[np.ndarray, str]:
    """Raw weights for poses x (N, K, D), loaded from / saved to the npz cache. Returns (w, path)."""
    cache = pathlib.Path(cache_dir) if cache_dir is not None else DEFAULT_CACHE_DIR
    path = cache / "generator_weights" / f"{cache_key(x, cfg.state_dim, cfg.data.fd_delta)}.npz"
    if path.exists():
        with np.load(path) as f:
            w = f["weights"]
        if w.shape == x.shape:
            return w, str(path)
    w = raw_kinematic_weights(x, cfg.state_dim, cfg.data.fd_delta, progress=progress)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".{os.getpid()}.tmp.npz")  # per process: parallel test workers may race
    np.savez(tmp, weights=w)
    tmp.replace(path)
    return w, str(path)


def weight_means(raw: np.ndarray) -> np.ndarray:
    """Per-dimension mean over all poses and keyframes (D,)."""
    return raw.reshape(-1, raw.shape[-1]).mean(axis=0)


def normalize_weights(raw: np.ndarray, means: np.ndarray, weight_min: float) -> np.ndarray:
    """Unit mean per dimension (dimensions with mean 0 -> 1), clamped below at weight_min."""
    ok = means > 1e-12
    w = np.where(ok, raw / np.where(ok, means, 1.0), 1.0)
    return np.maximum(w, weight_min).astype(np.float32)
