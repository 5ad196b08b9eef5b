"""envs.generated.GeneratorMixEnv (PPO with the generator in the loop, issue #16 item 4; train.tracker's
--generator options: tests/test_tracker_generator.py).

One rollout of 4 envs in a library env and in a mixed env with fraction 0.5 (envs 0-1 generator-fed, 2-3
library-fed; DR, pushes and noise on; the same key and actions), episodes capped at 3 steps so that auto-resets
fall on replan steps (steps 3, 9) and between replans (step 6). Library-fed envs must equal the library env
exactly (the fraction-0 case, run beside generator-fed envs in the same program); physics, rewards and dones of
every env too (rewards compare with the library whatever the window reads). The generator is an untrained smoke
model (zero velocity field: the plan is the noised linear prior, so the sampling keys show in the frames)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.config import EnvConfig, TerminationConfig
from envs.generated import OBS_SALT, PLAN_SALT, GeneratorMixConfig, GeneratorMixEnv, generator_slots  # noqa: F401
from envs.tracking import TrackingEnv
from heracles_jax.generator import flow, loop
from heracles_jax.generator.config import GeneratorConfig
from heracles_jax.generator.dataset import NormStats
from heracles_jax.motion import default_library
from heracles_jax.motion import library as mlib

N, G, STEPS = 4, 2, 9
INF = float("inf")
CFG = dataclasses.replace(EnvConfig.smoke(), max_episode_steps=3,
                          termination=TerminationConfig(root_height=INF, root_tilt=INF, end_effector_height=INF))
GCFG = GeneratorConfig.smoke()
JOINTS = slice(12, 41)  # q_ref columns of a reference-window row: v 3, w 3, Rot6D 6, q 29
REF_NOISE = CFG.randomization.ref_joint_pos + 1e-5


@pytest.fixture(scope="module")
def rollouts():
    lib, _ = default_library()
    gen = flow.init_train_state(GCFG, flow.make_optimizer(GCFG.train, 1), 0).params, NormStats.identity(GCFG)
    lib_env, mix = TrackingEnv(CFG, N), GeneratorMixEnv(CFG, N, GCFG, fraction=0.5)
    assert mix.slots(N) == G
    probs = mlib.uniform_bin_probs(lib)
    acts = 0.1 * jax.random.normal(jax.random.PRNGKey(1), (STEPS, N, mix.action_size))

    def run(env, params):
        reset, step = jax.jit(env.reset), jax.jit(env.step)
        out = [reset(jax.random.PRNGKey(3), probs, params)]
        for a in acts:
            out.append(step(out[-1], a, probs, params))
        return jax.device_get(out)

    mp = mix.make_params(lib, *gen)
    return dict(lib=lib, gen=gen, mix=mix, lib_states=run(lib_env, lib_env.make_params(lib)),
                mix_states=run(mix, mp))


def _expected_buffer(r: dict, s) -> dict:
    """The moved plan function called directly on the state after a step (envs 0..G-1)."""
    lib, mix = r["lib"], r["mix"]
    frame = jnp.asarray(s.info["frame"][:G])
    keys = jax.vmap(lambda k: jax.random.fold_in(k, PLAN_SALT))(jnp.asarray(s.info["rng"][:G]))
    rs = loop.robot_state(jnp.asarray(s.data.qpos[:G]), np.asarray(mix.spec.qpos_adr))
    out = loop.replan_buffer(r["gen"], GCFG, rs, lib, frame, mlib.clip_last_index(lib, frame), keys,
                             GCFG.horizon_frames, mix.buffer_len)
    return jax.device_get(out)


def test_slots():
    assert [generator_slots(64, f) for f in (0.0, 0.25, 0.5, 1.0)] == [0, 16, 32, 64]
    assert generator_slots(4, 0.01) == 1 and generator_slots(4, 0.99) == 3
    with pytest.raises(ValueError):
        GeneratorMixConfig(fraction=1.5)


def test_library_envs_equal_the_library_env(rollouts):
    """Fraction 0's promise: same keys -> same observations, rewards, dones; and physics, rewards and dones
    of the generator-fed envs too (the window does not change the physics, rewards compare with the library)."""
    # Two programs, equal up to float32 rounding through contact-rich physics (measured over the 9 steps:
    # qpos 3e-5, so velocity observations, qpos / 5 ms, 2e-3 and rewards 1e-4); a wrong window, action or
    # reset moves them by order 1e-1 or more.
    dones = 0
    for a, b in zip(rollouts["lib_states"], rollouts["mix_states"]):
        for k in a.obs:
            np.testing.assert_allclose(b.obs[k][G:], a.obs[k][G:], atol=1e-2, err_msg=k)
            if k != "ref_window":
                np.testing.assert_allclose(b.obs[k], a.obs[k], atol=1e-2, err_msg=k)
        np.testing.assert_allclose(b.reward, a.reward, atol=1e-3)
        np.testing.assert_array_equal(b.done, a.done)
        np.testing.assert_allclose(b.data.qpos, a.data.qpos, atol=1e-4)
        for k in a.metrics:
            np.testing.assert_allclose(b.metrics[k], a.metrics[k], atol=1e-3, err_msg=k)
        dones += int(a.done.sum())
    assert dones >= 2 * N  # the comparison crosses auto-resets


def _window_reads(s, i: int, buf_joints: np.ndarray, ptr: int) -> None:
    """Env i's ref_window obs reads buffer frames ptr .. ptr + W - 1 (up to the reference perturbation)."""
    idx = np.clip(ptr + np.arange(CFG.window), 0, buf_joints.shape[0] - 1)
    assert np.abs(s.obs["ref_window"][i, :, JOINTS] - buf_joints[idx]).max() <= REF_NOISE


