"""Generator extensions of issue #12: the time-to-target condition (`model.cond_time`) and the sampler's
plan-to-plan options (deterministic `noise_scale=0`, `fixed_noise`)."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np

from heracles_jax import rotations as rot
from heracles_jax.generator import dataset as ds
from heracles_jax.generator import flow, io
from heracles_jax.generator import state as st
from heracles_jax.generator.config import GeneratorConfig, ModelConfig
from heracles_jax.generator.densify import RefFrames
from heracles_jax.generator.transformer import init_params

BASE = GeneratorConfig.smoke()
TIMED = BASE.replace(model=dataclasses.replace(BASE.model, cond_time=True))


def _random_params(cfg, seed=0, scale=0.05):
    """Init params with every leaf perturbed, so the velocity field is nonzero."""
    leaves, tree = jax.tree_util.tree_flatten(init_params(cfg, jax.random.PRNGKey(seed)))
    rng = np.random.default_rng(seed)
    return jax.tree_util.tree_unflatten(tree, [x + scale * rng.normal(size=x.shape).astype(np.float32)
                                               for x in leaves])


def _stats(cfg, seed=0):
    rng = np.random.default_rng(seed)
    k, d, c = cfg.num_keyframes, cfg.state_dim, cfg.cond_dim
    f = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    return ds.NormStats(cond_mean=f(rng.normal(0, 0.1, c)), cond_std=f(rng.uniform(0.1, 1.0, c)),
                        res_mean=f(rng.normal(0, 0.02, (k, d))).at[0].set(0.0),
                        res_std=f(rng.uniform(0.02, 0.2, (k, d))))


def _robot_and_ref():
    rng = np.random.default_rng(0)
    q = jnp.asarray(rot.quat_from_axis_angle(np.array([0, 0, 1.0]), 1.3), jnp.float32)
    rs = st.RobotState(root_pos=jnp.array([2.0, -1.0, 0.72]), root_quat=q,
                       joint_pos=jnp.asarray(rng.normal(0, 0.3, 29), jnp.float32))
    ref = RefFrames(root_pos=jnp.array([2.3, -0.8, 0.75]), root_quat=q, joint_pos=rs.joint_pos + 0.4,
                    joint_vel=jnp.zeros(29), root_linvel_b=jnp.array([0.5, 0.0, 0.0]),
                    root_angvel_b=jnp.zeros(3))
    return rs, ref


def _data(cfg):
    m = ds.toy_motion(num_clips=1, seconds=3.0)
    t = ds.build_tuples(m, [0], cfg, np.random.default_rng(0))
    return ds.to_device(t, np.ones((t["clip"].shape[0], cfg.num_keyframes, cfg.state_dim), np.float32)), t


def test_cond_time_shapes_and_channel():
    assert BASE.cond_dim == 2 * BASE.state_dim and TIMED.cond_dim == 2 * BASE.state_dim + 1
    data, t = _data(TIMED)
    c, r = ds.make_pairs(data, jax.random.PRNGKey(0), TIMED)
    c0, r0 = ds.make_pairs(data, jax.random.PRNGKey(0), BASE)
    assert c.shape == (data.size, TIMED.cond_dim) and c0.shape == (data.size, BASE.cond_dim)
    np.testing.assert_allclose(c[:, :-1], c0, atol=1e-6)  # the state channels are unchanged
    np.testing.assert_allclose(r, r0, atol=1e-6)
    np.testing.assert_allclose(c[:, -1], np.log(t["seg_len"] / TIMED.horizon_frames), atol=1e-5)
    assert float(np.min(c[:, -1])) >= -1e-6  # l >= H
    stats = ds.compute_stats(data, jax.random.PRNGKey(1), TIMED)
    assert stats.cond_mean.shape == (TIMED.cond_dim,)
    x0, cn, w = ds.make_batch(data, np.arange(4), jax.random.PRNGKey(2), TIMED, stats)
    assert cn.shape == (4, TIMED.cond_dim) and np.all(np.isfinite(cn))


def test_old_config_without_flags_loads(tmp_path):
    d = BASE.to_dict()
    del d["model"]["cond_time"], d["sampler"]["fixed_noise"]  # a config saved before the flags existed
    cfg = GeneratorConfig.from_dict(json.loads(json.dumps(d)))
    assert cfg == BASE and not cfg.model.cond_time and not cfg.sampler.fixed_noise
    assert cfg.cond_dim == 2 * cfg.state_dim
    params = _random_params(TIMED)
    path = io.save_generator(tmp_path / "g.msgpack", params, _stats(TIMED), TIMED)
    _, stats, cfg2 = io.load_generator(path)
    assert cfg2.model.cond_time and stats.cond_mean.shape == (TIMED.cond_dim,)
    assert ModelConfig().cond_time is False  # default off: old behaviour


def test_lookahead_changes_the_plan_only_with_cond_time():
    rs, ref = _robot_and_ref()
    key = jax.random.PRNGKey(3)
    for cfg, changes in ((TIMED, True), (BASE, False)):
        params, stats = _random_params(cfg), _stats(cfg)
        a = flow.replan(params, stats, cfg, rs, ref, key).frames.joint_pos
        b = flow.replan(params, stats, cfg, rs, ref, key, lookahead=cfg.horizon_frames).frames.joint_pos
        c = flow.replan(params, stats, cfg, rs, ref, key, lookahead=40).frames.joint_pos
        np.testing.assert_array_equal(a, b)  # default lookahead = H
        assert (float(np.max(np.abs(c - a))) > 1e-4) == changes


def test_deterministic_sampler_ignores_the_key():
    cfg = TIMED.replace(sampler=dataclasses.replace(TIMED.sampler, noise_scale=0.0))
    params, stats = _random_params(cfg), _stats(cfg)
    rs, ref = _robot_and_ref()
    a = flow.replan(params, stats, cfg, rs, ref, jax.random.PRNGKey(0)).frames
    b = flow.replan(params, stats, cfg, rs, ref, jax.random.PRNGKey(123)).frames
    np.testing.assert_array_equal(a.joint_pos, b.joint_pos)
    np.testing.assert_array_equal(a.root_quat, b.root_quat)
    noisy = flow.replan(params, stats, TIMED, rs, ref, jax.random.PRNGKey(123)).frames
    assert float(np.max(np.abs(noisy.joint_pos - a.joint_pos))) > 1e-4


def test_fixed_noise_episode_key():
    fixed = dataclasses.replace(BASE.sampler, fixed_noise=True)
    k = [np.asarray(flow.episode_key(7, t, fixed)) for t in (0, 2, 4)]
    assert all(np.array_equal(k[0], x) for x in k)
    fresh = [np.asarray(flow.episode_key(7, t, BASE.sampler)) for t in (0, 2)]
    assert not np.array_equal(fresh[0], fresh[1])
    np.testing.assert_array_equal(fresh[1], jax.random.fold_in(jax.random.PRNGKey(7), 2))


def test_sampler_variant_keeps_the_weights_and_changes_the_plan(tmp_path):
    # train.generator_variant bakes sampler settings (Tab. 6's w/o warm start) into a deploy file of its own:
    # same weights and stats, the new sampler in its config, and plans that differ from the source's
    import pytest

    from train import generator_variant

    params, stats = _random_params(BASE), _stats(BASE)
    src = io.save_generator(tmp_path / "src" / "generator.msgpack", params, stats, BASE)
    path = generator_variant.write_variant(src, {"warm_start": False}, tmp_path / "generator_nowarm")
    p2, s2, cfg2 = io.load_generator(path.parent)
    assert cfg2.sampler.warm_start is False and cfg2.replace(sampler=BASE.sampler) == BASE
    for x, y in zip(jax.tree.leaves((params, stats)), jax.tree.leaves((p2, s2)), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    rs, ref = _robot_and_ref()
    a = flow.replan(params, stats, BASE, rs, ref, jax.random.PRNGKey(0)).frames.joint_pos
    b = flow.replan(p2, s2, cfg2, rs, ref, jax.random.PRNGKey(0)).frames.joint_pos
    assert float(np.max(np.abs(np.asarray(a) - np.asarray(b)))) > 1e-4
    assert json.loads((path.parent / "variant.json").read_text())["sampler"] == {"warm_start": False}
    with pytest.raises(SystemExit, match="sampler option"):
        generator_variant.main([str(src), "--set", "warm=0", "--out", str(tmp_path / "bad")])
