"""The Heracles closed loop: buffer timing (an oracle planner that returns the library frames makes the loop
identical to tracking the library), padding past the horizon, and the generator's replan-at-reference path.

The identity check with a real generator is built on what holds for an UNTRAINED one: its adaLN-Zero
output layer makes the velocity field exactly 0, so the sample is the warm start itself,
x = (1 − t_start)·prior + t_start·ε. With t_start → 0 and no noise the plan is the directional prior
(Eq. 9: keyframe k = p_t + k/(K−1)·(m − p_t)) densified, i.e. near the reference when the robot is on the
reference and m is the reference at t + H; with inpainting, plan frame 0 is the current state for any noise.
"""

import numpy as np
import pytest

from eval import heracles as hz
from eval import policy
from eval.observe import FRAME, WIN
from eval.rollout import RolloutConfig, Runner
from eval.sets import clip_refs
from heracles_jax import rotations as rot
from heracles_jax.generator.transformer import make_model
from heracles_jax.motion import library, synthetic

J = slice(7, 36)  # joint_pos inside a WIN row (root_pos 3, root_quat 4, joints 29, ...)


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    cl = synthetic.synthetic_clips()
    lib, meta = library.library_from_clips([cl[2], cl[3]], fk="host")  # squat, arm motions
    root = tmp_path_factory.mktemp("heracles")
    trk = policy.load_tracker(policy.export_untrained_tracker(root / "trk"))
    gen_path = policy.export_untrained_generator(root / "generator.msgpack")
    base = Runner(trk)
    clips = [c for c in clip_refs(lib, meta)]
    clips = [type(c)(c.name, c.category, c.frames[:150], c.win[:150], c.fps) for c in clips]
    base.warmup(clips[0])
    return base, trk, gen_path, clips


def test_buffer_padding_and_window():
    win = np.arange(30, dtype=np.float32)[:, None] * np.ones((1, WIN.size), np.float32)
    plan = -np.ones((5, WIN.size), np.float32)  # H = 4
    n = hz.buffer_length(4, 10, 2)
    assert n == 11 and hz.buffer_length(10, 10, 2) == 11 and hz.buffer_length(10, 4, 2) == 11
    buf = hz.fill_buffer(plan, win, t0=20, length=n)
    assert buf.shape == (11, WIN.size)
    np.testing.assert_array_equal(buf[:5, 0], -1)
    lib_tail = [25, 26, 27, 28, 29, 29]  # the library continues, clamped at the clip end
    np.testing.assert_array_equal(buf[5:, 0], lib_tail)
    np.testing.assert_array_equal(hz.buffer_window(buf, 20, 21, 10)[:, 0], [-1] * 4 + lib_tail)
    with pytest.raises(ValueError, match="cannot serve"):
        hz.buffer_window(buf, 20, 23, 10)


def test_oracle_planner_loop_equals_library_tracking(env):
    base, trk, _, clips = env
    oracle = Runner(trk, hz.LibraryPlanner(10), observer=base.observer)
    cfg = RolloutConfig(record_windows=True, fall_seconds=float("inf"))
    for clip in clips:
        a = base.run(clip, cfg)
        b = oracle.run(clip, cfg)
        assert b["replans"] == (clip.length + 1) // 2  # 25 Hz
        np.testing.assert_array_equal(a["windows"], b["windows"])
        np.testing.assert_array_equal(a["errors"], b["errors"])  # physics, actions, metrics: identical


def _zero_field_generator(gen_path, **sampler):
    gen = policy.load_generator(gen_path, sampler)
    v = make_model(gen.cfg).apply(gen.params, np.ones((1, 8, 38), np.float32), np.full((1,), 0.5, np.float32),
                                  np.ones((1, 76), np.float32))
    assert float(np.abs(v).max()) == 0.0  # adaLN-Zero: an untrained model's velocity field is exactly 0
    return gen


