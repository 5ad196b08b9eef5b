"""Eq. 21 kinematic weights: finite differences through mjx.kinematics vs jax.jacfwd, MuJoCo reference
positions, caching, normalization."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from heracles_jax import robot
from heracles_jax import rotations as rot
from heracles_jax.generator import weights as W
from heracles_jax.generator.config import GeneratorConfig


def random_states(n: int, seed: int = 0) -> np.ndarray:
    """Random 38-D canonical states: joints inside their ranges, random tilt/heading, height ~0.75."""
    rng = np.random.default_rng(seed)
    spec = robot.robot_spec(robot.load_mj_model())
    j = rng.uniform(spec.joint_lower, spec.joint_upper, (n, robot.NUM_JOINTS))
    pos = np.concatenate([rng.normal(0, 0.1, (n, 2)), rng.uniform(0.3, 0.9, (n, 1))], -1)
    q = rot.quat_normalize(rng.normal(size=(n, 4)))
    return np.concatenate([j, pos, rot.quat_to_rot6d(q)], -1).astype(np.float32)


@pytest.fixture(scope="session")
def body_pos_38():
    return W.make_body_pos_fn(38)


def test_body_positions_match_mujoco(body_pos_38):
    """The state -> tracked-body map equals CPU MuJoCo forward kinematics of the same qpos."""
    x = random_states(2, seed=3)
    m = robot.load_mj_model()
    spec = robot.robot_spec(m)
    d = mujoco.MjData(m)
    fn = jax.jit(body_pos_38)
    for xi in x:
        d.qpos[:] = 0
        d.qpos[spec.qpos_adr] = xi[:29]
        d.qpos[0:3] = xi[29:32]
        d.qpos[3:7] = rot.rot6d_to_quat(xi[32:38].astype(np.float64))
        mujoco.mj_kinematics(m, d)
        np.testing.assert_allclose(np.asarray(fn(jnp.asarray(xi))), d.xpos[spec.tracked_body_ids], atol=2e-5)


def test_fd_weights_match_jacfwd(body_pos_38, tmp_path):
    """Central differences (production path, cached) equal diag(J^T J) from jax.jacfwd within 1e-3."""
    x = random_states(6, seed=1)
    cfg = GeneratorConfig.smoke()
    fd, path = W.cached_raw_weights(x[None], cfg, cache_dir=tmp_path)  # (1, 6, 38)
    fd = fd[0]
    ref = np.asarray(jax.jit(jax.vmap(W.jac_weights_fn(body_pos_38)))(jnp.asarray(x)))
    assert fd.shape == ref.shape == (6, 38)
    scale = ref.mean(axis=1, keepdims=True)  # per pose; some joints move no tracked body origin (w = 0)
    err = np.abs(fd - ref) / np.maximum(ref, scale)
    assert err.max() < 1e-3, err.max()
    rel = np.linalg.norm(fd - ref, axis=1) / np.linalg.norm(ref, axis=1)
    assert rel.max() < 1e-3
    # root translation moves all 14 tracked bodies rigidly: w = 14 per root-position channel
    np.testing.assert_allclose(fd[:, 29:32], 14.0, rtol=1e-3)
    # Rot6D channels: lever arms about the root -> positive, and the first column's weights don't depend
    # on the pose's joint angles alone (sanity: nonzero)
    assert np.all(fd[:, 32:38].sum(axis=1) > 0.1)
    # joints with a child link origin on their own axis never move a tracked origin
    for name in ("left_ankle_roll_joint", "right_wrist_yaw_joint"):
        assert np.all(fd[:, robot.JOINT_NAMES.index(name)] < 1e-6)
    # hip pitch moves the whole leg: larger than an elbow
    assert np.all(fd[:, robot.JOINT_NAMES.index("left_hip_pitch_joint")]
                  > fd[:, robot.JOINT_NAMES.index("left_elbow_joint")])
    # cache: a second call loads the same file and array
    fd2, path2 = W.cached_raw_weights(x[None], cfg, cache_dir=tmp_path)
    assert path2 == path and np.array_equal(fd2[0], fd)
    # a different pose set gets a different cache key
    assert W.cache_key(x[:3], 38, cfg.data.fd_delta) != W.cache_key(x, 38, cfg.data.fd_delta)


def test_normalize_weights():
    raw = np.array([[[1.0, 0.0, 4.0]], [[3.0, 0.0, 0.04]]])  # (N=2, K=1, D=3)
    w = W.normalize_weights(raw, W.weight_means(raw), weight_min=0.1)
    np.testing.assert_allclose(w[:, 0, 0], [0.5, 1.5])  # unit mean
    np.testing.assert_allclose(w[:, 0, 1], [1.0, 1.0])  # zero-mean dimension -> 1
    np.testing.assert_allclose(w[:, 0, 2], [4.0 / 2.02, 0.1])  # clamped below
