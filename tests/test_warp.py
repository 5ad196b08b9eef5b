"""MJX-warp (the GPU fast path) on the CPU: the batch's pooled contact buffer is sized per env, its overflow
is visible, and the trainer can tell shared leaves from per-env ones. Skipped without the `warp` extra."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from mujoco import mjx

from heracles_jax import robot, sim

pytest.importorskip("warp")

N = 8


@pytest.fixture(scope="module")
def model():
    m = robot.load_mj_model()
    return m, robot.robot_spec(m), sim.put_model(m, impl="warp")


def _stand(m, s, mx, blank, steps=25):
    q0 = jnp.tile(jnp.asarray(s.default_qpos, jnp.float32), (N, 1))
    d = jax.jit(jax.vmap(lambda q: sim.make_data(mx, q, impl="warp", blank=blank)))(q0)
    hold = jnp.asarray(s.default_joint_pos, jnp.float32)
    run = jax.jit(jax.vmap(lambda d: jax.lax.fori_loop(0, steps, lambda _, x: sim.control_step(mx, x, hold), d)))
    return run(d)


def test_sized_pool_keeps_every_env_standing(model):
    m, s, mx = model
    d = _stand(m, s, mx, sim.blank_data(m, "warp", N))
    z = np.asarray(d.qpos[:, 2])
    assert np.all(np.abs(z - s.default_qpos[2]) < 0.05), z  # every env on its feet, none through the floor
    use = float(sim.contact_pool_use(d))
    assert 0 < use < 1  # feet in contact, pool not full, nothing dropped
    # CPU MuJoCo agrees on the standing height
    import mujoco

    md = mujoco.MjData(m)
    md.qpos[:] = s.default_qpos
    md.ctrl[:] = s.default_joint_pos
    for _ in range(100):
        mujoco.mj_step(m, md)
    np.testing.assert_allclose(z, md.qpos[2], atol=0.01)


def test_one_world_pool_overflows_visibly(model):
    # mjx.make_data's default pool is sized for ONE world: a batch of 8 standing robots drops contacts
    # and falls through the floor. contact_pool_use reports it.
    m, s, mx = model
    d = _stand(m, s, mx, mjx.make_data(m, impl="warp"))
    assert float(sim.contact_pool_use(d)) >= 1  # the pool is full (warp caps nacon at the pool size)
    assert np.min(np.asarray(d.qpos[:, 2])) < s.default_qpos[2] - 0.2


def test_shared_leaves_are_exactly_the_unbatched_ones(model):
    m, s, mx = model
    blank = sim.blank_data(m, "warp", N)
    d = jax.eval_shape(jax.vmap(lambda q: sim.make_data(mx, q, impl="warp", blank=blank)),
                       jnp.zeros((N, m.nq)))
    shared = sim.shared_leaves(d)
    flags, leaves = jax.tree.leaves(shared), jax.tree.leaves(d)
    assert any(flags) and not all(flags)
    for f, leaf in zip(flags, leaves):
        if not f:
            assert leaf.shape[:1] == (N,), leaf.shape
    assert not any(jax.tree.leaves(sim.shared_leaves(mjx.make_data(m))))  # impl='jax': nothing shared
    with pytest.raises(ValueError, match="num_envs"):
        sim.blank_data(m, "warp", 0)


def test_trainer_shards_per_env_leaves_and_replicates_the_pool():
    import dataclasses

    from jax.sharding import PartitionSpec as P

    from envs.config import EnvConfig
    from envs.tracking import TrackingEnv
    from heracles_jax.motion import load_motions
    from train import ppo

    env = TrackingEnv(dataclasses.replace(EnvConfig.smoke(), impl="warp"), num_envs=N)
    params = env.make_params(load_motions(None)[0])
    shapes = jax.eval_shape(env.reset, jax.random.PRNGKey(0), jnp.ones(env.num_bins) / env.num_bins, params)
    specs = ppo._env_state_specs(env, N, shapes)
    is_spec = lambda x: isinstance(x, P)  # noqa: E731
    data_specs = jax.tree.leaves(specs.data, is_leaf=is_spec)
    assert P() in data_specs and P(ppo.AXIS) in data_specs
    assert all(s == P(ppo.AXIS) for s in jax.tree.leaves(specs.obs, is_leaf=is_spec))
    # a per-env leaf without the env axis is an error that names the leaf
    bad = shapes.replace(reward=jax.ShapeDtypeStruct((N + 1,), jnp.float32))
    with pytest.raises(ValueError, match="reward"):
        ppo._env_state_specs(env, N, bad)
