"""The MJX tracking env: shapes, finiteness, reward bounds and identities, pushes, DR, auto-reset,
terminations and non-finite handling. One env, one compiled reset/step for the whole module."""

import dataclasses
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from mujoco import mjx

from envs.config import EnvConfig, TerminationConfig
from envs.tracking import TrackingEnv
from heracles_jax import observations, rewards, robot
from heracles_jax import rotations as rot
from heracles_jax.motion import default_library, uniform_bin_probs

N = 8


@pytest.fixture(scope="module")
def setup():
    lib, meta = default_library()
    env = TrackingEnv(EnvConfig.smoke(), num_envs=N)
    params = env.make_params(lib)
    probs = uniform_bin_probs(lib)
    reset = jax.jit(env.reset)
    step = jax.jit(env.step)
    state = reset(jax.random.PRNGKey(0), probs, params)
    return env, params, probs, reset, step, state, lib


def _rollout(setup, steps=50):
    env, params, probs, _, step, state, _ = setup
    out = []
    key = jax.random.PRNGKey(1)
    for i in range(steps):
        a = 0.3 * jax.random.normal(jax.random.fold_in(key, i), (N, 29))
        state = step(state, a, probs, params)
        out.append(state)
    return out


def test_rollout_shapes_and_finite(setup):
    env, *_ = setup
    states = _rollout(setup)
    s = states[-1]
    assert s.obs["proprio_hist"].shape == (N, 10, observations.PROPRIO_DIM) == (N, 10, 93)
    assert s.obs["ref_window"].shape == (N, 10, observations.REF_DIM) == (N, 10, 41)
    assert s.reward.shape == s.done.shape == s.truncation.shape == (N,)
    for st in states:
        for leaf in jax.tree.leaves((st.obs, st.reward, st.metrics)):
            assert np.all(np.isfinite(np.asarray(leaf)))
    total = EnvConfig().reward.total_weight
    rew = np.stack([np.asarray(st.reward) for st in states])
    track = sum(np.stack([np.asarray(st.metrics[f"reward/{t}"]) for st in states]) for t in rewards.TERMS)
    assert np.all(track <= total + 1e-5) and np.all(track >= 0)
    assert np.all(rew <= total + 1e-5)
    score = np.stack([np.asarray(st.metrics["score"]) for st in states])
    assert np.all((score >= 0) & (score <= 1))


def test_on_reference_every_term_is_its_weight(setup):
    env, params, _, _, _, state, lib = setup
    d = jax.jit(jax.vmap(lambda d: mjx.forward(env.mx, d)))(state.data)
    rs = jax.vmap(env._robot)(d)
    from heracles_jax import bodystate
    from heracles_jax.motion import get_frame

    ref = jax.vmap(lambda i: bodystate.from_frame(get_frame(lib, i)))(state.info["frame"])
    terms = np.asarray(jax.vmap(lambda a, b: rewards.tracking_terms(a, b, env.cfg.reward))(rs, ref))
    w = np.asarray(env.cfg.reward.weights)
    # Positions/orientations exact; velocities from MuJoCo's cvel vs the library's finite differences.
    np.testing.assert_allclose(terms[:, [0, 1, 4, 5]], np.broadcast_to(w[[0, 1, 4, 5]], (N, 4)), rtol=1e-4)
    np.testing.assert_allclose(terms, np.broadcast_to(w, terms.shape), rtol=2e-2)


def test_push_adds_the_sampled_kick(setup):
    env, params, probs, _, step, state, _ = setup
    info_push = {**state.info, "next_push": jnp.ones(N, jnp.int32)}
    info_none = {**state.info, "next_push": jnp.full(N, 10_000, jnp.int32)}
    a = jnp.zeros((N, 29))
    s1 = step(state.replace(info=info_push), a, probs, params)
    s0 = step(state.replace(info=info_none), a, probs, params)
    kick = np.asarray(s1.info["push_kick"])
    assert np.all(np.abs(kick).max(axis=0) > 0)
    hi = np.array(env.cfg.randomization.push_linvel + env.cfg.randomization.push_angvel)
    assert np.all(np.abs(kick) <= hi)
    alive = np.asarray(s1.done + s0.done) == 0
    dq = np.asarray(s1.data.qvel[:, :6] - s0.data.qvel[:, :6])
    np.testing.assert_allclose(dq[alive], kick[alive], atol=1e-5)
    assert np.all(np.asarray(s1.metrics["pushes"]) == 1) and np.all(np.asarray(s0.metrics["pushes"]) == 0)


