"""Generator state space and dataset (Eq. 19-20): canonical frame, segment-length law, keyframes, noise,
normalization, split by clip."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from heracles_jax import robot
from heracles_jax import rotations as rot
from heracles_jax.generator import dataset as ds
from heracles_jax.generator import state as st
from heracles_jax.generator.config import GeneratorConfig

CFG = GeneratorConfig.smoke()
NOISELESS = CFG.replace(data=dataclasses.replace(CFG.data, noisy_state=False, kin_weighting=False))


def ks_stat(samples: np.ndarray, cdf) -> float:
    x = np.sort(samples)
    n = x.shape[0]
    f = cdf(x)
    return float(max(np.max(np.arange(1, n + 1) / n - f), np.max(f - np.arange(n) / n)))


def test_heading_canonical_frame():
    yaw = 0.7
    qz = rot.quat_from_axis_angle(np.array([0, 0, 1.0]), yaw)
    # upright with pitch: the same as the ZYX yaw
    q = rot.quat_mul(qz, rot.quat_from_axis_angle(np.array([0, 1.0, 0]), 0.4))
    assert abs(float(st.heading_yaw(jnp.asarray(q))) - yaw) < 1e-6
    # lying on the back (pelvis x-axis up): the ZYX yaw is degenerate, the lateral-axis heading is not
    back = rot.quat_mul(qz, rot.quat_from_axis_angle(np.array([0, 1.0, 0]), -np.pi / 2))
    assert abs(float(st.heading_yaw(jnp.asarray(back))) - yaw) < 1e-5
    # canonical state of the start: x = y = 0, and invariant to world heading and ground position
    s = st.RobotState(root_pos=jnp.array([1.0, -2.0, 0.7]), root_quat=jnp.asarray(q, jnp.float32),
                      joint_pos=jnp.linspace(-1, 1, 29))
    o, h = st.canonical_frame(s.root_pos, s.root_quat)
    x = st.encode(s, o, h, 38)
    assert x.shape == (38,)
    np.testing.assert_allclose(x[29:31], 0.0, atol=1e-6)
    assert abs(float(x[31]) - 0.7) < 1e-6
    dq = rot.quat_from_axis_angle(np.array([0, 0, 1.0]), -2.1).astype(np.float32)
    s2 = st.RobotState(root_pos=rot.quat_rotate(jnp.asarray(dq), s.root_pos) + jnp.array([5.0, 3.0, 0.0]),
                       root_quat=rot.quat_mul(jnp.asarray(dq), s.root_quat), joint_pos=s.joint_pos)
    o2, h2 = st.canonical_frame(s2.root_pos, s2.root_quat)
    np.testing.assert_allclose(st.encode(s2, o2, h2, 38), x, atol=1e-5)


@pytest.mark.parametrize("dim", [38, 35])
def test_encode_decode_roundtrip(dim):
    rng = np.random.default_rng(dim)
    s = st.RobotState(root_pos=jnp.asarray(rng.normal(size=(5, 3)), jnp.float32),
                      root_quat=jnp.asarray(rot.quat_normalize(rng.normal(size=(5, 4))), jnp.float32),
                      joint_pos=jnp.asarray(rng.normal(size=(5, 29)), jnp.float32))
    o, h = st.canonical_frame(s.root_pos[0], s.root_quat[0])
    x = jax.jit(st.encode, static_argnums=3)(s, o, h, dim)
    assert x.shape == (5, dim)
    back = jax.jit(st.decode, static_argnums=3)(x, o, h, dim)
    np.testing.assert_allclose(back.joint_pos, s.joint_pos, atol=1e-6)
    assert float(jnp.max(rot.quat_angle_error(back.root_quat, s.root_quat))) < 1e-3
    if dim == 38:
        np.testing.assert_allclose(back.root_pos, s.root_pos, atol=1e-5)
    with pytest.raises(ValueError, match="38 or 35"):
        st.encode(s, o, h, 36)


def test_segment_lengths_log_uniform():
    rng = np.random.default_rng(0)
    lo, hi, n = 10.0, 100.0, 20000
    x = ds.sample_segment_lengths(rng, lo, hi, n)
    assert x.min() >= lo and x.max() <= hi
    cdf = lambda v: np.log(v / lo) / np.log(hi / lo)  # noqa: E731
    crit = 1.63 / np.sqrt(n)  # KS, alpha = 0.01
    assert ks_stat(x, cdf) < crit
    assert ks_stat(rng.uniform(lo, hi, n), cdf) > crit  # the check can fail: a uniform law is rejected
    # the same law inside the dataset builder, for starts whose cap is l_max
    m = ds.toy_motion(num_clips=2, seconds=20.0)
    cfg = NOISELESS.replace(data=dataclasses.replace(NOISELESS.data, stride=1, lengths_per_start=4,
                                                     max_segment_s=1.0))
    t = ds.build_tuples(m, [0, 1], cfg, np.random.default_rng(1))
    lmax = cfg.data.max_segment_s * m.fps
    full = t["start"] <= m.clip_length[0] - 1 - lmax
    seg = t["seg_len"][full]
    h = cfg.horizon_frames
    assert seg.shape[0] > 5000 and seg.min() >= h
    assert ks_stat(seg, lambda v: np.log(v / h) / np.log(lmax / h)) < 1.63 / np.sqrt(seg.shape[0])
    # every segment stays inside its clip
    assert np.all(t["start"] + t["seg_len"] <= m.clip_length[t["clip"]] - 1 + 1e-9)


def test_tuples_keyframes_and_end():
    m = ds.toy_motion(num_clips=2, seconds=4.0)
    t = ds.build_tuples(m, [1], NOISELESS, np.random.default_rng(0))
    k, h = NOISELESS.num_keyframes, NOISELESS.horizon_frames
    assert t["key_joint_pos"].shape == (t["start"].shape[0], k, 29)
    assert np.all(t["clip"] == 1) and np.all(t["start"] % NOISELESS.data.stride == 0)
    np.testing.assert_allclose(t["key_joint_pos"][:, 0], t["start_joint_pos"])
    i = 7
    g = m.clip_start[1] + int(t["start"][i])
    np.testing.assert_allclose(t["start_root_pos"][i], m.root_pos[g])
    np.testing.assert_allclose(t["key_joint_pos"][i, -1], m.joint_pos[g + h], atol=1e-6)  # end of horizon
    # a fractional keyframe time interpolates linearly between frames
    tk = h / (k - 1)
    f0, a = int(np.floor(tk)), tk - np.floor(tk)
    np.testing.assert_allclose(t["key_joint_pos"][i, 1],
                               (1 - a) * m.joint_pos[g + f0] + a * m.joint_pos[g + f0 + 1], atol=1e-6)
    # the reference frame lies l frames after the start
    e = t["start"][i] + t["seg_len"][i]
    e0 = int(np.floor(e))
    ae = e - e0
    np.testing.assert_allclose(t["end_joint_pos"][i], (1 - ae) * m.joint_pos[m.clip_start[1] + e0]
                               + ae * m.joint_pos[m.clip_start[1] + e0 + 1], atol=1e-5)


def _data(cfg, m):
    t = ds.build_tuples(m, [0], cfg, np.random.default_rng(0))
    return ds.to_device(t, np.ones((t["clip"].shape[0], cfg.num_keyframes, cfg.state_dim), np.float32))


def test_pairs_invariant_to_world_heading_and_noise_only_on_start():
    m = ds.toy_motion(num_clips=1, seconds=3.0)
    dq = rot.quat_from_axis_angle(np.array([0, 0, 1.0]), 2.5).astype(np.float32)
    m2 = dataclasses.replace(m, root_pos=(rot.quat_rotate(dq, m.root_pos) + np.array([3.0, -4.0, 0.0])
                                          ).astype(np.float32),
                             root_quat=rot.quat_mul(dq, m.root_quat).astype(np.float32))
    d1, d2 = _data(NOISELESS, m), _data(NOISELESS, m2)
    key = jax.random.PRNGKey(0)
    pairs = jax.jit(ds.make_pairs, static_argnames="cfg")
    c1, r1 = pairs(d1, key, cfg=NOISELESS)
    c2, r2 = pairs(d2, key, cfg=NOISELESS)
    np.testing.assert_allclose(c1, c2, atol=2e-4)
    np.testing.assert_allclose(r1, r2, atol=2e-4)
    assert np.all(np.asarray(r1[:, 0]) == 0)
    # with noise: the start half of the condition changes, the reference half does not; r_0 stays 0
    noisy = NOISELESS.replace(data=dataclasses.replace(NOISELESS.data, noisy_state=True))
    cn, rn = pairs(d1, key, cfg=noisy)
    d = NOISELESS.state_dim
    dj = np.asarray(cn[:, :29] - c1[:, :29])
    sj, sp = noisy.data.sigma_joint, noisy.data.sigma_root_pos
    assert 0.8 * sj < dj.std() < 1.2 * sj
    assert np.all(np.asarray(rn[:, 0]) == 0)
    # the reference frame is clean; it is expressed in the (perturbed) start frame, so its joints are equal
    np.testing.assert_allclose(cn[:, d: d + 29], c1[:, d: d + 29], atol=1e-6)
    # root-channel noise is small: start height differs by ~sigma_root_pos
    dz = np.asarray(cn[:, 31] - c1[:, 31])
    assert 0.7 * sp < dz.std() < 1.3 * sp < 0.5 * sj


def test_stats_and_batches():
    m = ds.toy_motion(num_clips=2, seconds=4.0)
    cfg = NOISELESS  # deterministic pairs: the statistics describe exactly the batch below
    data = _data(cfg, m)
    stats = ds.compute_stats(data, jax.random.PRNGKey(0), cfg)
    assert stats.cond_mean.shape == (76,) and stats.res_std.shape == (8, 38)
    assert np.all(np.asarray(stats.res_mean[0]) == 0)
    assert np.all(np.asarray(stats.cond_std) >= cfg.data.min_std_cond)
    assert np.all(np.asarray(stats.res_std) >= cfg.data.min_std_res)
    np.testing.assert_allclose(stats.cond_std[29:31], cfg.data.min_std_cond)  # start x, y: constant 0
    x0, c, w = jax.jit(lambda i, k: ds.make_batch(data, i, k, cfg, stats))(jnp.arange(data.size),
                                                                          jax.random.PRNGKey(0))
    assert np.all(np.asarray(c[:, 29:31]) == 0)
    assert x0.shape == (data.size, 8, 38) and c.shape == (data.size, 76) and w.shape == x0.shape
    assert np.all(np.asarray(x0[:, 0]) == 0)  # normalized zero residual of keyframe 0
    live = np.asarray(stats.res_std[1:, :29]) > cfg.data.min_std_res
    assert live.mean() > 0.9
    np.testing.assert_allclose(np.asarray(x0[:, 1:, :29]).std(0)[live], 1.0, atol=1e-3)
    np.testing.assert_allclose(np.asarray(x0[:, 1:, :29]).mean(0)[live], 0.0, atol=1e-3)
    np.testing.assert_allclose(np.asarray(c[:, :29]).std(0), 1.0, atol=1e-3)  # joint std >> floor


def test_split_by_clip_and_build_dataset(tmp_path):
    tr, va = ds.split_clips(10, 0.2, seed=3)
    assert len(va) == 2 and set(tr) | set(va) == set(range(10)) and not set(tr) & set(va)
    assert len(ds.split_clips(1, 0.2, 0)[1]) == 0
    m = ds.toy_motion(num_clips=4, seconds=3.0)
    train, val, info = ds.build_dataset(m, NOISELESS.replace(data=dataclasses.replace(
        NOISELESS.data, val_fraction=0.25)), seed=0, cache_dir=tmp_path)
    assert len(info.val_clips) == 1 and info.val_clips[0] not in info.train_clips
    assert train.size == info.num_train and val.size == info.num_val > 0
    assert np.all(np.asarray(train.weights) == 1.0)  # kin weighting off
    with pytest.raises(ValueError, match="Hz"):
        ds.build_dataset(dataclasses.replace(m, fps=30.0), NOISELESS)


def test_motion_arrays_validation():
    m = ds.toy_motion(num_clips=1, seconds=1.0)
    with pytest.raises(ValueError, match="joint_pos"):
        dataclasses.replace(m, joint_pos=m.joint_pos[:, :23])
    bad = m.joint_pos.copy()
    bad[3, 4] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        dataclasses.replace(m, joint_pos=bad)
    with pytest.raises(ValueError, match="horizon"):
        ds.build_tuples(dataclasses.replace(m, clip_length=np.array([5])), [0], NOISELESS,
                        np.random.default_rng(0))
    assert robot.NUM_JOINTS == m.joint_pos.shape[1]
