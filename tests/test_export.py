"""eval.export: the ONNX tracker / generator graphs against the JAX functions (onnxruntime, <= 1e-5)."""

import pathlib

import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

ort = pytest.importorskip("onnxruntime")
pytest.importorskip("jax2onnx")
onnx = pytest.importorskip("onnx")

from eval import export  # noqa: E402
from eval import export_generator as eg  # noqa: E402
from eval.observe import Observer, frames_to_rows, window_indices  # noqa: E402
from eval.policy import load_tracker  # noqa: E402
from heracles_jax import robot  # noqa: E402
from heracles_jax.motion import load_motions, process  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
TRACKER = ROOT / "checkpoints" / "tracker"
REAL = ROOT / "data_cache" / "test_real.npz"
REAL_CLIP = "fallAndGetUp2_subject3"


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    out = tmp_path_factory.mktemp("onnx") / "policy.onnx"
    motion, clip = ([str(REAL)], REAL_CLIP) if REAL.is_file() else (None, None)
    assert export.main(["--tracker", str(TRACKER), "--out", str(out)] +
                       (["--motion", *motion, "--clip", clip] if motion else [])) == 0
    trk = load_tracker(TRACKER)
    lib, meta = load_motions(motion)
    c = meta.clip_id(clip or meta.clip_names[0])
    s, n = int(lib.clip_start[c]), int(lib.clip_length[c])
    fields = {k: np.asarray(getattr(lib, k)[s:s + n]) for k in process.FRAME_FIELDS}
    sess = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    return out, trk, fields, sess


def _run(sess, obs, t=0.0):
    return sess.run(None, {"obs": obs, "time_step": np.array([[t]], np.float32)})


def _check_actions(trk, sess, obs_dicts):
    shapes = export.actor_obs_shapes(trk)
    for obs in obs_dicts:
        got = _run(sess, export.flatten_obs(obs, shapes))[0]
        want = np.asarray(trk.policy_fn(trk.params, trk.normalizer, {k: jnp.asarray(obs[k]) for k in shapes}))
        np.testing.assert_allclose(got[0], want, atol=1e-5, rtol=0)


def test_layout_and_metadata(exported):
    out, trk, fields, sess = exported
    assert [i.name for i in sess.get_inputs()] == ["obs", "time_step"]
    assert [o.name for o in sess.get_outputs()] == ["actions", *export.REF_OUTPUTS]
    assert sess.get_inputs()[0].shape == [1, 10 * 93 + 10 * 41] and sess.get_inputs()[1].shape == [1, 1]
    meta = {p.key: p.value for p in onnx.load(str(out)).metadata_props}
    for k in ("joint_names", "joint_stiffness", "joint_damping", "default_joint_pos", "action_scale",
              "anchor_body_name", "body_names", "observation_names", "observation_history_lengths",
              "command_names"):
        assert isinstance(meta[k], str) and meta[k], k
    j = robot.joint_arrays()
    assert meta["joint_names"].split(",") == list(robot.JOINT_NAMES)
    np.testing.assert_allclose([float(x) for x in meta["joint_stiffness"].split(",")], j["kp"], rtol=1e-8)
    np.testing.assert_allclose([float(x) for x in meta["action_scale"].split(",")], j["action_scale"], rtol=1e-8)
    assert meta["body_names"].split(",") == list(robot.TRACKED_BODIES) and meta["anchor_body_name"] == "pelvis"
    assert meta["observation_names"] == "proprio_hist,ref_window"
    assert meta["observation_history_lengths"] == "10,10" and meta["command_names"] == "motion"


def test_random_observations(exported):
    _, trk, _, sess = exported
    rng = np.random.default_rng(0)
    shapes = export.actor_obs_shapes(trk)
    _check_actions(trk, sess, [{k: (rng.normal(size=s) * sc).astype(np.float32) for k, s in shapes.items()}
                               for sc in (0.3, 1.0, 3.0)])