def test_domain_randomization_differs_and_in_range(setup):
    env, *_, state, _ = setup[0], *setup[1:6], setup[6]
    dr = state.info["dr"]
    rc = env.cfg.randomization
    f = np.asarray(dr.friction)
    assert len(np.unique(f)) == N and np.all((f >= rc.friction[0]) & (f <= rc.friction[1]))
    com = np.asarray(dr.com_offset)
    assert np.all(np.abs(com) <= np.array(rc.com_offset)) and len(np.unique(com[:, 0])) == N
    jo = np.asarray(dr.joint_offset)
    assert np.all(np.abs(jo) <= rc.default_joint_offset) and np.std(jo) > 0
    # The randomized model really differs per env.
    from envs import randomize

    m = jax.vmap(lambda p: randomize.model_for(env.mx, p, jnp.asarray(env._colliding), env._com_body_id))(dr)
    assert np.allclose(np.asarray(m.geom_friction[:, env.spec.floor_geom_id, 0]), f)


def test_auto_reset_restarts_at_sampled_bin(setup):
    env, params, probs, _, step, state, lib = setup
    b = 7
    onehot = jnp.zeros_like(probs).at[b].set(1.0)
    info = {**state.info, "steps": jnp.full(N, env.cfg.max_episode_steps - 1, jnp.int32)}
    s = step(state.replace(info=info), jnp.zeros((N, 29)), onehot, params)
    assert np.all(np.asarray(s.done) == 1) and np.all(np.asarray(s.truncation) == 1)
    assert np.all(np.asarray(s.info["start_bin"]) == b)
    np.testing.assert_array_equal(np.asarray(s.info["episode_bin"]), np.asarray(state.info["start_bin"]))
    f = np.asarray(s.info["frame"])
    lo, n = int(lib.bin_start[b]), int(lib.bin_length[b])
    assert np.all((f >= lo) & (f < lo + n))
    np.testing.assert_allclose(np.asarray(s.data.qpos), np.asarray(lib.qpos)[f], atol=1e-6)
    assert np.all(np.asarray(s.info["steps"]) == 0)


def test_forced_fall_terminates(setup):
    env, params, probs, _, step, state, lib = setup
    # each env's reference frame two seconds past its start (inside its clip), so the bin it falls in is not
    # its start bin
    f_start = np.asarray(state.info["frame"])
    clip = np.asarray(lib.frame_clip)[f_start]
    last = np.asarray(lib.clip_start)[clip] + np.asarray(lib.clip_length)[clip] - 1
    f0 = np.minimum(f_start + 100, last - 1)
    info = {**state.info, "steps": jnp.full(N, 5, jnp.int32), "frame": jnp.asarray(f0, jnp.int32)}
    qpos = state.data.qpos.at[:, 2].set(0.15)
    s = step(state.replace(data=state.data.replace(qpos=qpos), info=info), jnp.zeros((N, 29)), probs, params)
    assert np.all(np.asarray(s.done) == 1) and np.all(np.asarray(s.truncation) == 0)
    assert np.all(np.asarray(s.metrics["terminated"]) == 1)
    np.testing.assert_array_equal(np.asarray(s.info["episode_length"]), 6)
    # the sampler's failure difficulty charges the bin where the fall happened (the frame this step reached,
    # before the reset moved the env elsewhere), not the start bin
    reached = np.minimum(f0 + 1, last)
    expected = np.searchsorted(np.asarray(lib.bin_start), reached, side="right") - 1
    np.testing.assert_array_equal(np.asarray(s.info["step_bin"]), expected)
    assert np.all(np.asarray(lib.bin_start)[expected] <= reached)
    assert np.any(expected != np.asarray(state.info["start_bin"]))  # the start bin would not pass


def test_nonfinite_env_is_reset_alone_and_counted(setup):
    env, params, probs, _, step, state, _ = setup
    qvel = state.data.qvel.at[0, 7].set(jnp.nan)
    info = {**state.info, "steps": jnp.full(N, 5, jnp.int32)}
    s = step(state.replace(data=state.data.replace(qvel=qvel), info=info), jnp.zeros((N, 29)), probs, params)
    nf = np.asarray(s.metrics["nonfinite"])
    assert nf[0] == 1 and np.all(nf[1:] == 0)
    assert np.asarray(s.done)[0] == 1 and np.asarray(s.truncation)[0] == 0
    for leaf in jax.tree.leaves((s.obs, s.reward, s.data.qpos, s.data.qvel)):
        assert np.all(np.isfinite(np.asarray(leaf)))
    assert np.asarray(s.info["steps"])[0] == 0 and np.all(np.asarray(s.info["steps"])[1:] == 6)


