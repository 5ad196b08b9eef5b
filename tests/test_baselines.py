"""The baseline policies of the paper's comparison (heracles_jax/baselines.py, heracles_jax/vq.py) and their
`train.tracker --policy` presets: shapes, gradients to every parameter, VQ-VAE assignment / usage / the
straight-through estimator against numpy, and one actor.apply on the env's observation shapes."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from heracles_jax import baselines, checkpoint, vq
from heracles_jax.networks import TrackerNetConfig, actor_obs_keys, make_tracker_networks, param_count
from train import tracker, tracker_policies

B, T, H, D_REF, D_P, D_BM, D_PRIV, A = 6, 10, 10, 41, 93, 160, 250, 29
POLICIES = list(tracker.POLICIES)


def _obs(key, cfg, batch=B):
    k = jax.random.split(key, 4)
    return dict(
        ref_window=jax.random.normal(k[0], (batch, T, D_REF + int(cfg.env.height_obs))),
        proprio_hist=jax.random.normal(k[1], (batch, H, D_P)),
        bm=jax.random.normal(k[2], (batch, D_BM)),
        privileged=jax.random.normal(k[3], (batch, D_PRIV)),
    )


@pytest.fixture(scope="module", params=POLICIES)
def smoke(request):
    cfg = tracker.TrackerConfig.preset_config("smoke", request.param)
    actor, critic = make_tracker_networks(cfg.net)
    obs = _obs(jax.random.PRNGKey(0), cfg)
    params = jax.jit(actor.init)(jax.random.PRNGKey(1), obs)
    return cfg, actor, critic, params, obs


def test_output_shapes(smoke):
    cfg, actor, critic, params, obs = smoke
    mean, log_std, aux = jax.jit(actor.apply)(params, obs)
    assert mean.shape == (B, A) and log_std.shape == (A,) and mean.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(log_std), cfg.net.init_log_std)
    kind, n = cfg.net.policy, cfg.net
    if kind == "ifsq":
        assert aux["recon"].shape == obs["ref_window"].shape and aux["indices"].shape == (B, n.latent_dim)
    elif kind == "vqvae":
        assert aux["recon"].shape == aux["recon_target"].shape == (B, 1, baselines.BM_REF_DIM) == (B, 1, 67)
        assert aux["indices"].shape == aux["vq_codebook"].shape == aux["vq_commit"].shape == (B,)
        assert aux["z_c"].shape == aux["z_q"].shape == (B, n.vq_dim)
        assert params["params"]["codebook"].shape == (n.vq_codes, n.vq_dim)
    elif kind == "ifsq_bm":  # BM reference part + the window's T reference root heights
        assert aux["recon"].shape == aux["recon_target"].shape == (B, 1, 67 + T)
        assert aux["indices"].shape == (B, n.latent_dim)
    else:
        assert aux == {}
    v = critic.apply(critic.init(jax.random.PRNGKey(2), obs), obs)
    assert v.shape == (B,)


def test_unbatched_observation(smoke):
    cfg, actor, _, params, obs = smoke
    one = jax.tree.map(lambda x: x[0], obs)
    mean, _, aux = jax.eval_shape(actor.apply, params, one)
    assert mean.shape == (A,)
    if "recon" in aux:
        assert aux["recon"].shape[:-2] == ()


def test_gradients_reach_every_parameter(smoke):
    cfg, actor, _, params, obs = smoke
    aux_fn = tracker.make_aux_loss(cfg)

    def loss(p):
        mean, log_std, aux = actor.apply(p, obs)
        extra = aux_fn(aux, obs) if aux_fn is not None else 0.0
        return jnp.sum(mean) + jnp.sum(log_std) + extra

    grads = jax.jit(jax.grad(loss))(params)
    flat = jax.tree_util.tree_flatten_with_path(grads)[0]
    assert flat
    dead = [jax.tree_util.keystr(path) for path, g in flat if not np.any(np.asarray(g) != 0)]
    assert not dead, f"no gradient reaches {dead}"
    assert all(np.all(np.isfinite(np.asarray(g))) for _, g in flat)


def test_actor_reads_only_its_observation_keys(smoke):
    cfg, actor, _, params, obs = smoke
    keys = actor_obs_keys(cfg.net.policy)
    mean, _, _ = actor.apply(params, {k: obs[k] for k in keys})
    np.testing.assert_array_equal(np.asarray(mean), np.asarray(actor.apply(params, obs)[0]))


@pytest.mark.parametrize("policy", ["transformer"])
def test_transformer_attends_to_every_token_group(policy):
    cfg = tracker.TrackerConfig.preset_config("smoke", policy)
    actor, _ = make_tracker_networks(cfg.net)
    obs = _obs(jax.random.PRNGKey(3), cfg)
    params = actor.init(jax.random.PRNGKey(4), obs)
    apply = jax.jit(actor.apply)
    base = np.asarray(apply(params, obs)[0])
    for key, idx in (("bm", (slice(None), 0)), ("ref_window", (slice(None), 7, 0)),
                     ("proprio_hist", (slice(None), 2, 0))):
        changed = dict(obs, **{key: obs[key].at[idx].add(1.0)})
        assert not np.allclose(np.asarray(apply(params, changed)[0]), base), key


# ---- VQ-VAE quantizer against numpy ----

def _np_nearest(z, cb):
    return np.argmin(((z[:, None, :] - cb[None, :, :]) ** 2).sum(-1), axis=-1)


def test_nearest_code_and_usage_match_numpy():
    rng = np.random.default_rng(0)
    z = rng.normal(size=(257, 8)).astype(np.float32)
    cb = rng.normal(size=(32, 8)).astype(np.float32)
    idx = np.asarray(vq.nearest_code(jnp.asarray(z), jnp.asarray(cb)))
    np.testing.assert_array_equal(idx, _np_nearest(z.astype(np.float64), cb.astype(np.float64)))
    u = vq.code_usage(jnp.asarray(idx), 32)
    counts = np.bincount(idx, minlength=32)
    np.testing.assert_array_equal(np.asarray(u["counts"]), counts)
    p = counts[counts > 0] / counts.sum()
    np.testing.assert_allclose(float(u["perplexity"]), np.exp(-(p * np.log(p)).sum()), rtol=1e-5)
    assert int(u["unique_codes"]) == (counts > 0).sum()
    np.testing.assert_allclose(float(u["fraction_used"]), (counts > 0).mean())
    one = vq.code_usage(jnp.zeros((10,), jnp.int32), 32)  # one code: perplexity 1
    assert float(one["perplexity"]) == pytest.approx(1.0) and int(one["unique_codes"]) == 1


def _np_sphere(x):
    x = np.asarray(x, np.float64)
    return np.sqrt(x.shape[-1]) * x / np.linalg.norm(x, axis=-1, keepdims=True)


def _vqvae_smoke(vq_norm):
    cfg = tracker.TrackerConfig.preset_config("smoke", "vqvae")
    return dataclasses.replace(cfg, net=dataclasses.replace(cfg.net, vq_norm=vq_norm))


@pytest.mark.parametrize("vq_norm", ["none", "l2"])
def test_vqvae_policy_assignment_and_tracker_code_stats(vq_norm):
    # "l2": the nearest code of the encoder output on the sqrt(d) sphere is the one of highest cosine
    # similarity, and the quantized latent is that normalized code (numpy reference)
    cfg = _vqvae_smoke(vq_norm)
    actor, _ = make_tracker_networks(cfg.net)
    obs = _obs(jax.random.PRNGKey(5), cfg, batch=64)
    params = actor.init(jax.random.PRNGKey(6), obs)
    _, _, aux = actor.apply(params, obs)
    cb = np.asarray(params["params"]["codebook"], np.float64)
    z = np.asarray(aux["z_c"], np.float64)
    idx = np.asarray(aux["indices"])
    if vq_norm == "l2":
        cos = (z / np.linalg.norm(z, axis=-1, keepdims=True)) @ (cb / np.linalg.norm(cb, axis=-1, keepdims=True)).T
        np.testing.assert_array_equal(idx, np.argmax(cos, axis=-1))
        np.testing.assert_allclose(np.asarray(aux["z_q"]), _np_sphere(cb)[idx], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(np.linalg.norm(np.asarray(aux["z_q"]), axis=-1), np.sqrt(cfg.net.vq_dim),
                                   rtol=1e-5)
    else:
        np.testing.assert_array_equal(idx, _np_nearest(z, cb))
        np.testing.assert_array_equal(np.asarray(aux["z_q"]), cb[idx].astype(np.float32))
    assert tracker.code_usage_fn(actor, cfg) is not None
    stats = tracker_policies.code_stats(cfg, aux["indices"])
    assert int(stats["vq/unique_codes"]) == len(np.unique(idx))
    assert float(stats["vq/fraction_used"]) == pytest.approx(len(np.unique(idx)) / cfg.net.vq_codes)


def test_vq_norm_is_every_presets_choice_and_old_configs_keep_the_plain_codebook():
    for preset in ("smoke", "gpu", "paper"):
        assert tracker.TrackerConfig.preset_config(preset, "vqvae").net.vq_norm == "l2"
    d = checkpoint.config_to_dict(tracker.TrackerConfig.preset_config("gpu", "vqvae"))
    del d["net"]["vq_norm"]  # a config.json written before the field existed
    assert tracker.config_from_dict(d).net.vq_norm == "none"
    with pytest.raises(ValueError, match="vq_norm must be 'none' or 'l2'"):
        TrackerNetConfig(policy="vqvae", vq_norm="cosine")
    big = jnp.asarray([[300.0, -400.0, 0.0, 0.0]])  # the sphere keeps the direction at radius sqrt(d)
    np.testing.assert_allclose(np.asarray(vq.sphere(big)), [[1.2, -1.6, 0.0, 0.0]], rtol=1e-6)


def test_straight_through_estimator_and_vq_loss_gradients():
    rng = np.random.default_rng(1)
    z = jnp.asarray(rng.normal(size=(20, 4)), jnp.float32)
    cb = jnp.asarray(rng.normal(size=(7, 4)), jnp.float32)
    z_q, idx, e = vq.vq_quantize(z, cb)
    np.testing.assert_array_equal(np.asarray(z_q), np.asarray(cb)[np.asarray(idx)])  # forward = the code
    g = jnp.asarray(rng.normal(size=z.shape), jnp.float32)
    dz, dcb = jax.vjp(lambda a, c: vq.vq_quantize(a, c)[0], z, cb)[1](g)
    np.testing.assert_array_equal(np.asarray(dz), np.asarray(g))  # straight through: upstream gradient
    np.testing.assert_array_equal(np.asarray(dcb), 0.0)  # the codebook learns from its own loss only
    beta = 0.25

    def loss(a, c):
        _, _, ee = vq.vq_quantize(a, c)
        return vq.vq_loss(*vq.vq_losses(a, ee), beta)

    gz, gc = jax.grad(loss, argnums=(0, 1))(z, cb)
    zn, cn, i = np.asarray(z, np.float64), np.asarray(cb, np.float64), np.asarray(idx)
    diff = cn[i] - zn  # e − z_e
    np.testing.assert_allclose(np.asarray(gz), -2 * beta * diff / diff.size, rtol=1e-5, atol=1e-7)
    ref_gc = np.zeros_like(cn)
    np.add.at(ref_gc, i, 2 * diff / diff.size)
    np.testing.assert_allclose(np.asarray(gc), ref_gc, rtol=1e-5, atol=1e-7)
    value = float(loss(z, cb))
    assert value == pytest.approx((1 + beta) * np.mean(diff**2), rel=1e-5)


def test_grouped_quantizer_matches_numpy_per_group_and_passes_gradients_straight_through():
    rng = np.random.default_rng(2)
    z = rng.normal(size=(33, 3, 4)).astype(np.float32)  # 3 groups of 4 channels
    cb = rng.normal(size=(3, 9, 4)).astype(np.float32)  # a codebook of 9 codes per group
    z_q, idx, e = vq.vq_quantize_groups(jnp.asarray(z), jnp.asarray(cb))
    assert z_q.shape == z.shape and idx.shape == (33, 3)
    for g in range(3):
        np.testing.assert_array_equal(np.asarray(idx[:, g]), _np_nearest(z[:, g].astype(np.float64), cb[g]))
        np.testing.assert_array_equal(np.asarray(z_q[:, g]), cb[g][np.asarray(idx[:, g])])
    gz = jnp.asarray(rng.normal(size=z.shape), jnp.float32)
    dz, dcb = jax.vjp(lambda a, c: vq.vq_quantize_groups(a, c)[0], jnp.asarray(z), jnp.asarray(cb))[1](gz)
    np.testing.assert_array_equal(np.asarray(dz), np.asarray(gz))
    np.testing.assert_array_equal(np.asarray(dcb), 0.0)
    flat = np.asarray(vq.flat_code_indices(idx, 9, 3))
    np.testing.assert_array_equal(flat, np.asarray(idx) + 9 * np.arange(3))  # group g's codes at g·K + k
    with pytest.raises(ValueError, match="does not match codebook"):
        vq.vq_quantize_groups(jnp.asarray(z), jnp.asarray(cb[:2]))


@pytest.mark.parametrize("vq_norm", ["none", "l2"])
def test_grouped_vqvae_policy_codes_losses_and_usage(vq_norm):
    cfg = _vqvae_smoke(vq_norm)
    cfg = dataclasses.replace(cfg, net=dataclasses.replace(cfg.net, vq_groups=2))  # vq_dim 8: 2 groups of 4
    actor, _ = make_tracker_networks(cfg.net)
    obs = _obs(jax.random.PRNGKey(9), cfg, batch=64)
    params = actor.init(jax.random.PRNGKey(10), obs)
    assert params["params"]["codebook"].shape == (2, cfg.net.vq_codes, 4)
    _, _, aux = actor.apply(params, obs)
    cb = np.asarray(params["params"]["codebook"], np.float64)
    z = np.asarray(aux["z_c"], np.float64).reshape(64, 2, 4)
    idx = np.asarray(aux["indices"])
    assert idx.shape == (64, 2) and aux["z_q"].shape == (64, 8)
    if vq_norm == "l2":
        cb, z = _np_sphere(cb), _np_sphere(z)  # each group on its own sphere of radius sqrt(4)
    e = np.stack([cb[g][idx[:, g]] for g in range(2)], axis=1)
    for g in range(2):
        np.testing.assert_array_equal(idx[:, g], _np_nearest(z[:, g], cb[g]))
    np.testing.assert_allclose(np.asarray(aux["z_q"]), e.reshape(64, 8), rtol=1e-5, atol=1e-6)
    r, t = np.asarray(aux["recon"]), np.asarray(obs["bm"])[:, None, :67]
    expected = np.mean(((r - t) ** 2).sum(-1)) + (1 + cfg.net.vq_beta) * np.mean((e - z) ** 2)
    assert float(tracker.make_aux_loss(cfg)(aux, obs)) == pytest.approx(expected, rel=1e-5)
    stats = tracker_policies.code_stats(cfg, aux["indices"])
    used = len(np.unique(idx[:, 0])) + len(np.unique(idx[:, 1]))
    assert int(stats["vq/unique_codes"]) == used
    assert float(stats["vq/fraction_used"]) == pytest.approx(used / (2 * cfg.net.vq_codes))
    grads = jax.grad(lambda p: tracker.make_aux_loss(cfg)(actor.apply(p, obs)[2], obs))(params)
    assert float(jnp.abs(grads["params"]["codebook"]).sum()) > 0  # the codebook loss reaches the codes


@pytest.mark.parametrize("vq_norm", ["none", "l2"])
def test_vqvae_aux_loss_is_recon_plus_codebook_plus_beta_commitment(vq_norm):
    cfg = _vqvae_smoke(vq_norm)
    actor, _ = make_tracker_networks(cfg.net)
    obs = _obs(jax.random.PRNGKey(7), cfg)
    params = actor.init(jax.random.PRNGKey(8), obs)
    _, _, aux = actor.apply(params, obs)
    r, t = np.asarray(aux["recon"]), np.asarray(obs["bm"])[:, None, :67]
    cb, z = np.asarray(params["params"]["codebook"], np.float64), np.asarray(aux["z_c"], np.float64)
    if vq_norm == "l2":
        cb, z = _np_sphere(cb), _np_sphere(z)
    d = cb[np.asarray(aux["indices"])] - z
    expected = np.mean(((r - t) ** 2).sum(-1)) + (1 + cfg.net.vq_beta) * np.mean(d**2)
    assert float(tracker.make_aux_loss(cfg)(aux, obs)) == pytest.approx(expected, rel=1e-5)
    if vq_norm == "l2":  # on the sphere each term is 2·(1 − cos) ≤ 4 per vector, however large z_c grows
        assert np.all(np.asarray(aux["vq_commit"]) <= 4.0 + 1e-5)


def test_ifsq_bm_reads_height_features_and_refuses_a_window_without_them():
    obs = dict(bm=jnp.arange(160.0)[None], ref_window=jnp.ones((1, T, 42)).at[..., -1].set(7.0))
    r = np.asarray(baselines.bm_reference(obs, height=True))
    assert r.shape == (1, 1, 77)
    np.testing.assert_array_equal(r[0, 0, :67], np.arange(67.0))
    np.testing.assert_array_equal(r[0, 0, 67:], 7.0)
    np.testing.assert_array_equal(np.asarray(baselines.bm_proprio(obs))[0], np.arange(67.0, 160.0))
    with pytest.raises(ValueError, match="height_obs"):
        baselines.bm_reference(dict(obs, ref_window=jnp.ones((1, T, 41))), height=True)


# ---- presets ----

def test_preset_sizes_follow_tab3():
    paper, gpu = TrackerNetConfig.paper("mlp"), TrackerNetConfig.gpu("mlp")
    assert paper.mlp_actor_hidden == (4096, 2048, 1024, 512, 256)
    assert param_count_of(gpu) < param_count_of(paper)
    p = TrackerNetConfig.paper("transformer")
    assert (p.tf_dim, p.tf_heads, p.tf_layers, p.tf_head_hidden) == (512, 4, 3, (2048, 1024, 256))
    assert p.tf_tokenizer_hidden + (p.tf_dim,) == (512, 512)
    v = TrackerNetConfig.paper("vqvae")
    assert (v.vq_codes, v.vq_dim) == (10240, 512)
    for name, (kind, bm, height) in tracker.POLICIES.items():
        cfg = tracker.TrackerConfig.preset_config("gpu", name)
        assert (cfg.net.policy, cfg.env.bm_obs, cfg.env.height_obs) == (kind, bm, height)
    with pytest.raises(ValueError, match="tf_heads"):
        TrackerNetConfig(tf_dim=30, tf_heads=4)
    with pytest.raises(ValueError, match="unknown policy"):
        tracker.TrackerConfig.preset_config("smoke", "resnet")


def param_count_of(net_cfg, height=False):
    actor, _ = make_tracker_networks(net_cfg)
    obs = dict(ref_window=jax.ShapeDtypeStruct((1, T, D_REF + int(height)), jnp.float32),
               proprio_hist=jax.ShapeDtypeStruct((1, H, D_P), jnp.float32),
               bm=jax.ShapeDtypeStruct((1, D_BM), jnp.float32))
    return param_count(jax.eval_shape(actor.init, jax.ShapeDtypeStruct((2,), jnp.uint32), obs))


@pytest.mark.parametrize("policy", POLICIES)
def test_cli_policy_flag(policy, tmp_path):
    a = tracker.parse(["--policy", policy, "--preset", "gpu", "--out", str(tmp_path)])
    assert a.cfg == tracker.TrackerConfig.preset_config("gpu", policy)


def test_cli_vq_norm_flag(tmp_path, capsys):
    # the plain codebook stays reachable for new VQ-VAE runs (the ablation of the divergence), nowhere else
    a = tracker.parse(["--policy", "vqvae", "--preset", "gpu", "--vq-norm", "none", "--out", str(tmp_path)])
    assert a.cfg.net.vq_norm == "none"
    assert dataclasses.replace(a.cfg, net=dataclasses.replace(a.cfg.net, vq_norm="l2")) == \
        tracker.TrackerConfig.preset_config("gpu", "vqvae")  # the flag changes nothing else
    a = tracker.parse(["--policy", "vqvae", "--preset", "gpu", "--vq-groups", "8", "--out", str(tmp_path)])
    assert a.cfg.net.vq_groups == 8 and tracker.TrackerConfig.preset_config("paper", "vqvae").net.vq_groups == 1
    for argv, msg in ((["--policy", "mlp", "--vq-norm", "l2"], "--vq-norm is a setting of --policy vqvae"),
                      (["--continue", str(tmp_path), "--vq-norm", "l2"], "--vq-norm cannot change it"),
                      (["--policy", "ifsq", "--vq-groups", "2"], "--vq-groups is a setting of --policy vqvae"),
                      (["--policy", "vqvae", "--preset", "gpu", "--vq-groups", "3"],
                       "vq_groups (3) must be >= 1 and divide the latent width (64)"),
                      (["--continue", str(tmp_path), "--vq-groups", "2"], "--vq-groups cannot change it")):
        with pytest.raises(SystemExit):
            tracker.parse(argv + ["--out", str(tmp_path / "o")])
        assert msg in capsys.readouterr().err


# ---- on the env's observations ----

@pytest.fixture(scope="module")
def env_obs_shapes():
    """obs shapes of the env's reset for each (bm_obs, height_obs), from jax.eval_shape (no compile)."""
    from envs.config import EnvConfig
    from envs.tracking import TrackingEnv
    from heracles_jax.motion import default_library, uniform_bin_probs

    lib, _ = default_library()
    cache = {}

    def shapes(bm, height):
        if (bm, height) not in cache:
            env = TrackingEnv(EnvConfig.smoke(bm_obs=bm, height_obs=height), num_envs=2)
            state = jax.eval_shape(env.reset, jax.random.PRNGKey(0), uniform_bin_probs(lib), env.make_params(lib))
            cache[bm, height] = state.obs
        return cache[bm, height]

    return shapes


@pytest.mark.parametrize("policy", POLICIES)
def test_actor_runs_on_env_observations(policy, env_obs_shapes):
    cfg = tracker.TrackerConfig.preset_config("smoke", policy)
    spec = env_obs_shapes(cfg.env.bm_obs, cfg.env.height_obs)
    assert set(actor_obs_keys(cfg.net.policy)) <= set(spec)
    if cfg.env.bm_obs:
        assert spec["bm"].shape == (2, baselines.BM_DIM) and baselines.BM_REF_DIM + D_P == baselines.BM_DIM
    actor, critic = make_tracker_networks(cfg.net)
    keys = jax.random.split(jax.random.PRNGKey(9), len(spec))
    obs = {k: jax.random.normal(kk, s.shape, s.dtype) for kk, (k, s) in zip(keys, sorted(spec.items()))}
    params = actor.init(jax.random.PRNGKey(10), obs)
    mean, log_std, _ = jax.jit(actor.apply)(params, obs)
    assert mean.shape == (2, A) and np.all(np.isfinite(np.asarray(mean)))
    assert critic.apply(critic.init(jax.random.PRNGKey(11), obs), obs).shape == (2,)
