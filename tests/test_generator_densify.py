"""Densification: cubic spline (vs scipy), pass-through at keyframes, slerp, velocities in the body frame."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from heracles_jax import rotations as rot
from heracles_jax.generator.densify import (
    Keyframes,
    RefFrames,
    cubic_spline_basis,
    densify,
    sign_continuous,
)

K = 8
KNOTS = np.arange(K) * 0.2 / (K - 1)
QUERIES = np.arange(11) * 0.02


def random_keyframes(seed: int) -> Keyframes:
    rng = np.random.default_rng(seed)
    q = rot.quat_normalize(rng.normal(size=(K, 4)))
    q = q * np.where(rng.uniform(size=(K, 1)) < 0.5, -1.0, 1.0)  # random signs (double cover)
    return Keyframes(times=jnp.asarray(KNOTS, jnp.float32),
                     root_pos=jnp.asarray(rng.normal(size=(K, 3)), jnp.float32),
                     root_quat=jnp.asarray(q, jnp.float32),
                     joint_pos=jnp.asarray(rng.normal(size=(K, 29)), jnp.float32))


def test_spline_basis_matches_scipy_not_a_knot():
    interpolate = pytest.importorskip("scipy.interpolate")
    rng = np.random.default_rng(0)
    knots = np.sort(rng.uniform(0, 1, 8))
    y = rng.normal(size=(8, 3))
    q = np.linspace(knots[0] - 0.05, knots[-1] + 0.05, 37)
    val, der = cubic_spline_basis(knots, q)
    cs = interpolate.CubicSpline(knots, y, bc_type="not-a-knot")
    np.testing.assert_allclose(val @ y, cs(q), atol=1e-9)
    np.testing.assert_allclose(der @ y, cs(q, 1), atol=1e-8)
    # natural ends for K = 3, linear for K = 2
    cs3 = interpolate.CubicSpline(knots[:3], y[:3], bc_type="natural")
    q3 = np.linspace(knots[0], knots[2], 9)
    np.testing.assert_allclose(cubic_spline_basis(knots[:3], q3)[0] @ y[:3], cs3(q3), atol=1e-9)
    v2, d2 = cubic_spline_basis(knots[:2], knots[:2].mean(keepdims=True))
    np.testing.assert_allclose(v2 @ y[:2], y[:2].mean(0, keepdims=True), atol=1e-12)
    with pytest.raises(ValueError, match="increasing"):
        cubic_spline_basis(np.array([0.0, 0.0, 1.0]), q)


def test_spline_reproduces_cubics():
    t = KNOTS
    y = 1.0 - 2.0 * t + 3.0 * t ** 2 - 4.0 * t ** 3
    val, der = cubic_spline_basis(t, QUERIES)
    np.testing.assert_allclose(val @ y, 1 - 2 * QUERIES + 3 * QUERIES ** 2 - 4 * QUERIES ** 3, atol=1e-12)
    np.testing.assert_allclose(der @ y, -2 + 6 * QUERIES - 12 * QUERIES ** 2, atol=1e-10)


def test_densify_passes_through_keyframes_and_unit_quats():
    kf = random_keyframes(1)
    at_knots = jax.jit(lambda k: densify(k, KNOTS, KNOTS))(kf)
    np.testing.assert_allclose(at_knots.joint_pos, kf.joint_pos, atol=1e-5)
    np.testing.assert_allclose(at_knots.root_pos, kf.root_pos, atol=1e-5)
    ang = np.asarray(rot.quat_angle_error(at_knots.root_quat, kf.root_quat))
    assert ang.max() < 1e-3  # same rotations (signs may differ)
    dense = jax.jit(lambda k: densify(k, KNOTS, np.linspace(0, 0.2, 101)))(kf)
    assert isinstance(dense, RefFrames)
    np.testing.assert_allclose(np.linalg.norm(dense.root_quat, axis=-1), 1.0, atol=1e-6)
    assert dense.joint_pos.shape == (101, 29) and dense.root_angvel_b.shape == (101, 3)
    # sign-continuous output: no jumps through the double cover
    assert np.all(np.sum(dense.root_quat[1:] * dense.root_quat[:-1], -1) > 0)


def test_densify_velocities_match_finite_differences():
    kf = random_keyframes(2)
    kf = kf.replace(root_quat=jnp.asarray(  # small rotations between keyframes (slerp well defined)
        rot.quat_mul(np.asarray(kf.root_quat[:1]), rot.rotvec_to_quat(
            np.cumsum(np.random.default_rng(3).normal(0, 0.05, (K, 3)), 0))), jnp.float32))
    t = np.linspace(0.0, 0.2, 401)
    f = jax.jit(lambda k: densify(k, KNOTS, t))(kf)
    dt = t[1] - t[0]
    mid = slice(1, -1)
    jv = (np.asarray(f.joint_pos[2:]) - np.asarray(f.joint_pos[:-2])) / (2 * dt)
    np.testing.assert_allclose(np.asarray(f.joint_vel[mid]), jv, atol=2e-2 * np.abs(jv).max())
    vw = (np.asarray(f.root_pos[2:]) - np.asarray(f.root_pos[:-2])) / (2 * dt)
    vb = rot.quat_rotate_inv(np.asarray(f.root_quat[mid], np.float64), vw)
    np.testing.assert_allclose(np.asarray(f.root_linvel_b[mid]), vb, atol=2e-2 * np.abs(vb).max())
    # body angular velocity = log(q_t^-1 q_{t+dt}) / dt away from the knots (constant on each slerp piece)
    qd = np.asarray(f.root_quat, np.float64)
    wb = rot.angvel_from_quats(qd[:-1], qd[1:], dt, frame="body")
    away = np.min(np.abs(t[:-1, None] - KNOTS[None]), axis=1) > 2 * dt
    np.testing.assert_allclose(np.asarray(f.root_angvel_b[:-1])[away], wb[away], atol=1e-2)


def test_sign_continuous():
    q = rot.quat_normalize(np.random.default_rng(0).normal(size=(6, 4)))
    q = np.cumsum(q * 0.1, 0) + np.array([1.0, 0, 0, 0])
    q = rot.quat_normalize(q) * np.array([1, -1, 1, -1, -1, 1])[:, None]
    s = np.asarray(sign_continuous(jnp.asarray(q)))
    assert np.all(np.sum(s[1:] * s[:-1], -1) >= 0)
    np.testing.assert_allclose(np.abs(s), np.abs(q), atol=1e-7)
    np.testing.assert_allclose(s[0], q[0])