def test_generator_envs_read_plans(rollouts):
    """Replan steps: the buffer is the plan for the robot's state (also right after an auto-reset: planned from
    the new start); between replans the window advances in the buffer, and an env reset there reads its new
    episode's library window, never the previous episode's plan. Library-fed envs never hold a plan."""
    lib_states, states = rollouts["lib_states"], rollouts["mix_states"]
    qadr = np.asarray(rollouts["mix"].spec.qpos_adr)
    seen = set()
    for k in range(1, STEPS + 1):
        prev, s, tick = states[k - 1], states[k], k - 1
        planned, done, buf = s.info["planned"], s.done.astype(bool), s.info["ref_buf"]
        assert not planned[G:].any() and (s.info["tick"] == k).all()
        if tick % 2 == 0:
            exp = _expected_buffer(rollouts, s)
            assert planned[:G].all() and (buf.ptr[:G] == 0).all()
            for f in loop.REF_FIELDS:
                np.testing.assert_allclose(getattr(buf, f)[:G], exp[f], rtol=1e-4, atol=1e-4, err_msg=f)
            np.testing.assert_allclose(exp["joint_pos"][:, 0], s.data.qpos[:G][:, qadr], atol=1e-4)
            for i in range(G):
                _window_reads(s, i, exp["joint_pos"][i], 0)
                seen.add("reset+replan" if done[i] else "replan")
            assert np.abs(s.obs["ref_window"][:G] - lib_states[k].obs["ref_window"][:G]).max() > 0.1
            continue
        for i in range(G):
            if done[i]:
                assert not planned[i]
                np.testing.assert_allclose(s.obs["ref_window"][i], lib_states[k].obs["ref_window"][i], atol=1e-5)
                seen.add("reset between replans")
            else:
                assert planned[i] and buf.ptr[i] == prev.info["ref_buf"].ptr[i] + 1
                np.testing.assert_array_equal(buf.joint_pos[i], prev.info["ref_buf"].joint_pos[i])
                _window_reads(s, i, buf.joint_pos[i], int(buf.ptr[i]))
    assert seen == {"replan", "reset+replan", "reset between replans"}


def test_mix_metrics(rollouts):
    s = rollouts["mix_states"][-1]
    m = s.metrics
    np.testing.assert_allclose(m["mix/generator"], [1, 1, 0, 0])
    np.testing.assert_allclose(m["mix/planned"].mean(), s.info["planned"][:G].mean(), rtol=1e-6)
    np.testing.assert_allclose(m["mix/score_generator"].mean(), m["score"][:G].mean(), rtol=1e-6)
    np.testing.assert_allclose(m["mix/score_library"].mean(), m["score"][G:].mean(), rtol=1e-6)


def test_gated_replan(rollouts):
    """gate=(0.1 m, 0.3 rad): at a replan, the slot lifted 0.5 m off its reference gets the plan from its pose;
    the slot put exactly on its reference frame gets library frames (planned False, window = library)."""
    lib, mix, s = rollouts["lib"], rollouts["mix"], rollouts["mix_states"][4]
    gated = GeneratorMixEnv(CFG, N, GCFG, fraction=0.5, gate=(0.1, 0.3))
    with pytest.raises(ValueError, match="gate"):
        GeneratorMixEnv(CFG, N, GCFG, fraction=0.5, gate=(0.1,))
    ref = mlib.get_frame(lib, jnp.asarray(s.info["frame"]))
    qpos = np.array(s.data.qpos)
    qpos[1, :3], qpos[1, 3:7] = ref.root_pos[1], ref.root_quat[1]
    qpos[0, 2] = ref.root_pos[0, 2] + 0.5
    cur = (s.info["ref_buf"], s.obs["ref_window"], s.info["planned"])
    params = mix.make_params(lib, *rollouts["gen"])
    buf, win, planned = jax.device_get(jax.jit(lambda c, i, q, p: gated._replan(c, i, q, p, G))(
        cur, s.info, jnp.asarray(qpos), params))
    np.testing.assert_array_equal(planned, [True, False, False, False])
    exp = _expected_buffer(rollouts, s.replace(data=s.data.replace(qpos=qpos)))
    frame = jnp.asarray(s.info["frame"][:G])
    libbuf = jax.device_get(loop.library_buffer(lib, frame, mlib.clip_last_index(lib, frame), mix.buffer_len))
    for f in loop.REF_FIELDS:
        np.testing.assert_allclose(getattr(buf, f)[0], exp[f][0], rtol=1e-4, atol=1e-4, err_msg=f)
        np.testing.assert_allclose(getattr(buf, f)[1], libbuf[f][1], rtol=1e-5, atol=1e-5, err_msg=f)
    assert np.abs(exp["joint_pos"][0] - libbuf["joint_pos"][0]).max() > 0.05  # the plan is not the library
    _window_reads(s.replace(obs=dict(s.obs, ref_window=win)), 0, exp["joint_pos"][0], 0)
    _window_reads(s.replace(obs=dict(s.obs, ref_window=win)), 1, libbuf["joint_pos"][1], 0)
    np.testing.assert_array_equal(win[G:], s.obs["ref_window"][G:])


def test_sampler_overrides():
    assert loop.sampler_overrides("t_start=0.3, noise_scale=0,fixed_noise=on,steps=3") == dict(
        t_start=0.3, noise_scale=0.0, fixed_noise=True, steps=3)
    for bad in ("t_start", "nope=1", "steps=x", "t_start=2", "inpaint=maybe"):
        with pytest.raises(ValueError):
            loop.sampler_overrides(bad)
