"""eval/getup_test.py without a policy rollout (compile-light): the get-up windows on the synthetic
lie-down-get-up clip, the stood verdict, the sampler's bin phases and the open-loop PD controller's physics
(following a standing reference's joints keeps the robot up with stiff actuators; with its own soft gains it
sinks)."""

import numpy as np
import pytest

from eval import getup_test as G
from heracles_jax import robot
from heracles_jax.motion import library as L
from heracles_jax.motion import synthetic_clips, views


@pytest.fixture(scope="module")
def model():
    return robot.load_mj_model()


@pytest.fixture(scope="module")
def clips(model):
    return synthetic_clips(mj_model=model)


def test_getup_window_starts_before_the_last_ground_frame(model, clips):
    lib, meta = L.library_from_clips(clips, bin_frames=50, fk="host", mj_model=model)
    (seg,) = G.getup_segments(lib, meta, lead_s=0.5, tail_s=2.0)
    c = meta.clip_id("lie_down_get_up")
    assert seg.clip == c and seg.name == "lie_down_get_up@getup0"
    z = np.asarray(lib.root_pos[:, 2])[int(lib.clip_start[c]): int(lib.clip_start[c] + lib.clip_length[c])]
    last_down = int(np.flatnonzero(z < G.DOWN_Z).max())
    (f,) = views.fall_recovery_segments(lib, meta)
    assert seg.start == last_down - 25  # 0.5 s at 50 Hz before the last frame on the ground
    assert seg.end == min(len(z), f.end + 100)
    assert z[seg.start] < 0.65 and z[seg.end - 1] > G.UP_Z  # starts low, ends standing
    assert G.getup_segments(lib, meta, lead_s=100.0)[0].start == 0  # clipped to the clip


def test_stood_and_bin_phases():
    fps = 50.0
    assert G.stood(np.r_[np.full(100, 0.1), np.full(50, 0.75)], fps)
    assert not G.stood(np.r_[np.full(100, 0.1), np.full(49, 0.75), [0.5]], fps)  # one low frame at the end
    assert not G.stood(np.full(30, 0.1), fps)
    assert G.bin_phase(np.full(50, 0.1)) == "down"
    assert G.bin_phase(np.linspace(0.12, 0.5, 50)) == "rise"
    assert G.bin_phase(np.linspace(0.75, 0.4, 50)) == "low"  # a fall, or a crouch
    assert G.bin_phase(np.full(50, 0.78)) == "up"


def test_open_loop_holds_a_standing_reference_only_when_stiff(model, clips):
    # PD targets = the reference joints of a standing clip for 3 s: with 10x stiffer actuators the robot
    # stays up on its feet (gains, actuator order and substeps right); with the robot's own soft gains
    # (BeyondMimic's, made for a policy that balances) it sinks to the floor; the copy leaves the model be
    stand = next(c for c in clips if c.name == "stand")
    q = np.asarray(stand.qpos[:150], np.float64)
    act = np.asarray(robot.robot_spec(model).actuator_ids)
    kp = model.actuator_gainprm[:, 0].copy()
    stiff = G.stiff_model(model, 10.0)
    np.testing.assert_allclose(stiff.actuator_gainprm[:, 0], 10 * kp)
    np.testing.assert_allclose(stiff.actuator_biasprm[:, 1], -10 * kp)
    np.testing.assert_array_equal(model.actuator_gainprm[:, 0], kp)
    z = G.open_loop(stiff, q, 4, act)
    assert G.stood(z, 50.0) and abs(z[-1] - q[-1, 2]) < 0.03
    assert G.open_loop(model, q, 4, act)[-1] < 0.3



def test_training_failures_fire_where_the_training_env_fails(model, clips):
    # the getup test's host-side copy of TrackingEnv._failed (MuJoCo FK, numpy) against the env's own test
    # on the same frames: a robot drifting up and rolling away from a standing reference; with the
    # near-ground relaxation (here over the whole clip: the reference stands below 0.9 m) the height tests
    # fire later and the tilt test is unchanged
    import types

    import jax.numpy as jnp
    import mujoco

    from envs.config import EnvConfig, TerminationConfig
    from envs.tracking import TrackingEnv
    from heracles_jax import rotations as rot

    stand = next(c for c in clips if c.name == "stand")
    q_ref = np.asarray(stand.qpos[:60], np.float64)
    q_rob = q_ref.copy()
    q_rob[:, 2] += np.linspace(0.0, 0.6, 60)
    for t in range(60):
        q_rob[t, 3:7] = np.asarray(rot.quat_mul(rot.quat_from_axis_angle(np.array([1.0, 0, 0]), 0.02 * t),
                                                q_ref[t, 3:7]))
    spec = robot.robot_spec(model)
    d = mujoco.MjData(model)

    def state(q):
        d.qpos[:] = q
        mujoco.mj_kinematics(model, d)
        return types.SimpleNamespace(root_pos=jnp.asarray(q[:3]), root_quat=jnp.asarray(q[3:7]),
                                     body_pos=jnp.asarray(d.xpos[spec.tracked_body_ids]))

    for term in (TerminationConfig(), TerminationConfig(low_ref_z=0.9, low_ref_scale=2.0)):
        env = TrackingEnv(EnvConfig(termination=term), num_envs=1)
        first = G.training_failures(model, q_rob, q_ref, term, spec.end_effector_body_ids)
        env_fails = [bool(env._failed(state(q_rob[t]), state(q_ref[t]), t)) for t in range(60)]
        fired = [v for v in first.values() if v is not None]
        assert fired and min(fired) == env_fails.index(True)
        assert first["root_height"] == int(np.argmax(np.linspace(0.0, 0.6, 60) > 0.25 * term.low_ref_scale))
    with pytest.raises(ValueError, match="low_ref_scale >= 1"):
        TerminationConfig(low_ref_z=0.5, low_ref_scale=0.5)
