"""The brax adapter (envs/brax_env.py) under brax's own wrappers: shapes, auto-reset to the first state, our
truncations kept, one step equal to TrackingEnv's, and brax's DomainRandomizationVmapWrapper randomizing a
model field through the adapter. The env of tests/test_env.py (smoke config, 8 envs: its jitted reset and
step are the same programs, so the persistent compilation cache serves both files) under a 3-step brax
episode, so that every env is done by step 3; each program compiles once for the module."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs import base as brax_base

from envs.brax_env import ACTOR_KEYS, METRICS, BraxTrackingEnv, TimeOutTruncation, flatten_obs, wrap_for_training
from envs.config import EnvConfig
from envs.tracking import TrackingEnv
from heracles_jax.motion import default_library, uniform_bin_probs

N = 8
CAP = 3  # brax's episode length in this module


@pytest.fixture(scope="module")
def setup():
    lib, _ = default_library()
    env = TrackingEnv(EnvConfig.smoke(), num_envs=N)
    params = env.make_params(lib)
    benv = BraxTrackingEnv(env, params)
    wrapped = wrap_for_training(benv, episode_length=CAP)
    reset, step = jax.jit(wrapped.reset), jax.jit(wrapped.step)
    b0 = reset(jax.random.split(jax.random.PRNGKey(0), N))  # the keys TrackingEnv.reset splits from PRNGKey(0)
    t0 = jax.jit(env.reset)(jax.random.PRNGKey(0), uniform_bin_probs(lib), params)
    actions = [0.3 * jax.random.normal(jax.random.PRNGKey(10 + i), (N, 29)) for i in range(CAP + 1)]
    states = [b0]
    for a in actions:
        states.append(step(states[-1], a))
    return dict(env=env, params=params, lib=lib, benv=benv, b0=b0, t0=t0, actions=actions, states=states)


def _flat(obs, keys):
    return np.asarray(jax.vmap(lambda o: flatten_obs(o, keys))(obs))


def test_shapes_and_sizes(setup):
    b0, benv = setup["b0"], setup["benv"]
    priv = b0.obs["privileged_state"].shape[1:]
    assert benv.observation_size == {"state": (10 * 93 + 10 * 41,), "privileged_state": priv}
    assert benv.action_size == 29 and benv.backend == "mjx"
    for s in setup["states"]:
        assert s.obs["state"].shape == (N, 1340)
        assert s.reward.shape == s.done.shape == s.info["truncation"].shape == (N,)
        assert set(METRICS) <= set(s.metrics)
        assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree.leaves((s.obs, s.reward)))


def test_reset_equals_tracking_env_reset(setup):
    b0, t0 = setup["b0"], setup["t0"]
    # two programs (the adapter's and ours): equal up to float32 rounding (tests/conftest.py's XLA flags)
    np.testing.assert_allclose(np.asarray(b0.obs["state"]), _flat(t0.obs, ACTOR_KEYS), atol=1e-6)
    np.testing.assert_allclose(np.asarray(b0.obs["privileged_state"]), _flat(t0.obs, ("privileged",)), atol=1e-6)
    np.testing.assert_array_equal(np.asarray(b0.pipeline_state.data.qpos), np.asarray(t0.data.qpos))


def test_actor_obs_inverts_the_flattening(setup):
    """obs['state'] back to the actor's keys (our policy acting in brax's evaluator, train/bench_brax_eval.py)."""
    benv, b0, t0 = setup["benv"], setup["b0"], setup["t0"]
    back = benv.actor_obs(b0.obs["state"])
    assert set(back) == set(ACTOR_KEYS)
    for k in ACTOR_KEYS:
        assert back[k].shape == t0.obs[k].shape
        np.testing.assert_allclose(np.asarray(back[k]), np.asarray(t0.obs[k]), atol=1e-6)
    with pytest.raises(ValueError, match="1339 entries"):
        benv.actor_obs(b0.obs["state"][:, 1:])


def test_one_step_equals_tracking_env_step(setup):
    env, params, lib = setup["env"], setup["params"], setup["lib"]
    t1 = jax.jit(env.step)(setup["t0"], setup["actions"][0], uniform_bin_probs(lib), params)
    b1 = setup["states"][1]
    assert not np.any(np.asarray(t1.done))  # no reset in either: the same step compared
    # float32 rounding through 4 physics steps of two programs: qpos ~3e-5, so velocities (qpos / 5 ms) ~1e-2;
    # a wrong action or model moves them by order 1
    np.testing.assert_allclose(np.asarray(b1.reward), np.asarray(t1.reward), atol=3e-5)
    np.testing.assert_allclose(np.asarray(b1.obs["state"]), _flat(t1.obs, ACTOR_KEYS), atol=2e-2)
    np.testing.assert_allclose(np.asarray(b1.obs["privileged_state"]), _flat(t1.obs, ("privileged",)), atol=2e-2)
    np.testing.assert_allclose(np.asarray(b1.pipeline_state.data.qpos), np.asarray(t1.data.qpos), atol=1e-4)
    # the score is a mean of the reward's kernels on the same states: the reward's tolerance (1e-6 failed once on
    # a fresh clone by 2e-6 of float32 rounding; a wrong score term moves it by order 0.1)
    np.testing.assert_allclose(np.asarray(b1.metrics["score_per_step"]), np.asarray(t1.metrics["score"]), atol=3e-5)


def test_done_envs_restart_at_their_first_state(setup):
    b0, states = setup["b0"], setup["states"]
    done = np.stack([np.asarray(s.done) for s in states[1:CAP + 1]])  # steps 1..CAP
    assert np.all(done.sum(0) >= 1), "every env ends its episode by brax's episode length"
    last = states[CAP]
    d = np.asarray(last.done) > 0
    assert d.any()
    failed = np.asarray(last.metrics["terminated"]) > 0
    np.testing.assert_array_equal(np.asarray(last.info["truncation"])[d & ~failed], 1.0)  # brax's episode end
    # a done env's obs and pipeline state are its first ones again (brax's AutoResetWrapper)
    np.testing.assert_array_equal(np.asarray(last.obs["state"])[d], np.asarray(b0.obs["state"])[d])
    np.testing.assert_array_equal(np.asarray(last.pipeline_state.data.qpos)[d],
                                  np.asarray(b0.pipeline_state.data.qpos)[d])
    np.testing.assert_array_equal(np.asarray(last.pipeline_state.info["steps"])[d], 0)
    # ... but not its key: the next episode draws other noise and pushes
    assert not np.array_equal(np.asarray(last.info["rng"]), np.asarray(b0.info["rng"]))
    nxt = states[CAP + 1]
    np.testing.assert_array_equal(np.asarray(nxt.pipeline_state.info["steps"])[d], 1)
    np.testing.assert_array_equal(np.asarray(nxt.info["steps"])[d], 1)  # EpisodeWrapper's counter restarted


class _Stub(brax_base.Env):
    """An env whose own truncation (info['time_out']) comes at step 2 of every episode."""

    def reset(self, rng):
        z = jnp.zeros(())
        return brax_base.State(pipeline_state=z, obs=z, reward=z, done=z, info={"time_out": z})

    def step(self, state, action):
        t = state.pipeline_state + 1.0
        end = (t >= 2.0).astype(jnp.float32)
        return state.replace(pipeline_state=t, done=end, info={**state.info, "time_out": end})

    observation_size, action_size, backend = 1, 1, "stub"


def test_our_truncations_stay_truncations():
    """brax's EpisodeWrapper marks only its own episode_length as a truncation (a done of the env itself
    reads as a failure); TimeOutTruncation, inside wrap_for_training, adds ours."""
    env = wrap_for_training(_Stub(), episode_length=100)
    s = env.step(env.step(env.reset(jax.random.split(jax.random.PRNGKey(0), 2)), jnp.zeros((2, 1))),
                 jnp.zeros((2, 1)))
    np.testing.assert_array_equal(s.done, 1.0)
    np.testing.assert_array_equal(s.info["truncation"], 1.0)
    assert any(isinstance(w, TimeOutTruncation) for w in _layers(env))


def _layers(env):
    while hasattr(env, "env"):
        yield env
        env = env.env


def test_brax_domain_randomization_wrapper_randomizes_the_adapters_model(setup):
    """DomainRandomizationVmapWrapper swaps `sys` for a batched model; the adapter steps it (here: body
    masses scaled per env, a field our own DR leaves alone). Scale 1 reproduces the plain run."""
    benv, b1 = setup["benv"], setup["states"][1]
    scales = jnp.array([1.0, 1.5, 0.6, 1.0, 1.0, 1.3, 1.0, 0.8])

    def randomization_fn(sys):
        in_axes = jax.tree.map(lambda _: None, sys).tree_replace({"body_mass": 0})
        return sys.tree_replace({"body_mass": sys.body_mass[None] * scales[:, None]}), in_axes

    dr = wrap_for_training(benv, episode_length=1000, randomization_fn=randomization_fn)
    out = jax.jit(dr.step)(setup["b0"], setup["actions"][0])  # from the plain reset: one program less
    assert benv.sys is benv.tracking_env.mx  # the wrapper put the nominal model back
    q, q_ref = np.asarray(out.pipeline_state.data.qpos), np.asarray(b1.pipeline_state.data.qpos)
    nominal = np.asarray(scales) == 1.0
    np.testing.assert_allclose(q[nominal], q_ref[nominal], atol=1e-4)  # float32 rounding of two programs
    assert np.abs(q[~nominal] - q_ref[~nominal]).max(axis=1).min() > 1e-3
