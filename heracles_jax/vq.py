"""Vector quantization for the VQ-VAE tracker baseline (paper Tab. 3/4 "VQ-VAE"; van den Oord et al. 2017).

A learned codebook C (K, d); each encoder output z_e (..., d) is replaced by its nearest code e = C[k*],
k* = argmin_k ||z_e − C_k||². The forward value of the quantized latent is exactly e; the gradient passes
straight through to z_e (z_q = sg(e) + z_e − sg(z_e)).

Codebook update: by gradient, not EMA. PPO here is pure gradient descent over the actor's params
(train/ppo_phases.py), and an EMA codebook would be mutable state outside them (a second collection the
rollout, the update, the learner state and the deploy file would all have to carry). The VQ-VAE loss
    L_vq = ||sg(z_e) − e||² + β·||z_e − sg(e)||²      (codebook loss + commitment loss)
moves the selected codes toward the encoder outputs and keeps the encoder close to its codes. Both terms
are means over channels and batch (scale independent of d). No dead-code restarts (a restart needs
mutable state too): code usage is logged instead (`code_usage`: fraction used, perplexity), and the
codebook starts as N(0, 1) rows, on the scale of the encoder's outputs, so that most codes are near some
encoder output at the start.

Normalized codes (`sphere`, TrackerNetConfig.vq_norm = "l2", the presets' choice): encoder outputs and codes
are both projected onto the sphere of radius sqrt(d) before the nearest-code search and the losses, the
l2-normalized codebook of Yu et al. 2021 ("Vector-quantized image modeling with improved VQGAN"). The nearest
code is then the one of highest cosine similarity, both loss terms are 2·(1 − cos) ∈ [0, 4], and per channel
the quantized latent stays on the unit scale. Without it the encoder's outputs can grow away from the
codebook faster than a gradient-trained codebook follows: the gpu-preset VQ-VAE of 2026-12-21 ended with
encoder outputs of rms 47 against codes of rms 1.4 and an auxiliary loss of ~4,000 (README, issue #14).

Grouped codes (`vq_quantize_groups`, TrackerNetConfig.vq_groups = G > 1; product quantization): the latent's
d channels split into G groups of d/G, each quantized against its own codebook of K codes, so a frame carries
G·log2 K bits instead of log2 K. The paper's VQ-VAE is one codebook (G = 1, every preset); G > 1 is this
project's knob for the capacity question (train/quantizer_capacity.py). With "l2" each group lies on its own
sphere of radius sqrt(d/G), so the whole latent still has norm sqrt(d).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

sg = jax.lax.stop_gradient
NORMS = ("none", "l2")  # TrackerNetConfig.vq_norm: the plain codebook, or codes and encoder outputs on a sphere


def squared_distances(z: jax.Array, codebook: jax.Array, precision=jax.lax.Precision.HIGHEST) -> jax.Array:
    """||z − C_k||² for z (..., d) and codebook (K, d) -> (..., K), in full float32 by default: the argmin
    over it is discrete, and batch-layout dependent matmul rounding (TF32) would flip codes between the
    rollout's and the update's forward pass (as for the iFSQ encoder)."""
    z = z.astype(jnp.float32)
    cb = codebook.astype(jnp.float32)
    cross = jnp.einsum("...d,kd->...k", z, cb, precision=precision)
    return jnp.sum(z * z, axis=-1, keepdims=True) - 2.0 * cross + jnp.sum(cb * cb, axis=-1)


def nearest_code(z: jax.Array, codebook: jax.Array) -> jax.Array:
    """Index of the nearest code (ties: the lowest index) for each vector of z (..., d) -> (...) int32."""
    return jnp.argmin(squared_distances(z, codebook), axis=-1).astype(jnp.int32)


def check_norm(norm: str, what: str) -> None:
    """A clear ValueError naming `what` unless `norm` is one of NORMS."""
    if norm not in NORMS:
        raise ValueError(f"{what} must be {' or '.join(map(repr, NORMS))}; got {norm!r}")


def check_groups(groups: int, dim: int, what: str) -> None:
    """A clear ValueError naming `what` unless `groups` >= 1 divides the latent width `dim`."""
    if groups < 1 or dim % groups:
        raise ValueError(f"{what} ({groups}) must be >= 1 and divide the latent width ({dim})")


def sphere(x: jax.Array, eps: float = 1e-6) -> jax.Array:
    """x (..., d) projected onto the sphere of radius sqrt(d): sqrt(d) · x / max(||x||, eps)."""
    x = x.astype(jnp.float32)
    norm = jnp.sqrt(jnp.sum(x * x, axis=-1, keepdims=True))
    return x * (jnp.sqrt(jnp.float32(x.shape[-1])) / jnp.maximum(norm, eps))


def vq_quantize(z_e: jax.Array, codebook: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(z_q, indices, e): e = codebook[indices] (gradient to the codebook), z_q = sg(e) + z_e − sg(z_e):
    forward value exactly e, d z_q / d z_e = identity (straight-through), no gradient to the codebook
    through z_q (it learns from the codebook loss only)."""
    indices = nearest_code(sg(z_e), sg(codebook))
    e = jnp.take(codebook, indices, axis=0).astype(z_e.dtype)
    z_q = sg(e) + (z_e - sg(z_e))
    return z_q, indices, e