def test_real_observations(exported):
    """Observations of real reference frames: at a reset and from a perturbed MuJoCo state (non-reset)."""
    _, trk, fields, sess = exported
    obsr = Observer(trk.env_cfg)
    frames, win = frames_to_rows(fields)
    n, w = frames.shape[0], trk.env_cfg.window
    d = mujoco.MjData(obsr.mj_model)
    rng = np.random.default_rng(1)
    hist = np.zeros((trk.env_cfg.history, 93), np.float32)
    obs_dicts = []
    for t in (0, n // 3, n - 5):
        idx = window_indices(t, n, w)
        obs, hist = obsr.observe(jnp.zeros(obsr.sim_layout.size), frames[t], win[idx], jnp.zeros(29), hist,
                                 reset=True)
        obs_dicts.append(obs)
        d.qpos[:] = fields["qpos"][t] + np.r_[np.zeros(7), 0.05 * rng.normal(size=29)]
        d.qvel[:] = fields["qvel"][t]
        mujoco.mj_forward(obsr.mj_model, d)
        obs, hist = obsr.observe(jnp.asarray(obsr.sim_row(d)), frames[t], win[idx],
                                 jnp.asarray(rng.normal(size=29) * 0.5, jnp.float32), hist)
        obs_dicts.append(obs)
    _check_actions(trk, sess, [{k: np.asarray(v) for k, v in o.items()} for o in obs_dicts])


def test_reference_outputs_indexed_and_clamped(exported):
    _, trk, fields, sess = exported
    n = fields["qpos"].shape[0]
    obs = np.zeros((1, sess.get_inputs()[0].shape[1]), np.float32)
    for t, i in ((0.0, 0), (7.6, 7), (n - 1.0, n - 1), (n + 50.0, n - 1), (-3.0, 0)):
        out = dict(zip(["actions", *export.REF_OUTPUTS], _run(sess, obs, t)))
        for name, field in export._LIB_FIELDS.items():
            np.testing.assert_array_equal(out[name][0], fields[field][i].astype(np.float32), err_msg=name)


def test_cli_bad_input(tmp_path):
    bad = tmp_path / "policy.msgpack"
    bad.write_bytes(b"junk")
    with pytest.raises(SystemExit) as e:
        export.main(["--tracker", str(bad), "--out", str(tmp_path / "p.onnx")])
    assert str(e.value.code).startswith("error: --tracker: ")
    with pytest.raises(SystemExit) as e:
        export.main(["--tracker", str(TRACKER), "--clip", "no_such_clip", "--out", str(tmp_path / "p.onnx")])
    assert "clip 'no_such_clip' is not in the motion library" in str(e.value.code)


def test_generator_replan_graph(tmp_path):
    from heracles_jax.generator import flow
    from heracles_jax.generator.densify import RefFrames
    from heracles_jax.generator.state import RobotState

    gen = eg.load(ROOT / "checkpoints" / "generator")
    sess = ort.InferenceSession(str(eg.write_generator(gen, tmp_path / "generator.onnx")),
                                providers=["CPUExecutionProvider"])
    assert [i.name for i in sess.get_inputs()] == list(eg.INPUTS)
    q0 = robot.joint_arrays()["default_joint_pos"].astype(np.float32)
    rng = np.random.default_rng(2)
    for seed, t in ((0, 0), (3, 14)):
        yaw = rng.uniform(-3, 3)
        quat = np.array([np.cos(yaw / 2), 0.02, 0.03, np.sin(yaw / 2)], np.float32)
        rs = RobotState(root_pos=np.array([0.1, 0.2, 0.75], np.float32), root_quat=quat / np.linalg.norm(quat),
                        joint_pos=(q0 + 0.1 * rng.normal(size=29)).astype(np.float32))
        ref = RefFrames(root_pos=np.array([0.4, 0.1, 0.74], np.float32), root_quat=np.array([1, 0, 0, 0], np.float32),
                        joint_pos=q0, joint_vel=np.zeros(29, np.float32),
                        root_linvel_b=np.array([0.5, 0, 0], np.float32), root_angvel_b=np.zeros(3, np.float32))
        feed = dict(root_pos=rs.root_pos, root_quat=rs.root_quat, joint_pos=rs.joint_pos,
                    ref_root_pos=ref.root_pos, ref_root_quat=ref.root_quat, ref_joint_pos=ref.joint_pos,
                    ref_root_lin_vel_b=ref.root_linvel_b, lookahead=np.array([10.0], np.float32),
                    noise=np.asarray(eg.noise_for(gen, seed, t)))
        got = sess.run(None, feed)
        plan = flow.replan(gen.params, gen.stats, gen.cfg, rs, ref, flow.episode_key(seed, t, gen.cfg.sampler), 10.0)
        for g, f in zip(got, eg._FIELDS):
            want = np.asarray(getattr(plan.frames, f))
            # velocities are cubic-spline derivatives of the keyframes: their float32 rounding (~1e-5 rad
            # after five Euler steps) grows by a few times 1 / keyframe spacing (0.029 s)
            h = gen.cfg.horizon_s / (gen.cfg.num_keyframes - 1)
            tol = 1e-5 * (3.0 / h if "vel" in f else 1.0)
            np.testing.assert_allclose(g, want, atol=tol, rtol=0, err_msg=f)
