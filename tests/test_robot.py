"""The G1 model: compiles in MuJoCo and MJX, matches robot.py, stands on its feet and can lie down."""

import importlib.util
import pathlib

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from heracles_jax import robot, sim

ROOT = pathlib.Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def model():
    m = robot.load_mj_model()
    return m, robot.robot_spec(m)


def _settle(m, qpos, ctrl, seconds):
    d = mujoco.MjData(m)
    d.qpos[:] = qpos
    d.ctrl[:] = ctrl
    mujoco.mj_forward(m, d)
    for _ in range(round(seconds / m.opt.timestep)):
        mujoco.mj_step(m, d)
    return d


def test_generated_xml_is_current():
    spec = importlib.util.spec_from_file_location("gen", ROOT / "models/g1/generate.py")
    gen = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gen)
    assert (ROOT / "models/g1/g1.xml").read_text() == gen.generate(), "run python models/g1/generate.py"


def test_structure_matches_robot_py(model):
    m, s = model
    assert m.nu == robot.NUM_JOINTS == 29
    assert m.nq == robot.QPOS_SIZE and m.nv == robot.QVEL_SIZE
    assert m.jnt_type[0] == mujoco.mjtJoint.mjJNT_FREE
    # Actuator i drives spec joint i.
    names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, m.actuator_trnid[i, 0]) for i in range(m.nu)]
    assert tuple(names) == robot.JOINT_NAMES
    assert np.array_equal(s.actuator_ids, np.arange(29))
    # Gains, damping, effort and armature in the MJCF equal robot.py's.
    np.testing.assert_allclose(m.actuator_gainprm[:, 0], s.kp, rtol=1e-5)
    np.testing.assert_allclose(-m.actuator_biasprm[:, 1], s.kp, rtol=1e-5)
    np.testing.assert_allclose(-m.actuator_biasprm[:, 2], s.kd, rtol=1e-5)
    np.testing.assert_allclose(m.actuator_forcerange[:, 1], s.effort_limit)
    np.testing.assert_allclose(m.dof_armature[s.dof_adr], s.armature, rtol=1e-6)
    # kp = armature·ω² with ω = 2π·10 Hz (spec §2), e.g. the knee's 7520-22 motor.
    knee = robot.JOINT_NAMES.index("left_knee_joint")
    assert s.kp[knee] == pytest.approx(0.025101925 * (20 * np.pi) ** 2)
    assert s.action_scale[knee] == pytest.approx(0.25 * 139 / s.kp[knee])
    assert 30.0 <= m.body_mass.sum() <= 36.0
    assert m.opt.timestep == pytest.approx(0.005)
    np.testing.assert_allclose(s.joint_lower, m.jnt_range[1:, 0])
    assert len(s.tracked_body_ids) == 14 and len(set(s.tracked_body_ids.tolist())) == 14


def test_contacts_are_robot_vs_floor_only(model):
    m, s = model
    d = mujoco.MjData(m)
    # A tangle of joints with the robot in the air: no self-contact may appear.
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = s.default_qpos.copy()
        q[2] = 2.0
        q[7:] = rng.uniform(s.joint_lower, s.joint_upper)
        d.qpos[:] = q
        mujoco.mj_forward(m, d)
        assert d.ncon == 0
    assert len(s.foot_geom_ids) == 8 and len(s.body_contact_geom_ids) == 11


def test_standing_on_pd_cpu(model):
    m, s = model
    q0 = s.default_qpos.copy()
    q0[2] += 0.002
    d = _settle(m, q0, s.default_joint_pos, 0.3)
    assert abs(d.qpos[2] - q0[2]) < 0.03
    assert -d.xmat[s.root_body_id].reshape(3, 3)[2, 2] < -0.99  # projected gravity z
    foot = set(s.foot_geom_ids.tolist())
    n_foot = sum(1 for i in range(d.ncon) if {d.contact[i].geom1, d.contact[i].geom2} & foot)
    assert n_foot >= 4


def test_standing_mjx_matches_cpu(model):
    m, s = model
    q0 = s.default_qpos.copy()
    q0[2] += 0.002
    cpu = _settle(m, q0, s.default_joint_pos, 0.3)
    mx = sim.put_model(m)
    qs = jnp.tile(jnp.asarray(q0, jnp.float32), (4, 1))

    @jax.jit
    @jax.vmap
    def run(q):
        d = sim.make_data(mx, q)
        ctrl = jnp.asarray(s.default_joint_pos, jnp.float32)
        d = jax.lax.fori_loop(0, 15, lambda _, d: sim.control_step(mx, d, ctrl), d)
        return d.qpos

    out = np.asarray(run(qs))
    assert np.all(np.isfinite(out))
    np.testing.assert_allclose(out[:, 2], cpu.qpos[2], atol=0.01)


@pytest.mark.parametrize("sign", [1, -1], ids=["supine", "prone"])
def test_lying_settles_on_body_geoms(model, sign):
    m, s = model
    q = s.default_qpos.copy()
    q[2] = 0.15
    q[3:7] = [np.cos(sign * np.pi / 4), 0, np.sin(sign * np.pi / 4), 0]  # ±90° about y
    d = _settle(m, q, s.default_joint_pos, 1.0)
    assert min(d.contact[i].dist for i in range(d.ncon)) > -0.02
    foot_bodies = set(s.foot_body_ids.tolist())
    pairs = [(d.contact[i].geom1, d.contact[i].geom2) for i in range(d.ncon)]
    touching = {int(m.geom_bodyid[g]) for pair in pairs for g in pair}
    touching -= {0} | foot_bodies
    assert len(touching) >= 3, [m.body(b).name for b in touching]