def vq_quantize_groups(z_e: jax.Array, codebook: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """`vq_quantize` per group: z_e (..., G, d_g) against codebook (G, K, d_g), group g with codebook[g] ->
    (z_q (..., G, d_g), indices (..., G), e (..., G, d_g))."""
    if z_e.shape[-2] != codebook.shape[0] or z_e.shape[-1] != codebook.shape[-1]:
        raise ValueError(f"grouped VQ: z_e (..., G, d_g) = {z_e.shape} does not match codebook (G, K, d_g) = "
                         f"{codebook.shape}")
    return jax.vmap(vq_quantize, in_axes=(-2, 0), out_axes=(-2, -1, -2))(z_e, codebook)


def flat_code_indices(indices: jax.Array, num_codes: int, groups: int) -> jax.Array:
    """Grouped indices (..., G) -> one index space of G·K codes (group g's code k is g·K + k), for
    `code_usage` with G·K codes; groups = 1: the indices (...) unchanged."""
    if groups == 1:
        return indices
    if indices.shape[-1] != groups:
        raise ValueError(f"grouped VQ indices must end in the group axis ({groups}); got shape {indices.shape}")
    return indices + num_codes * jnp.arange(groups, dtype=indices.dtype)


def vq_losses(z_e: jax.Array, e: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Per vector (...): (codebook loss mean_d (sg(z_e) − e)², commitment loss mean_d (z_e − sg(e))²)."""
    return jnp.mean(jnp.square(sg(z_e) - e), axis=-1), jnp.mean(jnp.square(z_e - sg(e)), axis=-1)


def vq_loss(codebook_loss: jax.Array, commit_loss: jax.Array, beta: float) -> jax.Array:
    """L_vq = mean(codebook loss) + β · mean(commitment loss), over the batch (scalar)."""
    return jnp.mean(codebook_loss) + beta * jnp.mean(commit_loss)


def code_counts(indices: jax.Array, num_codes: int) -> jax.Array:
    """How often each of the K codes is selected in a batch of indices (any shape) -> (K,) int32."""
    return jnp.bincount(indices.reshape(-1), length=num_codes).astype(jnp.int32)


def code_usage(indices: jax.Array, num_codes: int) -> dict[str, jax.Array]:
    """Usage statistics of a batch of code indices: counts (K,), fraction_used (), perplexity () =
    exp(entropy of the empirical code distribution) in [1, min(K, N)], unique_codes () int32."""
    counts = code_counts(indices, num_codes)
    n = max(int(indices.size), 1)
    p = counts.astype(jnp.float32) / n
    entropy = -jnp.sum(jnp.where(counts > 0, p * jnp.log(jnp.where(counts > 0, p, 1.0)), 0.0))
    used = jnp.sum((counts > 0).astype(jnp.int32))
    return dict(counts=counts, fraction_used=used.astype(jnp.float32) / num_codes,
                perplexity=jnp.exp(entropy), unique_codes=used)
