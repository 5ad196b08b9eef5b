"""The tracker's policy presets (`python -m train.tracker --policy NAME`): what each name selects, and the
policy-specific pieces of training (auxiliary loss, code-usage logging). Used by train/tracker.py."""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from heracles_jax import networks, quant, vq


class PolicyPreset(NamedTuple):
    """What a --policy name selects: the network kind (TrackerNetConfig.policy) and the observation switches."""

    net: str
    bm_obs: bool  # BeyondMimic-style 'bm' observation
    height_obs: bool  # "+H": reference root heights in ref_window


# The paper's comparison (Tab. 4): BM = BeyondMimic-style observations, +H = with height features.
POLICIES: dict[str, PolicyPreset] = {
    "ifsq": PolicyPreset("ifsq", False, False),  # iFSQ, proposed observations (the shipped tracker)
    "mlp": PolicyPreset("mlp", True, False),  # MLP, BM
    "transformer": PolicyPreset("transformer", True, False),  # Transformer, BM (+ window/history tokens)
    "vqvae": PolicyPreset("vqvae", True, False),  # VQ-VAE enc-dec, BM
    "ifsq_bm": PolicyPreset("ifsq_bm", True, True),  # iFSQ enc-dec, BM+H
    "ifsq_h": PolicyPreset("ifsq", False, True),  # iFSQ, proposed observations +H
}


def make_aux_loss(cfg: Any):
    """The actor's auxiliary loss (added to the PPO actor loss with ppo.aux_loss_coef), or None:
    iFSQ: L_rec of the reference window; iFSQ BM: L_rec of the BM reference (+H) features;
    VQ-VAE: that L_rec + codebook loss + β·commitment loss (heracles_jax/vq.py)."""
    kind = cfg.net.policy
    if kind == "ifsq":
        return lambda aux, obs: networks.recon_loss(aux["recon"], obs["ref_window"])
    if kind == "ifsq_bm":
        return lambda aux, obs: networks.recon_loss(aux["recon"], aux["recon_target"])
    if kind == "vqvae":
        beta = cfg.net.vq_beta
        return lambda aux, obs: (networks.recon_loss(aux["recon"], aux["recon_target"])
                                 + vq.vq_loss(aux["vq_codebook"], aux["vq_commit"], beta))
    return None


def code_stats(cfg: Any, indices: jax.Array) -> dict[str, jax.Array]:
    if cfg.net.policy == "vqvae":
        g, k = cfg.net.vq_groups, cfg.net.vq_codes  # grouped: usage over all G·K codes
        u = vq.code_usage(vq.flat_code_indices(indices, k, g), g * k)
        return {"vq/fraction_used": u["fraction_used"], "vq/perplexity": u["perplexity"],
                "vq/unique_codes": u["unique_codes"]}
    u = quant.code_usage(indices, cfg.net.levels)
    return {"ifsq/fraction_used": jnp.mean(u["fraction_used"]), "ifsq/perplexity": jnp.mean(u["perplexity"]),
            "ifsq/code_perplexity": u["code_perplexity"], "ifsq/unique_codes": u["unique_codes"]}


def code_usage_fn(actor, cfg: Any):
    """Jitted code statistics of the current observations (for logging): iFSQ levels (ifsq, ifsq_h,
    ifsq_bm) or VQ-VAE codebook usage (vqvae); None for the policies without a quantizer."""
    if cfg.net.policy not in ("ifsq", "ifsq_bm", "vqvae"):
        return None
    norm_cfg = cfg.ppo.normalizer_config

    @jax.jit
    def usage(actor_params, normalizer, obs):
        from heracles_jax import normalizer as norm_lib

        _, _, aux = actor.apply(actor_params, norm_lib.normalize(normalizer, obs, norm_cfg))
        return code_stats(cfg, aux["indices"])

    return usage
