"""AdaLN-modulated transformer velocity field (DiT style, Peebles & Xie 2023), flax.linen.

Tokens: the K keyframes (linear embedding of each D-dim normalized residual) + a learned positional
embedding. Conditioning: MLP(c) + MLP(sinusoidal(t * time_scale)) summed into one vector y; every block
regresses shift / scale / gate for its attention and MLP branches from SiLU(y) (adaLN-Zero: these layers
start at zero, so every block starts as the identity), and a final adaLN + linear layer (also zero-init)
maps back to D. The initial velocity field is therefore exactly zero.
"""

from __future__ import annotations

import math

import flax.linen as nn
import jax
import jax.numpy as jnp

from heracles_jax.generator.config import DataConfig, GeneratorConfig, ModelConfig, SamplerConfig, TrainConfig

_zeros = nn.initializers.zeros


def timestep_embedding(t: jax.Array, dim: int, max_period: float = 10000.0) -> jax.Array:
    """Sinusoidal features (B, dim) of scalar times t (B,): [cos(t f_i), sin(t f_i)]."""
    half = dim // 2
    freqs = jnp.exp(-math.log(max_period) * jnp.arange(half, dtype=jnp.float32) / half)
    a = t.astype(jnp.float32)[:, None] * freqs[None]
    return jnp.concatenate([jnp.cos(a), jnp.sin(a)], axis=-1)


def _modulate(x: jax.Array, shift: jax.Array, scale: jax.Array) -> jax.Array:
    return x * (1 + scale[:, None]) + shift[:, None]


def _norm(name: str) -> nn.LayerNorm:
    return nn.LayerNorm(epsilon=1e-6, use_bias=False, use_scale=False, name=name)


class AdaLNBlock(nn.Module):
    width: int
    heads: int
    mlp_ratio: float

    @nn.compact
    def __call__(self, h: jax.Array, y: jax.Array) -> jax.Array:
        mod = nn.Dense(6 * self.width, kernel_init=_zeros, bias_init=_zeros, name="adaln")(nn.silu(y))
        sh_a, sc_a, g_a, sh_m, sc_m, g_m = jnp.split(mod, 6, axis=-1)
        a = _modulate(_norm("ln_attn")(h), sh_a, sc_a)
        a = nn.MultiHeadDotProductAttention(num_heads=self.heads, qkv_features=self.width,
                                            out_features=self.width, name="attn")(a, a)
        h = h + g_a[:, None] * a
        f = _modulate(_norm("ln_mlp")(h), sh_m, sc_m)
        f = nn.Dense(int(round(self.mlp_ratio * self.width)), name="mlp_in")(f)
        f = nn.Dense(self.width, name="mlp_out")(nn.gelu(f, approximate=True))
        return h + g_m[:, None] * f


class VelocityTransformer(nn.Module):
    """v_hat(x_t (B, K, D), t (B,), c (B, C)) -> (B, K, D)."""

    model: ModelConfig
    state_dim: int
    num_tokens: int

    @nn.compact
    def __call__(self, x: jax.Array, t: jax.Array, c: jax.Array) -> jax.Array:
        cfg, w = self.model, self.model.width
        h = nn.Dense(w, name="token_embed")(x)
        pos = self.param("pos_embed", nn.initializers.normal(0.02), (self.num_tokens, w))
        h = h + pos[None]
        te = timestep_embedding(t * cfg.time_scale, cfg.time_freq_dim)
        te = nn.Dense(w, name="time_mlp_out")(nn.silu(nn.Dense(w, name="time_mlp_in")(te)))
        ce = nn.Dense(w, name="cond_mlp_out")(nn.silu(nn.Dense(w, name="cond_mlp_in")(c)))
        y = te + ce
        for i in range(cfg.depth):
            h = AdaLNBlock(w, cfg.heads, cfg.mlp_ratio, name=f"block_{i}")(h, y)
        sh, sc = jnp.split(nn.Dense(2 * w, kernel_init=_zeros, bias_init=_zeros, name="final_adaln")(
            nn.silu(y)), 2, axis=-1)
        h = _modulate(_norm("ln_final")(h), sh, sc)
        return nn.Dense(self.state_dim, kernel_init=_zeros, bias_init=_zeros, name="out")(h)


def make_model(cfg: GeneratorConfig) -> VelocityTransformer:
    return VelocityTransformer(model=cfg.model, state_dim=cfg.state_dim, num_tokens=cfg.num_keyframes)


def _init(key: jax.Array, cfg: GeneratorConfig) -> dict:
    k, d = cfg.num_keyframes, cfg.state_dim
    return make_model(cfg).init(key, jnp.zeros((1, k, d)), jnp.zeros((1,)), jnp.zeros((1, cfg.cond_dim)))


_init_jit = jax.jit(_init, static_argnames=("cfg",))


def init_params(cfg: GeneratorConfig, key: jax.Array) -> dict:
    """Flax variables {'params': ...} (jitted init on a batch-1 dummy input)."""
    return _init_jit(key, cfg=cfg.replace(name="init", data=DataConfig(), train=TrainConfig(),
                                          sampler=SamplerConfig()))


def param_count(cfg: GeneratorConfig) -> int:
    """Number of parameters (shape-only evaluation, no allocation)."""
    shapes = jax.eval_shape(lambda: _init(jax.random.PRNGKey(0), cfg))
    return int(sum(math.prod(x.shape) for x in jax.tree_util.tree_leaves(shapes)))
