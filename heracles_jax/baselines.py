"""Baseline tracker policies of the paper's comparison (Tab. 3/4), flax.linen: Transformer, and the
encoder–decoder policy on BeyondMimic-style (BM) observations with a VQ-VAE or an iFSQ quantizer.
Every actor returns (mean, log_std, aux) like the policies in heracles_jax/networks.py.

The BM observation `bm` (160,) is one frame (observations.beyondmimic): its reference part
[q_ref 29, q̇_ref 29, anchor position in the root frame 3, anchor orientation Rot6D 6] (BM_REF_DIM = 67)
and its proprioceptive part [v_b 3, ω_b 3, q − q0 29, q̇ 29, a_{t−1} 29] (93).

TransformerPolicy (Tab. 3 "Transformer", TokenHSI-style, no quantizing tokenizer). Tokens, each of width
`dim`, in this order:
  [agg] 1 learned aggregation token (its output feeds the action head),
  [bm]  1 global token: MLP_bm(bm), the current BM frame,
  [ref] T tokens: MLP_ref(m_{t+k}), one per frame of the reference window `ref_window` (T, 41),
  [pro] H tokens: MLP_pro(p_{t−H+1+k}), one per frame of the proprio history `proprio_hist` (H, 93),
plus a learned position embedding per token slot (it tells modality and time apart). The env has no
BM-style window, so the window/history tokens are the env's per-frame terms; the BM frame adds the BM-only
features (q̇_ref, anchor position, v_b). Pre-LayerNorm encoder blocks (self-attention over all 2 + T + H
tokens, GELU feed-forward), a final LayerNorm on the aggregation token, then an MLP action head. The paper's
per-modality tokenizers are [512, 512] MLPs into 512-dim tokens with 3 tokens in all (2 modalities + the
aggregation token); here each modality tokenizer is applied per frame, so attention runs over the window
and the history (issue #14).

BMEncDecPolicy (Tab. 4 "VQ-VAE" and "iFSQ BM"): IFSQPolicy's structure on the BM frame. Encoder:
MLP(r) -> z_c with r = the BM reference part (+ with `height`, the "+H" features: the T reference root
heights of the window, the last column of a height_obs=True `ref_window`), quantizer (learned codebook, see
heracles_jax/vq.py, or iFSQ), reconstruction decoder MLP(z_q) -> r̂ (the target is r, as a (1, D) window so
networks.recon_loss applies unchanged), action decoder MLP([z_q, BM proprio part]) -> action mean.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from heracles_jax import vq
from heracles_jax.networks import _SMALL_INIT, MLP, _ReconDecoder
from heracles_jax.observations import REF_DIM
from heracles_jax.quant import check_levels, ifsq_quantize

BM_DIM = 160
BM_REF_DIM = 67  # q_ref 29 + q̇_ref 29 + anchor pos 3 + anchor ori Rot6D 6 (observations.beyondmimic)

_EMBED_INIT = nn.initializers.normal(0.02)


def bm_reference(obs: Mapping[str, jax.Array], height: bool = False) -> jax.Array:
    """The encoder input / reconstruction target of BMEncDecPolicy: (..., 1, D), D = 67 (+ T heights)."""
    bm = obs["bm"]
    if bm.shape[-1] != BM_DIM:
        raise ValueError(f"obs['bm'] must have {BM_DIM} features (observations.beyondmimic); got {bm.shape}")
    r = bm[..., :BM_REF_DIM]
    if height:
        win = obs["ref_window"]
        if win.shape[-1] != REF_DIM + 1:
            raise ValueError(f"the '+H' BM policy needs ref_window with the root height column "
                             f"(EnvConfig.height_obs=True): {REF_DIM + 1} features, got {win.shape}")
        r = jnp.concatenate([r, win[..., :, -1]], axis=-1)
    return r[..., None, :]


def bm_proprio(obs: Mapping[str, jax.Array]) -> jax.Array:
    """The proprioceptive part of the BM frame (..., 93)."""
    return obs["bm"][..., BM_REF_DIM:]


class BMEncDecPolicy(nn.Module):
    """Encoder -> {learned codebook | iFSQ} -> {reconstruction decoder, action decoder} on the BM frame."""

    encoder_hidden: Sequence[int]
    latent_dim: int
    recon_hidden: Sequence[int]
    action_hidden: Sequence[int]
    quantizer: str = "vq"  # "vq" (learned codebook) | "ifsq"
    num_codes: int = 1024  # vq: codebook size K
    vq_norm: str = "none"  # vq: "l2" = encoder outputs and codes on the sphere of radius sqrt(d) (vq.sphere)
    vq_groups: int = 1  # vq: G codebooks of K codes, one per d/G channels (vq.vq_quantize_groups)
    levels: int = 9  # ifsq: levels per channel
    height: bool = False  # "+H": the window's reference root heights join the encoder input
    action_dim: int = 29
    init_log_std: float = 0.0
    activation: Callable[[jax.Array], jax.Array] = nn.elu
    layer_norm: bool = False
    dtype: Any = jnp.float32
    encoder_precision: str = "default"  # the encoder feeds a discrete choice: float32 always (see IFSQPolicy)

    def setup(self) -> None:
        if self.quantizer not in ("vq", "ifsq"):
            raise ValueError(f"BMEncDecPolicy.quantizer must be 'vq' or 'ifsq'; got {self.quantizer!r}")
        if self.quantizer == "ifsq":
            check_levels(self.levels)
        vq.check_norm(self.vq_norm, "BMEncDecPolicy.vq_norm")
        self.encoder = MLP(
            tuple(self.encoder_hidden) + (self.latent_dim,), activation=self.activation,
            layer_norm=self.layer_norm, dtype=jnp.float32,
            precision=jax.lax.Precision.HIGHEST if self.encoder_precision == "highest" else None,
        )
        if self.quantizer == "vq":
            vq.check_groups(self.vq_groups, self.latent_dim, "BMEncDecPolicy.vq_groups")
            g = self.vq_groups  # one (K, d) codebook, or (G, K, d/G)
            shape = (self.num_codes, self.latent_dim) if g == 1 else (g, self.num_codes, self.latent_dim // g)
            self.codebook = self.param("codebook", nn.initializers.normal(1.0), shape)
        self.recon_decoder = _ReconDecoder(self.recon_hidden, activation=self.activation,
                                           layer_norm=self.layer_norm, dtype=self.dtype)
        self.action_decoder = MLP(
            tuple(self.action_hidden) + (self.action_dim,), activation=self.activation,
            layer_norm=self.layer_norm, final_kernel_init=_SMALL_INIT, dtype=self.dtype,
        )
        self.log_std = self.param("log_std", nn.initializers.constant(self.init_log_std), (self.action_dim,))

    def quantize(self, z_c: jax.Array) -> tuple[jax.Array, jax.Array, dict[str, jax.Array]]:
        """z_c (..., d) -> (z_q, indices, extra aux): vq indices (...), ifsq indices (..., d)."""
        if self.quantizer == "ifsq":
            z_q, indices = ifsq_quantize(z_c, self.levels)
            return z_q, indices, {}
        g = self.vq_groups
        z_e = z_c if g == 1 else z_c.reshape(z_c.shape[:-1] + (g, self.latent_dim // g))
        z_e, codebook = (vq.sphere(z_e), vq.sphere(self.codebook)) if self.vq_norm == "l2" else (z_e, self.codebook)
        z_q, indices, e = vq.vq_quantize(z_e, codebook) if g == 1 else vq.vq_quantize_groups(z_e, codebook)
        codebook_loss, commit_loss = vq.vq_losses(z_e, e)  # per vector: (...), or (..., G) per group
        if g > 1:
            z_q, z_e = z_q.reshape(z_c.shape), z_e.reshape(z_c.shape)
        return z_q, indices, dict(vq_codebook=codebook_loss, vq_commit=commit_loss, z_e=z_e)

    def __call__(self, obs: Mapping[str, jax.Array]) -> tuple[jax.Array, jax.Array, dict[str, jax.Array]]:
        ref = bm_reference(obs, self.height)
        z_c = self.encoder(ref[..., 0, :])
        z_q, indices, extra = self.quantize(z_c)
        recon = self.recon_decoder(z_q, ref.shape[-2:])
        mean = self.action_decoder(jnp.concatenate([z_q, bm_proprio(obs)], axis=-1))
        return mean, self.log_std, dict(recon=recon, recon_target=ref, z_c=z_c, z_q=z_q, indices=indices, **extra)


class _Block(nn.Module):
    """Pre-LayerNorm transformer encoder block: x + MHA(LN(x)), then x + FF(LN(x))."""

    dim: int
    heads: int
    ff_dim: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        h = nn.LayerNorm(dtype=self.dtype, name="ln_attn")(x)
        h = nn.MultiHeadDotProductAttention(
            num_heads=self.heads, qkv_features=self.dim, out_features=self.dim, dtype=self.dtype,
            deterministic=True, name="attn",
        )(h, h)
        x = x + h.astype(x.dtype)
        h = nn.LayerNorm(dtype=self.dtype, name="ln_ff")(x)
        h = MLP((self.ff_dim, self.dim), activation=nn.gelu, dtype=self.dtype, name="ff")(h)
        return x + h


class TransformerPolicy(nn.Module):
    """Self-attention over [agg, bm, reference window frames, proprio history frames] (module docstring)."""

    dim: int
    heads: int
    layers: int
    ff_dim: int
    tokenizer_hidden: Sequence[int]
    head_hidden: Sequence[int]
    action_dim: int = 29
    init_log_std: float = 0.0
    activation: Callable[[jax.Array], jax.Array] = nn.elu
    layer_norm: bool = False
    dtype: Any = jnp.float32

    def _tokenizer(self, name: str) -> MLP:
        return MLP(tuple(self.tokenizer_hidden) + (self.dim,), activation=self.activation,
                   layer_norm=self.layer_norm, dtype=self.dtype, name=name)

    @nn.compact
    def __call__(self, obs: Mapping[str, jax.Array]) -> tuple[jax.Array, jax.Array, dict[str, jax.Array]]:
        ref, pro = obs["ref_window"], obs["proprio_hist"]
        batch = ref.shape[:-2]
        tok_bm = self._tokenizer("tok_bm")(obs["bm"])[..., None, :]
        tok_ref = self._tokenizer("tok_ref")(ref)  # (..., T, dim): one token per reference frame
        tok_pro = self._tokenizer("tok_pro")(pro)  # (..., H, dim): one token per proprio frame
        agg = self.param("agg_token", _EMBED_INIT, (1, self.dim))
        x = jnp.concatenate([jnp.broadcast_to(agg, batch + (1, self.dim)), tok_bm, tok_ref, tok_pro], axis=-2)
        x = x + self.param("pos_embed", _EMBED_INIT, (x.shape[-2], self.dim))
        for i in range(self.layers):
            x = _Block(self.dim, self.heads, self.ff_dim, dtype=self.dtype, name=f"block_{i}")(x)
        h = nn.LayerNorm(dtype=self.dtype, name="ln_out")(x[..., 0, :])
        mean = MLP(tuple(self.head_hidden) + (self.action_dim,), activation=self.activation,
                   layer_norm=self.layer_norm, final_kernel_init=_SMALL_INIT, dtype=self.dtype, name="head")(h)
        log_std = self.param("log_std", nn.initializers.constant(self.init_log_std), (self.action_dim,))
        return mean, log_std, {}
