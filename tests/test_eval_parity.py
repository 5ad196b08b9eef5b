"""Observation parity: for the same physical state and reference, the MJX env (`TrackingEnv`, randomization
off, noise scale 0) and the CPU evaluator build the same observation dict (to 1e-5), at a reset and in the
middle of an episode (after physics steps: velocities, contacts, a non-zero history and last action)."""

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from envs import randomize
from envs.config import EnvConfig
from envs.tracking import TrackingEnv
from eval.observe import Observer, window_indices
from eval.sets import clip_refs
from heracles_jax import bodystate
from heracles_jax.motion import library, synthetic

TOL = 1e-5


@pytest.fixture(scope="module")
def setup():
    cfg = EnvConfig.smoke(bm_obs=True, height_obs=True)  # every optional observation key and feature
    cfg = dataclasses.replace(cfg, randomization=dataclasses.replace(cfg.randomization, enabled=False),
                              noise=dataclasses.replace(cfg.noise, scale=0.0))
    env = TrackingEnv(cfg, num_envs=1)
    cl = synthetic.synthetic_clips()
    lib, meta = library.library_from_clips([cl[2], cl[5]], fk="host")  # squat, lie down / get up
    params = env.make_params(lib)
    return env, params, clip_refs(lib, meta), Observer(cfg, env.mj_model)


def _compare(a: dict, b: dict) -> None:
    assert sorted(a) == sorted(b) == ["bm", "privileged", "proprio_hist", "ref_window"]
    for k in a:
        x, y = np.asarray(a[k]), np.asarray(b[k])
        assert x.shape == y.shape, k
        np.testing.assert_allclose(x, y, atol=TOL, rtol=0, err_msg=k)


def test_reset_observation_matches_env(setup):
    env, params, clips, obsr = setup
    lib = params.lib
    probs = jnp.zeros(lib.num_bins).at[3].set(1.0)  # a bin inside the first clip
    data = mjx.make_data(env.mx)
    d1, obs, info = jax.jit(env._reset_one)(jax.random.PRNGKey(1), data, probs, lib)
    t = int(info["frame"]) - int(lib.clip_start[0])
    clip = clips[0]
    sim = np.zeros(obsr.sim_layout.size, np.float32)  # not read at a reset
    mine, hist = obsr.observe(jnp.asarray(sim), clip.frames[t], clip.win[window_indices(t, clip.length, 10)],
                              jnp.zeros(29), jnp.zeros((10, 93)), reset=True)
    _compare(obs, mine)
    np.testing.assert_allclose(hist, info["proprio_hist"], atol=TOL)
    np.testing.assert_allclose(np.asarray(d1.qpos), clip.frames[t][:36], atol=1e-6)  # RSI = the frame's qpos


def test_midepisode_observation_matches_env(setup):
    env, params, clips, obsr = setup
    lib = params.lib
    clip, t0 = clips[1], 300  # lying on the floor: many body contacts
    m = obsr.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = clip.frames[t0][:36]
    d.qvel[:] = clip.frames[t0][36:71]
    mujoco.mj_forward(m, d)
    rng = np.random.default_rng(0)
    spec = obsr.spec
    for _ in range(6):  # a few control steps with random targets: non-trivial velocities
        d.ctrl[spec.actuator_ids] = spec.default_joint_pos + spec.action_scale * rng.uniform(-1, 1, 29)
        for _ in range(4):
            mujoco.mj_step(m, d)
    t = t0 + 6
    qpos, qvel = np.array(d.qpos), np.array(d.qvel)
    mujoco.mj_forward(m, d)  # both sims at the same state with its kinematics
    last_action = jnp.asarray(rng.uniform(-1, 1, 29), jnp.float32)
    hist = jnp.asarray(rng.normal(size=(10, 93)), jnp.float32)

    idx = int(lib.clip_start[1]) + t
    ref = bodystate.from_frame(library.get_frame(lib, idx))
    info = dict(frame=jnp.int32(idx), last_action=last_action, proprio_hist=hist, dr=randomize.nominal())

    @jax.jit
    def env_obs(qpos, qvel):
        dx = mjx.forward(env.mx, mjx.make_data(env.mx).replace(qpos=qpos, qvel=qvel))
        rs = env._robot(dx)
        contacts = env._contacts(dx)
        return env._observe(jax.random.PRNGKey(0), rs, ref, info, contacts, lib), contacts

    (obs, hist_env), contacts_env = env_obs(jnp.asarray(qpos, jnp.float32), jnp.asarray(qvel, jnp.float32))
    sim = obsr.sim_row(d)
    assert np.sum(np.asarray(obsr.contacts(jnp.asarray(sim)))) >= 2  # the state really touches the floor
    np.testing.assert_array_equal(np.asarray(obsr.contacts(jnp.asarray(sim))), np.asarray(contacts_env))
    win = clip.win[window_indices(t, clip.length, 10)]
    mine, hist_mine = obsr.observe(jnp.asarray(sim), clip.frames[t], win, last_action, hist)
    _compare(obs, mine)
    np.testing.assert_allclose(hist_env, hist_mine, atol=TOL)
    assert float(jnp.abs(obs["proprio_hist"][-1, 6 + 29:6 + 58]).max()) > 0.1  # joint velocities are non-zero
