"""Flow matching: sampler (warm start, inpainting, ablations), replan -> RefFrames, a tiny trained model."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from heracles_jax import rotations as rot
from heracles_jax.generator import dataset as ds
from heracles_jax.generator import flow
from heracles_jax.generator import state as st
from heracles_jax.generator.config import GeneratorConfig, SamplerConfig
from heracles_jax.generator.densify import RefFrames
from heracles_jax.generator.transformer import init_params, make_model, param_count

CFG = GeneratorConfig.smoke()


def _random_params(cfg, seed=0, scale=0.05):
    """Init params with every leaf perturbed, so the velocity field is nonzero."""
    p = init_params(cfg, jax.random.PRNGKey(seed))
    leaves, tree = jax.tree_util.tree_flatten(p)
    rng = np.random.default_rng(seed)
    leaves = [x + scale * rng.normal(size=x.shape).astype(np.float32) for x in leaves]
    return jax.tree_util.tree_unflatten(tree, leaves)


def _robot_and_ref(seed=0):
    rng = np.random.default_rng(seed)
    q = rot.quat_mul(rot.quat_from_axis_angle(np.array([0, 0, 1.0]), 1.3),
                     rot.quat_from_axis_angle(np.array([1.0, 0, 0]), 0.2))
    robot_state = st.RobotState(root_pos=jnp.array([2.0, -1.0, 0.72]), root_quat=jnp.asarray(q, jnp.float32),
                                joint_pos=jnp.asarray(rng.normal(0, 0.3, 29), jnp.float32))
    qr = rot.quat_mul(q, rot.quat_from_axis_angle(np.array([0, 1.0, 0]), 0.3))
    ref = RefFrames(root_pos=jnp.array([2.3, -0.8, 0.75]), root_quat=jnp.asarray(qr, jnp.float32),
                    joint_pos=robot_state.joint_pos + 0.4, joint_vel=jnp.zeros(29),
                    root_linvel_b=jnp.array([0.5, 0.0, 0.0]), root_angvel_b=jnp.zeros(3))
    return robot_state, ref


def _stats(cfg, seed=0):
    """Non-trivial normalization statistics (the residual of keyframe 0 stays 0 as in compute_stats)."""
    rng = np.random.default_rng(seed)
    k, d = cfg.num_keyframes, cfg.state_dim
    rm = jnp.asarray(rng.normal(0, 0.02, (k, d)), jnp.float32).at[0].set(0.0)
    rs = jnp.asarray(rng.uniform(0.02, 0.2, (k, d)), jnp.float32)
    return ds.NormStats(cond_mean=jnp.asarray(rng.normal(0, 0.1, cfg.cond_dim), jnp.float32),
                        cond_std=jnp.asarray(rng.uniform(0.1, 1.0, cfg.cond_dim), jnp.float32),
                        res_mean=rm, res_std=rs)


def test_preset_sizes():
    n_paper = param_count(GeneratorConfig.paper())
    assert 22.5e6 < n_paper < 23.5e6  # paper: 22.9 M
    n_small = param_count(GeneratorConfig.small())
    assert 3 * 4 * n_small < 16 * 2 ** 20  # params + two AdamW moments in float32 < 16 MiB
    assert param_count(CFG) < 100_000
    assert param_count(GeneratorConfig.small(35)) < n_small


def test_zero_field_warm_start_and_oracle():
    """adaLN-Zero init gives v = 0; then the warm start returns Eq. 10 unchanged (noise 0), and the exact
    straight-path field towards the prior, v = (x - prior) / t, returns the linear prior for any noise."""
    b, k, d = 3, CFG.num_keyframes, CFG.state_dim
    params = init_params(CFG, jax.random.PRNGKey(0))
    model = make_model(CFG)
    x = jax.random.normal(jax.random.PRNGKey(1), (b, k, d))
    c = jax.random.normal(jax.random.PRNGKey(2), (b, CFG.cond_dim))
    v0 = lambda x, t, c: model.apply(params, x, t, c)  # noqa: E731
    assert float(jnp.abs(jax.jit(v0)(x, jnp.full((b,), 0.5), c)).max()) == 0.0
    prior = jax.random.normal(jax.random.PRNGKey(3), (b, k, d)).at[:, 0].set(0.0)
    r0 = jnp.zeros((d,))
    scfg = SamplerConfig(noise_scale=0.0)
    sample = jax.jit(flow.sample, static_argnums=(0, 5))
    out = sample(v0, c, prior, r0, jax.random.PRNGKey(4), scfg)
    np.testing.assert_allclose(out, (1 - scfg.t_start) * prior, atol=1e-7)
    oracle = lambda x, t, c: (x - prior) / t[:, None, None]  # noqa: E731
    out = sample(oracle, c, prior, r0, jax.random.PRNGKey(4), SamplerConfig())
    np.testing.assert_allclose(out, prior, atol=1e-5)
    # ablation: pure Gaussian start at t = 1 (the zero field then returns the noise itself)
    cold = SamplerConfig(warm_start=False, inpaint=False)
    assert flow.time_grid(cold)[0] == 1.0 and flow.time_grid(SamplerConfig())[0] == pytest.approx(0.9)
    assert len(flow.time_grid(SamplerConfig())) == 6
    out = sample(v0, c, prior, r0, jax.random.PRNGKey(4), cold)
    np.testing.assert_allclose(out, jax.random.normal(jax.random.PRNGKey(4), prior.shape), atol=1e-7)


def test_replan_with_zero_field_is_the_scaled_linear_prior():
    """End to end through normalization and decoding: v = 0 and noise 0 give r = 0.1 r_init + 0.9 mean."""
    cfg = CFG.replace(sampler=SamplerConfig(noise_scale=0.0))
    stats = _stats(cfg)
    rs, ref = _robot_and_ref()
    plan = flow.replan(init_params(cfg, jax.random.PRNGKey(0)), stats, cfg, rs, ref, jax.random.PRNGKey(0))
    o, h = st.canonical_frame(rs.root_pos, rs.root_quat)
    p = st.encode(rs, o, h, 38)
    m = st.encode(st.RobotState(ref.root_pos, ref.root_quat, ref.joint_pos), o, h, 38)
    r_init = jnp.arange(8)[:, None] / 7 * (m - p)[None]
    r = 0.1 * r_init + 0.9 * stats.res_mean
    np.testing.assert_allclose(plan.keyframes.joint_pos, (p[None] + r)[:, :29], atol=1e-5)
    # pure translation of the canonical root position back to the world
    want = st.decode(p[None] + r, o, h, 38)
    np.testing.assert_allclose(plan.keyframes.root_pos, want.root_pos, atol=1e-5)


@pytest.mark.parametrize("dim", [38, 35])
def test_inpainting_pins_keyframe0_and_refframes(dim):
    cfg = GeneratorConfig.smoke(dim)
    params, stats = _random_params(cfg), _stats(cfg)
    rs, ref = _robot_and_ref()
    plan = flow.replan(params, stats, cfg, rs, ref, jax.random.PRNGKey(7))
    kf, fr = plan.keyframes, plan.frames
    np.testing.assert_array_equal(kf.joint_pos[0], rs.joint_pos)  # exact: residual 0, then p + 0
    assert float(rot.quat_angle_error(kf.root_quat[0], rs.root_quat)) < 1e-3
    np.testing.assert_allclose(fr.joint_pos[0], rs.joint_pos, atol=1e-6)
    assert kf.joint_pos.shape == (8, 29) and kf.times.shape == (8,)
    assert fr.joint_pos.shape == (11, 29) and fr.root_quat.shape == (11, 4)
    assert fr.root_linvel_b.shape == fr.root_angvel_b.shape == (11, 3)
    assert set(f.name for f in dataclasses.fields(RefFrames)) == {
        "root_pos", "root_quat", "joint_pos", "joint_vel", "root_linvel_b", "root_angvel_b"}
    np.testing.assert_allclose(np.linalg.norm(fr.root_quat, axis=-1), 1.0, atol=1e-6)
    assert np.all(np.isfinite(np.asarray(fr.joint_vel)))
    if dim == 38:
        np.testing.assert_allclose(kf.root_pos[0], rs.root_pos, atol=1e-5)
    else:  # 35-D: root translation from the reference velocity, reaching ref.root_pos at the horizon end
        np.testing.assert_allclose(kf.root_pos[-1], ref.root_pos, atol=1e-6)
        v_w = rot.quat_rotate(ref.root_quat, ref.root_linvel_b)
        np.testing.assert_allclose(fr.root_linvel_b, rot.quat_rotate_inv(fr.root_quat, v_w[None]), atol=1e-4)
    # the field is nonzero: later keyframes move, and without inpainting keyframe 0 moves too
    assert float(jnp.abs(kf.joint_pos[1:] - rs.joint_pos).max()) > 1e-3
    free = cfg.replace(sampler=dataclasses.replace(cfg.sampler, inpaint=False))
    kf_free = flow.replan(params, stats, free, rs, ref, jax.random.PRNGKey(7)).keyframes
    assert float(jnp.abs(kf_free.joint_pos[0] - rs.joint_pos).max()) > 1e-3


def test_replan_batch_matches_single():
    params, stats = _random_params(CFG), _stats(CFG)
    rs, ref = _robot_and_ref()
    b = 3
    tile = lambda t: jax.tree_util.tree_map(  # noqa: E731
        lambda a: jnp.stack([a + 0.05 * i * (a.ndim == 1 and a.shape[0] == 29) for i in range(b)]), t)
    rsb, refb = tile(rs), tile(ref)
    keys = jax.random.split(jax.random.PRNGKey(0), b)
    batch = flow.replan_batch(params, stats, CFG, rsb, refb, keys)
    assert batch.frames.joint_pos.shape == (b, 11, 29)
    for i in range(b):
        pick = lambda t, i=i: jax.tree_util.tree_map(lambda a: a[i], t)  # noqa: E731
        one = flow.replan(params, stats, CFG, pick(rsb), pick(refb), keys[i])
        np.testing.assert_allclose(batch.frames.joint_pos[i], one.frames.joint_pos, atol=1e-5)
        np.testing.assert_allclose(batch.keyframes.root_pos[i], one.keyframes.root_pos, atol=1e-5)


def test_loss_weights():
    x0 = jnp.ones((4, 8, 38))
    c = jnp.zeros((4, 76))
    v = lambda x, t, c: jnp.zeros_like(x)  # noqa: E731
    w = jnp.ones_like(x0)
    key = jax.random.PRNGKey(0)
    l1 = flow.flow_matching_loss(v, x0, c, w, key)
    l2 = flow.flow_matching_loss(v, x0, c, w.at[:, :, :10].set(3.0), key)
    assert float(l2) > float(l1) > 0
    lz = flow.flow_matching_loss(v, x0, c, w.at[:, :, :].set(0.0), key)
    assert float(lz) == 0.0
