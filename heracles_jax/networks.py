"""Tracker networks (flax.linen): MLP, the iFSQ encoder-quantizer-decoder policy, MLP actor, critic.

Observation dicts (built by the env; every input dim is read from the arrays, none is hard-coded):
  ref_window   (..., T, D_ref)  future reference frames M_{t:t+T-1} (spec: T = 10, D_ref = 41)
  proprio_hist (..., H, D_p)    proprioception history P_{t-H+1:t} (spec: H = 10, D_p = 93)
  bm           (..., D_bm)      flat BeyondMimic-style observation (MLP baseline actor)
  privileged   (..., D_priv)    critic observation (asymmetric actor-critic)
Actors return (mean, log_std, aux): mean (..., A), a state-independent log_std (A,), aux a dict.
The generator's AdaLN transformer lives in heracles_jax/generator/.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from heracles_jax import vq
from heracles_jax.quant import check_levels, ifsq_quantize

ACTIVATIONS: dict[str, Callable[[jax.Array], jax.Array]] = {
    "elu": nn.elu,
    "relu": nn.relu,
    "silu": nn.silu,
    "gelu": nn.gelu,
    "tanh": nn.tanh,
}

# Output layers of the action mean and the value start small: the initial policy is then close to
# mean 0 (the default pose) with the configured std, and the initial value close to 0.
_SMALL_INIT = nn.initializers.variance_scaling(0.01, "fan_in", "truncated_normal")


class MLP(nn.Module):
    """Dense stack; `features[-1]` is the output width. Optional LayerNorm after each hidden Dense."""

    features: Sequence[int]
    activation: Callable[[jax.Array], jax.Array] = nn.elu
    activate_final: bool = False
    layer_norm: bool = False
    kernel_init: Callable[..., Any] = nn.initializers.lecun_normal()
    final_kernel_init: Callable[..., Any] | None = None
    dtype: Any = jnp.float32  # compute dtype (params stay float32; the output is float32)
    precision: Any = None  # matmul precision (None: the backend default, TF32 on recent GPUs)

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        n = len(self.features)
        for i, width in enumerate(self.features):
            last = i == n - 1
            init = self.kernel_init
            if last and self.final_kernel_init is not None:
                init = self.final_kernel_init
            x = nn.Dense(width, kernel_init=init, dtype=self.dtype, precision=self.precision, name=f"dense_{i}")(x)
            if not last or self.activate_final:
                if self.layer_norm:
                    x = nn.LayerNorm(dtype=self.dtype, name=f"ln_{i}")(x)
                x = self.activation(x)
        return x.astype(jnp.float32)


def _flatten_last2(x: jax.Array) -> jax.Array:
    return x.reshape(x.shape[:-2] + (x.shape[-2] * x.shape[-1],))


class _ReconDecoder(nn.Module):
    """MLP(z_q) -> reconstruction with the shape `out_shape` = (T, D) of the reference window."""

    hidden: Sequence[int]
    activation: Callable[[jax.Array], jax.Array] = nn.elu
    layer_norm: bool = False
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, z_q: jax.Array, out_shape: tuple[int, int]) -> jax.Array:
        t, d = out_shape
        y = MLP(
            tuple(self.hidden) + (t * d,), activation=self.activation, layer_norm=self.layer_norm,
            dtype=self.dtype, name="mlp"
        )(z_q)
        return y.reshape(z_q.shape[:-1] + (t, d))


class IFSQPolicy(nn.Module):
    """Encoder -> iFSQ -> {reconstruction decoder, action decoder} (spec §5, paper Sec. 3.3.2).

    encoder: MLP(flatten(ref_window)) -> z_c (latent_dim); z_q, indices = iFSQ(z_c, levels);
    recon decoder: MLP(z_q) -> M̂ with ref_window's shape; action decoder: MLP([z_q, flatten(proprio_hist)])
    -> action mean (action_dim). Gradients reach the encoder from both heads through the straight-through
    rounding.
    """

    encoder_hidden: Sequence[int]
    latent_dim: int
    levels: int
    recon_hidden: Sequence[int]
    action_hidden: Sequence[int]
    action_dim: int = 29
    init_log_std: float = 0.0
    activation: Callable[[jax.Array], jax.Array] = nn.elu
    layer_norm: bool = False
    dtype: Any = jnp.float32  # matmul dtype; the quantizer, outputs and params stay float32
    # The encoder feeds a rounding, so it never runs in bf16 (`dtype` is for the heads). "default" lets the
    # backend use TF32 (recent GPUs); "highest" is full float32, for when matmul rounding that depends on the
    # batch layout flips codes between the rollout's and the update's forward pass (see kl/first_minibatch).
    encoder_precision: str = "default"

    def setup(self) -> None:
        check_levels(self.levels)
        self.encoder = MLP(
            tuple(self.encoder_hidden) + (self.latent_dim,), activation=self.activation,
            layer_norm=self.layer_norm, dtype=jnp.float32,
            precision=jax.lax.Precision.HIGHEST if self.encoder_precision == "highest" else None,
        )
        self.recon_decoder = _ReconDecoder(self.recon_hidden, activation=self.activation,
                                           layer_norm=self.layer_norm, dtype=self.dtype)
        self.action_decoder = MLP(
            tuple(self.action_hidden) + (self.action_dim,), activation=self.activation,
            layer_norm=self.layer_norm, final_kernel_init=_SMALL_INIT, dtype=self.dtype,
        )
        self.log_std = self.param("log_std", nn.initializers.constant(self.init_log_std), (self.action_dim,))

    def encode(self, ref_window: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        """ref_window (..., T, D) -> (z_c, z_q, indices), each (..., latent_dim)."""
        z_c = self.encoder(_flatten_last2(ref_window))
        z_q, indices = ifsq_quantize(z_c, self.levels)
        return z_c, z_q, indices

    def __call__(self, obs: Mapping[str, jax.Array]) -> tuple[jax.Array, jax.Array, dict[str, jax.Array]]:
        ref = obs["ref_window"]
        z_c, z_q, indices = self.encode(ref)
        recon = self.recon_decoder(z_q, ref.shape[-2:])
        mean = self.action_decoder(jnp.concatenate([z_q, _flatten_last2(obs["proprio_hist"])], axis=-1))
        return mean, self.log_std, dict(recon=recon, z_c=z_c, z_q=z_q, indices=indices)


class MLPActor(nn.Module):
    """MLP baseline actor on the flat `bm` observation: (mean, log_std, {})."""

    hidden: Sequence[int]
    action_dim: int = 29
    init_log_std: float = 0.0
    activation: Callable[[jax.Array], jax.Array] = nn.elu
    layer_norm: bool = False
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, obs: Mapping[str, jax.Array]) -> tuple[jax.Array, jax.Array, dict[str, jax.Array]]:
        mean = MLP(
            tuple(self.hidden) + (self.action_dim,), activation=self.activation, layer_norm=self.layer_norm,
            final_kernel_init=_SMALL_INIT, dtype=self.dtype, name="mlp",
        )(obs["bm"])
        log_std = self.param("log_std", nn.initializers.constant(self.init_log_std), (self.action_dim,))
        return mean, log_std, {}


class Critic(nn.Module):
    """Value MLP on the `privileged` observation -> (...,)."""

    hidden: Sequence[int]
    activation: Callable[[jax.Array], jax.Array] = nn.elu
    layer_norm: bool = False
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, obs: Mapping[str, jax.Array]) -> jax.Array:
        v = MLP(
            tuple(self.hidden) + (1,), activation=self.activation, layer_norm=self.layer_norm,
            final_kernel_init=_SMALL_INIT, dtype=self.dtype, name="mlp",
        )(obs["privileged"])
        return v[..., 0]


def recon_loss(recon: jax.Array, ref_window: jax.Array) -> jax.Array:
    """L_rec = (1/T) Σ_k ||m̂_{t+k} − m_{t+k}||², averaged over all leading (batch) dims (spec §5, T = 10)."""
    per_sample = jnp.mean(jnp.sum(jnp.square(recon - ref_window), axis=-1), axis=-1)
    return jnp.mean(per_sample)


def param_count(params: Any) -> int:
    """Number of scalars in a parameter pytree (arrays or jax.ShapeDtypeStruct leaves)."""
    return int(sum(math.prod(np.shape(x)) for x in jax.tree_util.tree_leaves(params)))


def _as_widths(name: str, value: Sequence[int]) -> tuple[int, ...]:
    widths = tuple(int(w) for w in value)
    if not widths or any(w <= 0 for w in widths):
        raise ValueError(
            f"TrackerNetConfig.{name} must be a non-empty sequence of positive ints; got {value!r}"
        )
    return widths


COMPUTE_DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}

_MLP_PAPER = (4096, 2048, 1024, 512, 256)  # Tab. 3: MLP actor and MLP critic

# network kind -> the observation keys its actor reads (envs with bm_obs=True produce "bm")
POLICY_OBS_KEYS: dict[str, tuple[str, ...]] = {
    "ifsq": ("proprio_hist", "ref_window"),
    "mlp": ("bm",),
    "transformer": ("bm", "proprio_hist", "ref_window"),
    "vqvae": ("bm",),
    "ifsq_bm": ("bm", "ref_window"),  # ref_window only for its height column ("+H")
}


def actor_obs_keys(policy: str) -> tuple[str, ...]:
    """The observation keys the actor of network kind `policy` (TrackerNetConfig.policy) reads."""
    return POLICY_OBS_KEYS[policy]


@dataclasses.dataclass(frozen=True)
class TrackerNetConfig:
    """Tracker network sizes. policy "ifsq" -> IFSQPolicy, "mlp" -> MLPActor, "transformer" ->
    baselines.TransformerPolicy (tf_*), "vqvae" -> baselines.BMEncDecPolicy with a learned codebook (vq_*;
    encoder/decoder widths shared with iFSQ), "ifsq_bm" -> BMEncDecPolicy with iFSQ on BM + height features;
    the critic is always Critic.

    Presets: smoke (CPU tests), gpu (one H100), paper. Tab. 3 gives only the MLP baseline sizes; the iFSQ
    encoder/decoder widths, latent_dim and levels are this project's choice (see `paper`).
    init_log_std = 0 (std 1 in the scaled action space, BeyondMimic's initial noise std).
    """

    policy: str = "ifsq"
    encoder_hidden: tuple[int, ...] = (512, 256)
    latent_dim: int = 32
    levels: int = 9
    recon_hidden: tuple[int, ...] = (256, 512)
    action_hidden: tuple[int, ...] = (512, 256, 128)
    mlp_actor_hidden: tuple[int, ...] = (512, 256, 128)
    critic_hidden: tuple[int, ...] = (512, 256, 128)
    tf_dim: int = 128  # transformer token width
    tf_heads: int = 4
    tf_layers: int = 2
    tf_ff: int = 256  # feed-forward width of each block
    tf_tokenizer_hidden: tuple[int, ...] = (256,)  # per-modality tokenizer MLP hidden widths (-> tf_dim)
    tf_head_hidden: tuple[int, ...] = (512, 256, 128)  # action head on the aggregation token
    vq_codes: int = 1024  # VQ-VAE codebook size K
    vq_dim: int = 64  # VQ-VAE code / latent width
    vq_groups: int = 1  # G > 1: G codebooks of vq_codes codes, one per vq_dim/G channels (product codes;
    # heracles_jax/vq.py). 1 = the paper's single codebook, every preset
    vq_beta: float = 0.25  # commitment loss weight β (van den Oord et al.)
    # "l2": encoder outputs and codes on a sphere (heracles_jax/vq.py `sphere`; every preset); "none" = the
    # plain codebook, the default only so that a config written before the field existed loads as it trained
    vq_norm: str = "none"
    init_log_std: float = 0.0
    action_dim: int = 29
    activation: str = "elu"
    layer_norm: bool = False
    dtype: str = "float32"  # matmul dtype: "float32" (TF32 on the GPU) or "bfloat16"; params stay float32
    encoder_precision: str = "default"  # iFSQ encoder (always float32): "default" (TF32 on GPUs) or "highest"

    def __post_init__(self) -> None:
        if self.encoder_precision not in ("highest", "default"):
            raise ValueError(f"TrackerNetConfig.encoder_precision must be 'highest' or 'default'; "
                             f"got {self.encoder_precision!r}")
        if self.dtype not in COMPUTE_DTYPES:
            raise ValueError(f"TrackerNetConfig.dtype must be one of {sorted(COMPUTE_DTYPES)}; got {self.dtype!r}")
        if self.policy not in POLICY_OBS_KEYS:
            raise ValueError(f"TrackerNetConfig.policy must be one of {sorted(POLICY_OBS_KEYS)}; got {self.policy!r}")
        if self.activation not in ACTIVATIONS:
            raise ValueError(
                f"TrackerNetConfig.activation must be one of {sorted(ACTIVATIONS)}; got {self.activation!r}"
            )
        check_levels(self.levels)
        for name in ("encoder_hidden", "recon_hidden", "action_hidden", "mlp_actor_hidden", "critic_hidden",
                     "tf_tokenizer_hidden", "tf_head_hidden"):
            object.__setattr__(self, name, _as_widths(name, getattr(self, name)))
        self._check_baselines()
        if self.latent_dim <= 0 or self.action_dim <= 0:
            raise ValueError(
                f"TrackerNetConfig latent_dim and action_dim must be positive; got {self.latent_dim}, "
                f"{self.action_dim}"
            )

    def _check_baselines(self) -> None:
        if min(self.tf_dim, self.tf_heads, self.tf_layers, self.tf_ff, self.vq_dim) <= 0 or self.vq_codes < 2:
            raise ValueError(f"TrackerNetConfig tf_dim/tf_heads/tf_layers/tf_ff/vq_dim must be positive and "
                             f"vq_codes >= 2; got {self.tf_dim}, {self.tf_heads}, {self.tf_layers}, {self.tf_ff}, "
                             f"{self.vq_dim}, {self.vq_codes}")
        if self.tf_dim % self.tf_heads:
            raise ValueError(f"TrackerNetConfig.tf_dim ({self.tf_dim}) must be a multiple of tf_heads "
                             f"({self.tf_heads})")
        vq.check_groups(self.vq_groups, self.vq_dim, "TrackerNetConfig.vq_groups")
        if not self.vq_beta >= 0:
            raise ValueError(f"TrackerNetConfig.vq_beta must be >= 0; got {self.vq_beta}")
        vq.check_norm(self.vq_norm, "TrackerNetConfig.vq_norm")

    @classmethod
    def smoke(cls, policy: str = "ifsq") -> TrackerNetConfig:
        """Tiny networks for CPU tests (compile and run in seconds)."""
        return cls(policy=policy, encoder_hidden=(64,), latent_dim=8, levels=5, recon_hidden=(64,),
                   action_hidden=(64, 64), mlp_actor_hidden=(64, 64), critic_hidden=(64, 64), tf_dim=32,
                   tf_heads=2, tf_layers=1, tf_ff=64, tf_tokenizer_hidden=(32,), tf_head_hidden=(64,),
                   vq_codes=16, vq_dim=8, vq_norm="l2")

    @classmethod
    def gpu(cls, policy: str = "ifsq") -> TrackerNetConfig:
        """Moderate networks for one H100 (the field defaults but vq_norm): MLP actor [512, 256, 128];
        transformer 2 blocks of 4 heads on 128-dim tokens; VQ-VAE 1024 l2-normalized codes of width 64."""
        return cls(policy=policy, vq_norm="l2")

    @classmethod
    def paper(cls, policy: str = "ifsq") -> TrackerNetConfig:
        """Paper sizes. MLP actor/critic from Tab. 3; the critic of the iFSQ tracker is not given and uses
        the same Tab. 3 critic. iFSQ sizes (not in the paper): encoder [1024, 512] -> d = 32 channels with
        L = 9 (K = 4): step 2/(L-1) = 0.25 in the bounded space keeps the token precise enough for tracking
        while each channel's 9 bins stay populated (per-channel perplexity is still measurable); 9**9 < 2**31
        lets nine channels pack into one int32 code word. Decoders mirror the encoder / widen toward the
        action: recon [512, 1024], action [1024, 512, 256].
        Transformer (Tab. 3): [512, 512] tokenizer MLPs into 512-dim tokens, 3 blocks of 4 heads (feed-forward
        2048, not given), action head [2048, 1024, 256]; its Tab. 3 critic [3072, 1536, 768, 512] is not
        used: every policy shares the same critic. VQ-VAE (Tab. 3): |C| = 10,240 codes of dim 512, the
        iFSQ encoder-decoder widths.
        """
        return cls(policy=policy, encoder_hidden=(1024, 512), latent_dim=32, levels=9,
                   recon_hidden=(512, 1024), action_hidden=(1024, 512, 256), mlp_actor_hidden=_MLP_PAPER,
                   critic_hidden=_MLP_PAPER, tf_dim=512, tf_heads=4, tf_layers=3, tf_ff=2048,
                   tf_tokenizer_hidden=(512,), tf_head_hidden=(2048, 1024, 256), vq_codes=10240, vq_dim=512,
                   vq_norm="l2")


def make_tracker_networks(cfg: TrackerNetConfig) -> tuple[nn.Module, nn.Module]:
    """Builds (actor, critic) modules from the config."""
    act, dtype = ACTIVATIONS[cfg.activation], COMPUTE_DTYPES[cfg.dtype]
    if cfg.policy == "ifsq":
        actor: nn.Module = IFSQPolicy(
            encoder_hidden=cfg.encoder_hidden, latent_dim=cfg.latent_dim, levels=cfg.levels,
            recon_hidden=cfg.recon_hidden, action_hidden=cfg.action_hidden, action_dim=cfg.action_dim,
            init_log_std=cfg.init_log_std, activation=act, layer_norm=cfg.layer_norm, dtype=dtype,
            encoder_precision=cfg.encoder_precision,
        )
    elif cfg.policy == "mlp":
        actor = MLPActor(
            hidden=cfg.mlp_actor_hidden, action_dim=cfg.action_dim, init_log_std=cfg.init_log_std,
            activation=act, layer_norm=cfg.layer_norm, dtype=dtype,
        )
    else:
        actor = _make_baseline_actor(cfg, act, dtype)
    critic = Critic(hidden=cfg.critic_hidden, activation=act, layer_norm=cfg.layer_norm, dtype=dtype)
    return actor, critic


def _make_baseline_actor(cfg: TrackerNetConfig, act: Callable, dtype: Any) -> nn.Module:
    from heracles_jax import baselines  # baselines builds on this module's MLP

    common = dict(action_dim=cfg.action_dim, init_log_std=cfg.init_log_std, activation=act,
                  layer_norm=cfg.layer_norm, dtype=dtype)
    if cfg.policy == "transformer":
        return baselines.TransformerPolicy(
            dim=cfg.tf_dim, heads=cfg.tf_heads, layers=cfg.tf_layers, ff_dim=cfg.tf_ff,
            tokenizer_hidden=cfg.tf_tokenizer_hidden, head_hidden=cfg.tf_head_hidden, **common)
    vqvae = cfg.policy == "vqvae"
    return baselines.BMEncDecPolicy(
        encoder_hidden=cfg.encoder_hidden, latent_dim=cfg.vq_dim if vqvae else cfg.latent_dim,
        recon_hidden=cfg.recon_hidden, action_hidden=cfg.action_hidden, quantizer="vq" if vqvae else "ifsq",
        num_codes=cfg.vq_codes, vq_norm=cfg.vq_norm, vq_groups=cfg.vq_groups, levels=cfg.levels,
        height=not vqvae,
        encoder_precision=cfg.encoder_precision, **common)
