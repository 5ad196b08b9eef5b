"""train/quantizer_capacity.py: the supervised reconstruction test of the BM encoder–quantizer–decoder."""

import math
import types

import jax
import numpy as np
import pytest

from heracles_jax import baselines, networks
from train import quantizer_capacity as qc


def _fake_library(frames: int = 400, clips: int = 20, seed: int = 0):
    rng = np.random.default_rng(seed)
    return types.SimpleNamespace(joint_pos=rng.normal(size=(frames, 29)), joint_vel=rng.normal(size=(frames, 29)),
                                 frame_clip=np.repeat(np.arange(clips), frames // clips))


def test_reference_features_and_split():
    lib = _fake_library()
    r, clip = qc.reference_features(lib)
    assert r.shape == (400, baselines.BM_REF_DIM)
    np.testing.assert_allclose(r[:, :29], lib.joint_pos, rtol=1e-6)
    np.testing.assert_allclose(r[:, 29:58], lib.joint_vel, rtol=1e-6)
    # anchor at perfect tracking: position 0, Rot6D of the identity (first two columns of I)
    np.testing.assert_array_equal(r[0, 58:], [0, 0, 0, 1, 0, 0, 0, 1, 0])
    train, test = qc.normalized_split(r, clip)
    assert test.shape[0] == 2 * 20 and train.shape[0] == 400 - 40  # clips 0 and 10 held out
    np.testing.assert_allclose(train.mean(0), 0.0, atol=1e-5)
    np.testing.assert_allclose(train[:, :58].std(0), 1.0, rtol=1e-4)
    np.testing.assert_array_equal(train[:, 58:], 0.0)  # constant features carry nothing
    np.testing.assert_array_equal(test[:, 58:], 0.0)


def test_capacity_bits():
    assert qc.capacity_bits(networks.TrackerNetConfig.smoke("vqvae")) == 4.0  # one code of 16
    assert math.isclose(qc.capacity_bits(networks.TrackerNetConfig.smoke("ifsq_bm")), 8 * math.log2(5))


def test_fit_learns_and_a_one_code_quantizer_carries_less_than_ifsq():
    # frames on a smooth 3-D manifold in the 58 joint features: 16 codes (4 bits) cannot tell them apart
    # as finely as 8 iFSQ channels of 5 levels (18.6 bits)
    rng = np.random.default_rng(1)
    u = rng.uniform(-1, 1, size=(3000, 3))
    x = np.concatenate([np.sin(u @ rng.normal(size=(3, 58))), np.zeros((3000, 9))], -1)
    x = ((x - x.mean(0)) / np.maximum(x.std(0), 1e-2)).astype(np.float32)
    rows = {p: qc.fit(networks.TrackerNetConfig.smoke(p), x[:2500], x[2500:], steps=300, batch=256, lr=3e-3,
                      key=jax.random.PRNGKey(0), log_every=300) for p in ("vqvae", "ifsq_bm")}
    for m in rows.values():
        assert 0.0 < m["unexplained"] < 0.9  # better than predicting the mean (1.0)
    assert rows["ifsq_bm"]["unexplained"] < 0.5 * rows["vqvae"]["unexplained"]
    assert 0.0 < rows["vqvae"]["vq/fraction_used"] <= 1.0
    md = qc.markdown(rows).splitlines()
    assert len(md) == 4 and md[2].startswith("| vqvae | 4.0 |")
    assert f"| {rows['ifsq_bm']['unexplained']:.3f} |" in md[3]


def test_capacity_module_is_the_trackers_actor_without_heights_and_refuses_other_policies(capsys):
    net = networks.TrackerNetConfig.smoke("ifsq_bm")
    module = qc.capacity_module(net)
    assert module.height is False and module.quantizer == "ifsq"
    assert module.clone(height=True) == networks.make_tracker_networks(net)[0]  # all else the tracker's
    with pytest.raises(ValueError, match="policy 'mlp' has no BM encoder"):
        qc.capacity_module(networks.TrackerNetConfig.smoke("mlp"))
    with pytest.raises(SystemExit):
        qc.main(["--motions", "none.npz", "--out", "o", "--only", "iFSQ"])
    assert "--only: no variant named 'iFSQ'" in capsys.readouterr().err