def test_replan_at_reference_is_near_identity(env):
    base, trk, gen_path, clips = env
    gen = _zero_field_generator(gen_path, t_start=1e-4, noise_scale=0.0)
    planner = hz.Planner(gen, base.observer)
    assert planner.lookahead == gen.cfg.horizon_frames == 10
    run = Runner(trk, planner, observer=base.observer)
    cfg = RolloutConfig(kinematic=True, record_windows=True)  # the robot stays exactly on the reference
    for clip in clips:
        lib_w = base.run(clip, cfg)["windows"]
        her_w = run.run(clip, cfg)["windows"]
        # the plan's ends are exact: frame 0 = the current state (read at replan steps, even t), frame H =
        # the target m = reference at t + H (last window frame at odd t): this pins the buffer timing
        np.testing.assert_allclose(her_w[0::2, 0, J], lib_w[0::2, 0, J], atol=1e-5)
        np.testing.assert_allclose(her_w[1::2, -1, J], lib_w[1::2, -1, J], atol=1e-4)
        # in between: the chord of the reference over 0.2 s, far closer than a one-frame shift of it
        err = np.abs(her_w[..., J] - lib_w[..., J]).mean()
        shifted = np.abs(her_w[:, :-1, J] - lib_w[:, 1:, J]).mean()
        assert err < 0.003 and err < 0.5 * shifted, (clip.name, err, shifted)
        q_err = np.abs(np.abs(np.sum(her_w[..., 3:7] * lib_w[..., 3:7], -1)) - 1).max()
        assert q_err < 1e-4
        np.testing.assert_allclose(her_w[..., 2], lib_w[..., 2], atol=5e-3)  # root height


def test_plan_starts_at_the_current_state(env):
    base, trk, gen_path, clips = env
    gen = _zero_field_generator(gen_path)  # default sampler: warm start at 0.9, full noise
    planner = hz.Planner(gen, base.observer)
    clip = clips[1]
    d = base.data
    base._set_state(clip, 40)
    d.qpos[7:] += 0.1  # off the reference
    import mujoco

    mujoco.mj_forward(base.model, d)
    sim = base.observer.sim_row(d)
    a = planner(sim, clip.win, 40, seed=1)
    b = planner(sim, clip.win, 40, seed=2)
    assert a.shape == (11, WIN.size)
    for p in (a, b):  # inpainting: frame 0 is the robot's state whatever the noise
        np.testing.assert_allclose(p[0, J], d.qpos[7:], atol=1e-5)
        np.testing.assert_allclose(p[0, :3], d.qpos[:3], atol=1e-5)
    assert np.abs(a[1:, J] - b[1:, J]).max() > 1e-3  # the seed matters elsewhere
    np.testing.assert_array_equal(a, planner(sim, clip.win, 40, seed=1))  # deterministic
    ref = FRAME.unpack(clip.frames[40])
    assert np.abs(a[0, J] - ref["joint_pos"]).max() > 0.09


def test_35d_generator_in_the_loop(env, tmp_path):
    base, trk, _, clips = env
    gen = policy.load_generator(policy.export_untrained_generator(tmp_path / "g35.msgpack", state_dim=35),
                                dict(t_start=1e-4, noise_scale=0.0))
    assert gen.cfg.state_dim == 35
    run = Runner(trk, hz.Planner(gen, base.observer), observer=base.observer)
    clip = type(clips[0])(clips[0].name, clips[0].category, clips[0].frames[:30], clips[0].win[:30])
    cfg = RolloutConfig(kinematic=True, record_windows=True)
    her_w = run.run(clip, cfg)["windows"]
    lib_w = base.run(clip, cfg)["windows"]
    np.testing.assert_allclose(her_w[0::2, 0, J], lib_w[0::2, 0, J], atol=1e-5)
    # 35-D: no root position in the state; the plan's root follows the reference velocity into m's position
    np.testing.assert_allclose(her_w[1::2, -1, :3], lib_w[1::2, -1, :3], atol=1e-4)


class _Marked:
    """A planner whose plans are recognisable (every value 7)."""

    horizon_frames = 10

    def __call__(self, sim_row, clip_win, t, seed):
        return np.full((11, WIN.size), 7.0, np.float32)