def test_bad_configuration_errors(setup):
    with pytest.raises(ValueError, match="reference must be"):
        TrackingEnv(EnvConfig.smoke(), num_envs=2, reference="nope")
    with pytest.raises(ValueError, match="unknown MJX impl"):
        TrackingEnv(dataclasses.replace(EnvConfig.smoke(), impl="cuda"), num_envs=2)
    env = setup[0]
    with pytest.raises(ValueError, match="needs TrackingEnv"):
        env.set_reference_buffer(setup[5], {})
    assert robot.NUM_JOINTS == env.action_size


def test_joint_pos_reward_adds_its_term(setup):
    # the optional joint-position term (rewards.RewardConfig.joint_pos; off in the paper's Tab. 1a): the reward
    # gains exactly w·exp(-|q - q_ref|^2/σ^2) against the library frame the step tracked, logged as
    # reward/joint_pos; the tracking score (the sampler's difficulty) is unchanged; off, it is not logged
    env, params, probs, _, step, state, lib = setup
    assert "reward/joint_pos" not in state.metrics
    w, sigma = 2.0, 0.7
    cfg = dataclasses.replace(env.cfg, reward=dataclasses.replace(env.cfg.reward, joint_pos=w, joint_pos_sigma=sigma))
    on = TrackingEnv(cfg, num_envs=N)
    a = 0.3 * jax.random.normal(jax.random.PRNGKey(5), (N, 29))
    # the reward config does not enter the reset: step both envs from the module's reset state (one compile)
    s_on, s_off = jax.jit(on.step)(state, a, probs, params), step(state, a, probs, params)
    q = np.asarray(s_on.data.qpos)[:, np.asarray(on.spec.qpos_adr)]
    q_ref = np.asarray(lib.joint_pos)[np.asarray(s_on.info["frame"])]
    live = np.asarray(s_on.done) < 0.5  # an auto-reset env's qpos is its next episode's
    expect = w * np.exp(-np.sum((q - q_ref) ** 2, -1) / sigma**2)
    np.testing.assert_allclose(np.asarray(s_on.metrics["reward/joint_pos"])[live], expect[live], rtol=1e-4)
    assert 0 < expect[live].min() and expect.max() <= w
    np.testing.assert_allclose(np.asarray(s_on.reward),
                               np.asarray(s_off.reward) + np.asarray(s_on.metrics["reward/joint_pos"]), atol=1e-4)
    # two programs: float32 rounding (measured 7e-6); the term in the score would move it by ~w/Σw = 0.3
    np.testing.assert_allclose(np.asarray(s_on.metrics["score"]), np.asarray(s_off.metrics["score"]), rtol=1e-4)
    with pytest.raises(ValueError, match="joint_pos_sigma"):
        rewards.RewardConfig(joint_pos=1.0, joint_pos_sigma=0.0)
    with pytest.raises(ValueError, match="weights and sigmas"):
        rewards.RewardConfig(weights=(1.0,))


def test_tilt_termination_sees_the_wrong_side_only_as_a_gravity_angle(setup):
    # lying on the belly against a reference on its back: both have g_z = 0, so BeyondMimic's g_z test (the
    # default) lets the episode go on, while the evaluator counts every such frame as failed (tilt error pi);
    # tilt_test="gravity_angle" terminates there, and on the side (pi/2 > 1.2 rad), and not on the reference
    env = setup[0]
    angle = TrackingEnv(dataclasses.replace(env.cfg, termination=TerminationConfig(tilt_test="gravity_angle")),
                        num_envs=N)
    y, x = np.array([0.0, 1.0, 0.0]), np.array([1.0, 0.0, 0.0])
    back, belly = rot.quat_from_axis_angle(y, -np.pi / 2), rot.quat_from_axis_angle(y, np.pi / 2)
    side = rot.quat_from_axis_angle(x, np.pi / 2)
    body = jnp.zeros((env.mj_model.nbody, 3)).at[:, 2].set(0.15)

    def state(q):
        return types.SimpleNamespace(root_pos=jnp.array([0.0, 0.0, 0.15]), root_quat=jnp.asarray(q), body_pos=body)

    ref = state(back)
    for robot_q, gz_fails, angle_fails in ((back, False, False), (belly, False, True), (side, False, True)):
        assert bool(env._failed(state(robot_q), ref, 10)) is gz_fails
        assert bool(angle._failed(state(robot_q), ref, 10)) is angle_fails
    assert not bool(angle._failed(state(belly), ref, 1))  # min_steps
    with pytest.raises(ValueError, match="tilt_test"):
        TerminationConfig(tilt_test="angle")
    with pytest.raises(ValueError, match="tilt_angle"):
        TerminationConfig(tilt_test="gravity_angle", tilt_angle=0.0)
