"""Tracker networks: shapes per preset, parameter counts, iFSQ grid, reconstruction learning, gradients."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from heracles_jax.networks import (
    MLP,
    IFSQPolicy,
    TrackerNetConfig,
    make_tracker_networks,
    param_count,
    recon_loss,
)

B, T, D_REF, H, D_P, D_BM, D_PRIV, A = 16, 10, 41, 10, 93, 160, 250, 29


def _obs(key, batch=B):
    k = jax.random.split(key, 4)
    return dict(
        ref_window=jax.random.normal(k[0], (batch, T, D_REF)),
        proprio_hist=jax.random.normal(k[1], (batch, H, D_P)),
        bm=jax.random.normal(k[2], (batch, D_BM)),
        privileged=jax.random.normal(k[3], (batch, D_PRIV)),
    )


def _mlp_count(d_in, widths):
    dims = (d_in,) + tuple(widths)
    return sum(a * b + b for a, b in zip(dims[:-1], dims[1:]))


@pytest.fixture(scope="module")
def smoke_ifsq():
    cfg = TrackerNetConfig.smoke()
    actor, critic = make_tracker_networks(cfg)
    obs = _obs(jax.random.PRNGKey(0))
    params = jax.jit(actor.init)(jax.random.PRNGKey(1), obs)
    return cfg, actor, params, obs, jax.jit(actor.apply)


def test_smoke_ifsq_shapes_and_log_std(smoke_ifsq):
    cfg, actor, params, obs, apply = smoke_ifsq
    mean, log_std, aux = apply(params, obs)
    assert mean.shape == (B, A) and log_std.shape == (A,)
    np.testing.assert_array_equal(np.asarray(log_std), np.full(A, cfg.init_log_std, np.float32))
    assert aux["recon"].shape == (B, T, D_REF)
    assert aux["z_c"].shape == aux["z_q"].shape == aux["indices"].shape == (B, cfg.latent_dim)
    assert np.all(np.isfinite(np.asarray(mean)))
    # parameter layout follows the config (input dims read from the observation)
    p = params["params"]
    assert p["encoder"]["dense_0"]["kernel"].shape == (T * D_REF, cfg.encoder_hidden[0])
    assert p["action_decoder"]["dense_0"]["kernel"].shape == (cfg.latent_dim + H * D_P, cfg.action_hidden[0])
    expect = (_mlp_count(T * D_REF, cfg.encoder_hidden + (cfg.latent_dim,))
              + _mlp_count(cfg.latent_dim, cfg.recon_hidden + (T * D_REF,))
              + _mlp_count(cfg.latent_dim + H * D_P, cfg.action_hidden + (A,)) + A)
    assert param_count(params) == expect


def test_z_q_on_grid_and_consistent_with_indices(smoke_ifsq):
    cfg, _, params, obs, apply = smoke_ifsq
    _, _, aux = apply(params, obs)
    idx, z_q = np.asarray(aux["indices"]), np.asarray(aux["z_q"])
    grid = np.linspace(-1, 1, cfg.levels).astype(np.float32)
    assert idx.min() >= 0 and idx.max() <= cfg.levels - 1
    np.testing.assert_array_equal(z_q, grid[idx])
    assert len(np.unique(idx)) > 1  # the random init does not collapse every channel onto one level


def test_smoke_mlp_actor_and_critic_shapes():
    cfg = TrackerNetConfig.smoke(policy="mlp")
    actor, critic = make_tracker_networks(cfg)
    obs = _obs(jax.random.PRNGKey(2))
    pa = jax.jit(actor.init)(jax.random.PRNGKey(3), obs)
    pc = jax.jit(critic.init)(jax.random.PRNGKey(4), obs)
    mean, log_std, aux = jax.jit(actor.apply)(pa, obs)
    v = jax.jit(critic.apply)(pc, obs)
    assert mean.shape == (B, A) and log_std.shape == (A,) and aux == {} and v.shape == (B,)
    assert param_count(pa) == _mlp_count(D_BM, cfg.mlp_actor_hidden + (A,)) + A
    assert param_count(pc) == _mlp_count(D_PRIV, cfg.critic_hidden + (1,))
    # the critic reads only `privileged`, the MLP actor only `bm`
    obs2 = dict(obs, bm=obs["bm"] + 1.0)
    np.testing.assert_array_equal(np.asarray(jax.jit(critic.apply)(pc, obs2)), np.asarray(v))
    assert not np.allclose(np.asarray(jax.jit(actor.apply)(pa, obs2)[0]), np.asarray(mean))


@pytest.mark.parametrize("preset", ["gpu", "paper"])
@pytest.mark.parametrize("policy", ["ifsq", "mlp"])
def test_large_presets_shapes_via_eval_shape(preset, policy):
    cfg = getattr(TrackerNetConfig, preset)(policy=policy)
    actor, critic = make_tracker_networks(cfg)
    obs = jax.eval_shape(lambda: _obs(jax.random.PRNGKey(0), batch=4))
    key = jax.ShapeDtypeStruct((2,), jnp.uint32)
    pa = jax.eval_shape(actor.init, key, obs)
    pc = jax.eval_shape(critic.init, key, obs)
    mean, log_std, aux = jax.eval_shape(actor.apply, pa, obs)
    v = jax.eval_shape(critic.apply, pc, obs)
    assert mean.shape == (4, A) and log_std.shape == (A,) and v.shape == (4,)
    assert param_count(pc) == _mlp_count(D_PRIV, cfg.critic_hidden + (1,))
    if policy == "ifsq":
        assert aux["recon"].shape == (4, T, D_REF) and aux["indices"].shape == (4, cfg.latent_dim)
    else:
        assert param_count(pa) == _mlp_count(D_BM, cfg.mlp_actor_hidden + (A,)) + A


def test_paper_preset_matches_tab3_and_analytic_count():
    cfg = TrackerNetConfig.paper(policy="mlp")
    assert cfg.mlp_actor_hidden == (4096, 2048, 1024, 512, 256) == cfg.critic_hidden
    actor, _ = make_tracker_networks(cfg)
    pa = jax.eval_shape(actor.init, jax.ShapeDtypeStruct((2,), jnp.uint32),
                        jax.eval_shape(lambda: _obs(jax.random.PRNGKey(0), batch=1)))
    analytic = (D_BM * 4096 + 4096 + 4096 * 2048 + 2048 + 2048 * 1024 + 1024 + 1024 * 512 + 512
                + 512 * 256 + 256 + 256 * A + A + A)
    assert param_count(pa) == analytic
    assert TrackerNetConfig.paper().levels == 9 and TrackerNetConfig.paper().latent_dim == 32


def test_recon_loss_formula():
    rng = np.random.default_rng(0)
    r, m = rng.normal(size=(2, 3, 5, 7)), rng.normal(size=(2, 3, 5, 7))
    ref = np.mean([np.mean([np.sum((r[i, j, k] - m[i, j, k]) ** 2) for k in range(5)])
                   for i in range(2) for j in range(3)])
    assert float(recon_loss(jnp.asarray(r), jnp.asarray(m))) == pytest.approx(ref, rel=1e-5)


def test_recon_loss_falls_when_training_the_recon_path(smoke_ifsq):
    _, actor, params, obs, _ = smoke_ifsq
    # structured (low-rank, zero-mean) reference windows: learnable only by encoding each sample
    k1, k2 = jax.random.split(jax.random.PRNGKey(5))
    u = jax.random.normal(k1, (64, 3))
    basis = jax.random.normal(k2, (3, T * D_REF))
    batch = dict(ref_window=(u @ basis).reshape(64, T, D_REF), proprio_hist=jnp.zeros((64, H, D_P)))
    opt = optax.adam(3e-3)

    def loss_fn(p):
        return recon_loss(actor.apply(p, batch)[2]["recon"], batch["ref_window"])

    @functools.partial(jax.jit, static_argnums=1)
    def train(p, freeze_encoder):
        def step(carry, _):
            p, s = carry
            loss, g = jax.value_and_grad(loss_fn)(p)
            if freeze_encoder:
                g = {"params": dict(g["params"], encoder=jax.tree_util.tree_map(jnp.zeros_like,
                                                                              g["params"]["encoder"]))}
            upd, s = opt.update(g, s, p)
            return (optax.apply_updates(p, upd), s), loss

        (p, _), losses = jax.lax.scan(step, (p, opt.init(p)), None, length=200)
        return losses[0], loss_fn(p)

    initial, final = (float(x) for x in train(params, False))
    _, final_frozen = (float(x) for x in train(params, True))
    print(f"recon loss {initial:.3f} -> {final:.3f} (encoder frozen: {final_frozen:.3f})")
    assert final < 0.5 * initial, (initial, final)
    # the encoder learns through the straight-through rounding and that matters for reconstruction
    assert final < 0.8 * final_frozen, (final, final_frozen)


def test_gradients_flow_through_straight_through_to_the_encoder(smoke_ifsq):
    _, actor, params, obs, _ = smoke_ifsq

    def rec(p):
        return recon_loss(actor.apply(p, obs)[2]["recon"], obs["ref_window"])

    g = jax.jit(jax.grad(rec))(params)["params"]
    enc_norm = sum(float(jnp.sum(jnp.abs(x))) for x in jax.tree_util.tree_leaves(g["encoder"]))
    assert enc_norm > 0.0
    assert all(float(jnp.max(jnp.abs(x))) == 0.0 for x in jax.tree_util.tree_leaves(g["action_decoder"]))
    # the action head also trains the encoder (PPO loss through the shared encoder)
    ga = jax.jit(jax.grad(lambda p: jnp.sum(actor.apply(p, obs)[0] ** 2)))(params)["params"]
    assert sum(float(jnp.sum(jnp.abs(x))) for x in jax.tree_util.tree_leaves(ga["encoder"])) > 0.0
    assert all(float(jnp.max(jnp.abs(x))) == 0.0 for x in jax.tree_util.tree_leaves(ga["recon_decoder"]))


def test_action_mean_depends_on_proprio_and_ref_window(smoke_ifsq):
    _, _, params, obs, apply = smoke_ifsq
    mean = np.asarray(apply(params, obs)[0])
    key = jax.random.PRNGKey(9)
    obs_p = dict(obs, proprio_hist=obs["proprio_hist"] + jax.random.normal(key, obs["proprio_hist"].shape))
    obs_r = dict(obs, ref_window=obs["ref_window"] + 3.0 * jax.random.normal(key, obs["ref_window"].shape))
    mean_p, _, aux_p = apply(params, obs_p)
    mean_r, _, aux_r = apply(params, obs_r)
    assert np.all(np.abs(np.asarray(mean_p) - mean).max(axis=-1) > 0)
    np.testing.assert_array_equal(np.asarray(aux_p["indices"]), np.asarray(apply(params, obs)[2]["indices"]))
    changed = np.any(np.asarray(aux_r["indices"]) != np.asarray(apply(params, obs)[2]["indices"]), axis=-1)
    assert changed.any()
    # the ref window acts only through the code: rows whose code is unchanged keep their action exactly
    diff = np.abs(np.asarray(mean_r) - mean).max(axis=-1)
    assert np.all(diff[changed] > 0) and np.all(diff[~changed] == 0)


def test_unbatched_and_extra_leading_dims(smoke_ifsq):
    _, _, params, obs, apply = smoke_ifsq
    one = jax.tree_util.tree_map(lambda x: x[0], obs)
    mean1, _, aux1 = jax.eval_shape(apply, params, one)
    assert mean1.shape == (A,) and aux1["recon"].shape == (T, D_REF)
    two = jax.tree_util.tree_map(lambda x: x.reshape((4, 4) + x.shape[1:]), obs)
    mean2 = apply(params, two)[0]
    np.testing.assert_allclose(np.asarray(mean2).reshape(B, A), np.asarray(apply(params, obs)[0]),
                               rtol=1e-5, atol=1e-6)


def test_config_validation_and_init_log_std():
    with pytest.raises(ValueError, match="odd integer"):
        TrackerNetConfig(levels=8)
    with pytest.raises(ValueError, match="policy"):
        TrackerNetConfig(policy="resnet")
    with pytest.raises(ValueError, match="activation"):
        TrackerNetConfig(activation="swish9")
    with pytest.raises(ValueError, match="encoder_hidden"):
        TrackerNetConfig(encoder_hidden=())
    cfg = dataclasses.replace(TrackerNetConfig.smoke(), init_log_std=float(np.log(0.5)), encoder_hidden=[32])
    assert cfg.encoder_hidden == (32,)  # lists are normalized to tuples (hashable, static)
    actor, _ = make_tracker_networks(cfg)
    obs = jax.eval_shape(lambda: _obs(jax.random.PRNGKey(0), batch=2))
    p = jax.jit(actor.init)(jax.random.PRNGKey(0), jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape), obs))
    np.testing.assert_allclose(np.asarray(p["params"]["log_std"]), np.full(A, np.log(0.5)), rtol=1e-6)
    with pytest.raises(ValueError, match="odd integer"):
        bad = IFSQPolicy(encoder_hidden=(8,), latent_dim=4, levels=6, recon_hidden=(8,), action_hidden=(8,))
        jax.eval_shape(bad.init, jax.random.PRNGKey(0), obs)


def test_mlp_layer_norm_and_final_activation():
    x = jax.random.normal(jax.random.PRNGKey(0), (5, 7))
    m = MLP((16, 3), layer_norm=True, activate_final=False)
    p = jax.eval_shape(m.init, jax.random.PRNGKey(1), x)
    assert set(p["params"]) == {"dense_0", "ln_0", "dense_1"}
    m2 = MLP((16, 3), activation=jax.nn.relu, activate_final=True)
    y = jax.jit(lambda k, x: m2.apply(m2.init(k, x), x))(jax.random.PRNGKey(1), x)
    assert y.shape == (5, 3) and float(jnp.min(y)) >= 0.0


def test_bf16_matmuls_keep_float32_params_outputs_and_exact_encoder():
    # dtype="bfloat16" computes the heads in bf16; params, outputs and the encoder that feeds the iFSQ
    # rounding stay float32, so the codes equal the float32 network's.
    cfg32 = TrackerNetConfig.smoke("ifsq")
    cfg16 = dataclasses.replace(cfg32, dtype="bfloat16")
    a32, c32 = make_tracker_networks(cfg32)
    a16, c16 = make_tracker_networks(cfg16)
    obs = _obs(jax.random.PRNGKey(1))
    pa, pc = a32.init(jax.random.PRNGKey(0), obs), c32.init(jax.random.PRNGKey(0), obs)
    assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(a16.init(jax.random.PRNGKey(0), obs)))
    m32, _, aux32 = a32.apply(pa, obs)
    m16, _, aux16 = a16.apply(pa, obs)
    assert m16.dtype == jnp.float32 and c16.apply(pc, obs).dtype == jnp.float32
    np.testing.assert_array_equal(aux16["indices"], aux32["indices"])
    np.testing.assert_allclose(m16, m32, atol=0.02 * float(jnp.abs(m32).max()) + 1e-3)
    assert not np.array_equal(np.asarray(m16), np.asarray(m32))  # the heads really ran in bf16
    with pytest.raises(ValueError, match="dtype"):
        TrackerNetConfig(dtype="float16")
    with pytest.raises(ValueError, match="encoder_precision"):
        TrackerNetConfig(encoder_precision="low")


def test_kl_probe_moves_only_the_named_part(smoke_ifsq):
    # train.kl_probe: a step on the action head changes no code and no encoder weight; zero lr is zero KL;
    # the KL against the untouched policy equals 0.5 sum((dmu / std)^2) computed by hand
    from train import kl_probe

    _, actor, params, obs, apply = smoke_ifsq
    head = kl_probe.moved(params, "action_decoder", 1e-3, 5, jax.random.PRNGKey(0))
    same = jax.tree.leaves(params["params"]["encoder"]), jax.tree.leaves(head["params"]["encoder"])
    assert all(np.array_equal(x, y) for x, y in zip(*same, strict=True))
    assert not np.array_equal(params["params"]["action_decoder"]["dense_0"]["kernel"],
                              head["params"]["action_decoder"]["dense_0"]["kernel"])
    rows = kl_probe.kl_rows(actor, params, obs, ["action_decoder", "encoder"], [0.0, 1e-3], 5)
    by = {(r["part"], r["lr"]): r for r in rows}
    assert by[("action_decoder", 0.0)]["kl_mean"] == 0.0 and by[("encoder", 0.0)]["code_change"] == 0.0
    assert by[("action_decoder", 1e-3)]["code_change"] == 0.0 and by[("action_decoder", 1e-3)]["kl_mean"] > 0
    mu0, log_std, _ = apply(params, obs)
    mu1, _, _ = apply(head, obs)
    want = np.mean(0.5 * np.sum(np.square((np.asarray(mu1) - np.asarray(mu0)) / np.exp(np.asarray(log_std))), -1))
    np.testing.assert_allclose(by[("action_decoder", 1e-3)]["kl_mean"], want, rtol=1e-4)