def test_gated_planner_switches_on_the_root_deviation(env):
    base, *_rest, clips = env
    clip = clips[0]
    sim = np.empty(base.observer.sim_layout.size, np.float32)
    base._set_state(clip, 5)  # the robot exactly on the reference at frame 5
    base.observer.sim_row(base.data, sim)
    near = hz.GatedPlanner(_Marked(), base.observer, height=0.05, tilt=0.2)
    np.testing.assert_array_equal(near(sim, clip.win, 5, 0), hz.LibraryPlanner(10)(sim, clip.win, 5, 0))
    lifted = sim.copy()
    lifted[2] += 0.1  # qpos[2]: the root 0.1 m above the reference
    assert (near(lifted, clip.win, 5, 0) == 7.0).all()
    assert (near.used, near.calls) == (1, 2)
    tilted = sim.copy()
    turn = np.array([np.cos(0.15), np.sin(0.15), 0.0, 0.0])  # 0.3 rad about the root's x axis
    tilted[3:7] = rot.quat_mul(tilted[3:7].astype(np.float64), turn)  # qpos[3:7]: the root orientation
    assert (near(tilted, clip.win, 5, 0) == 7.0).all()
    assert not hz.GatedPlanner(_Marked(), base.observer, height=0.05, tilt=0.35).off_reference(tilted, clip.win[5])
    always = hz.GatedPlanner(_Marked(), base.observer, height=-1.0, tilt=-1.0)
    assert (always(sim, clip.win, 5, 0) == 7.0).all()
    spec = policy.parse_method("H=a+b@gate_height=0.1,gate_tilt=0.3")
    assert (spec.option("gate_height"), spec.option("gate_tilt")) == (0.1, 0.3) and spec.gate() == (0.1, 0.3)
    assert policy.parse_method("H=a+b@gate_tilt=0.3").gate() == (float("inf"), 0.3)
    assert policy.parse_method("H=a+b@t_start=0.3").gate() is None


def test_mjx_gate_plans_only_off_the_reference(env):
    """heracles_jax.generator.loop's gate (the batched evaluator's GatedPlanner): the same two deviations as
    above switch an env to the plan; an env on the reference gets the library buffer, and a batch with no env
    off the reference skips the generator (its buffer is the library's)."""
    import jax
    import jax.numpy as jnp

    from heracles_jax.generator import loop

    *_rest, gen_path, _clips = env
    gen = policy.load_generator(gen_path)
    cl = synthetic.synthetic_clips()
    lib, _ = library.library_from_clips([cl[2], cl[3]], fk="host")
    f = library.get_frame(lib, jnp.asarray([5]))
    on = np.concatenate([f.root_pos[0], f.root_quat[0], f.joint_pos[0]]).astype(np.float32)
    lifted, tilted = on.copy(), on.copy()
    lifted[2] += 0.1
    turn = np.array([np.cos(0.15), np.sin(0.15), 0.0, 0.0])  # 0.3 rad about the root's x axis
    tilted[3:7] = rot.quat_mul(tilted[3:7].astype(np.float64), turn)
    qpos, adr = jnp.asarray(np.stack([on, lifted, tilted])), jnp.arange(7, 36)
    frame, last = jnp.full((3,), 5), jnp.full((3,), int(lib.clip_length[0]) - 1)
    np.testing.assert_array_equal(loop.off_reference(qpos, lib, frame, 0.05, 0.2), [False, True, True])
    np.testing.assert_array_equal(loop.off_reference(qpos, lib, frame, 0.05, 0.35), [False, True, False])
    H, L = gen.cfg.horizon_frames, 12
    keys = loop.episode_keys(gen.cfg, jnp.arange(3), jnp.int32(0))
    gated = jax.jit(lambda q, fr, la, k: loop.gated_buffer((gen.params, gen.stats), gen.cfg, q, adr, lib, fr, la,
                                                           k, H, L, 0.05, 0.2))
    buf, off = gated(qpos, frame, last, keys)
    lib_buf = loop.library_buffer(lib, frame, last, L)
    plan = loop.replan_buffer((gen.params, gen.stats), gen.cfg, loop.robot_state(qpos, adr), lib, frame, last, keys,
                              H, L)
    for k in loop.REF_FIELDS:
        np.testing.assert_allclose(buf[k][0], lib_buf[k][0], atol=1e-6, err_msg=k)
        np.testing.assert_allclose(buf[k][1:], plan[k][1:], rtol=1e-5, atol=1e-5, err_msg=k)
    assert np.abs(np.asarray(plan["joint_pos"][0]) - np.asarray(lib_buf["joint_pos"][0])).max() > 1e-3  # not trivial
    calm, _ = gated(qpos[jnp.asarray([0, 0, 0])], frame, last, keys)
    for k in loop.REF_FIELDS:
        np.testing.assert_allclose(calm[k], lib_buf[k][jnp.asarray([0, 0, 0])], atol=1e-6, err_msg=k)
