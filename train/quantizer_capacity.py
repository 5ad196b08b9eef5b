"""How much of the reference a BM encoder–quantizer–decoder can carry, with no RL (issue #14, the VQ-VAE row).

The VQ-VAE and iFSQ BM trackers feed their action decoder [z_q, proprioception] only: whatever the quantized
latent z_q loses of the reference, the policy never sees. This fits the reconstruction path of
`baselines.BMEncDecPolicy` (encoder -> quantizer -> reconstruction decoder, the tracker's own widths and loss:
L_rec, plus the VQ codebook and β-commitment terms for a learned codebook) by plain supervised learning on
corpus frames, and reports the held-out reconstruction error per quantizer:

    python -m train.quantizer_capacity --motions data_cache/train_real.npz --out runs/quantizer_capacity

Input: the BM reference part at perfect tracking, [q_ref 29, q̇_ref 29, anchor position 0, anchor Rot6D of
the identity], z-scored per feature over the training frames like the trackers' running normalizer (the six
constant anchor features are then 0 and carry nothing: the 58 joint features are the content). Every 10th clip
is held out. `unexplained` = held-out squared error / the held-out frames' total variance in those units (0 is
perfect, 1 is the mean); `bits` = the quantizer's capacity per frame (log2 K for one code of K, d·log2 L for
iFSQ, G·log2 K for G groups of K codes). `codes used` / `perplexity`: for a codebook, the fraction of its K
codes (of all G·K when grouped) that the held-out frames select and the perplexity of that choice (grouped:
over the G·K codes pooled); for iFSQ, the mean fraction of each channel's L levels in use and the perplexity
of the whole frame's code. Writes results.json and results.md to --out.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import pathlib
import time
import types

import jax
import jax.numpy as jnp
import numpy as np
import optax

from heracles_jax import baselines, networks
from heracles_jax.motion import load_motions
from train import tracker_policies

# name -> (policy, TrackerNetConfig field overrides on the gpu preset)
DEFAULT_VARIANTS = {
    "VQ-VAE K=1,024 (gpu preset)": ("vqvae", {}),
    "VQ-VAE K=10,240 (the paper's codebook size)": ("vqvae", {"vq_codes": 10240}),
    "VQ-VAE 8 groups x K=1,024 (--vq-groups 8)": ("vqvae", {"vq_groups": 8}),
    "iFSQ BM d=32, L=9 (gpu preset)": ("ifsq_bm", {}),
}


def reference_features(lib) -> tuple[np.ndarray, np.ndarray]:
    """(frames (N, 67) BM reference parts at perfect tracking, clip index per frame (N,))."""
    jp, jv = np.asarray(lib.joint_pos, np.float32), np.asarray(lib.joint_vel, np.float32)
    anchor = np.zeros((jp.shape[0], 9), np.float32)
    anchor[:, 3] = anchor[:, 7] = 1.0  # Rot6D of the identity: the first two columns of I
    r = np.concatenate([jp, jv, anchor], axis=-1)
    assert r.shape[-1] == baselines.BM_REF_DIM
    return r, np.asarray(lib.frame_clip)


def capacity_module(net: networks.TrackerNetConfig) -> baselines.BMEncDecPolicy:
    """The tracker's own actor for `net` (vqvae or ifsq_bm) without the "+H" heights (one target for every
    quantizer); its action decoder's output is unused, and jit drops it."""
    actor, _ = networks.make_tracker_networks(net)
    if not isinstance(actor, baselines.BMEncDecPolicy):
        raise ValueError(f"quantizer capacity: policy {net.policy!r} has no BM encoder–quantizer–decoder "
                         f"(vqvae or ifsq_bm)")
    return actor.clone(height=False)


def capacity_bits(net: networks.TrackerNetConfig) -> float:
    if net.policy == "vqvae":
        return net.vq_groups * math.log2(net.vq_codes)
    return net.latent_dim * math.log2(net.levels)


def as_obs(r: jax.Array) -> dict[str, jax.Array]:
    """A BM observation whose reference part is r (the proprioceptive part is unused by this path)."""
    return {"bm": jnp.concatenate([r, jnp.zeros(r.shape[:-1] + (baselines.BM_DIM - baselines.BM_REF_DIM,))], -1)}


def fit(net: networks.TrackerNetConfig, train_x: np.ndarray, test_x: np.ndarray, steps: int, batch: int,
        lr: float, key: jax.Array, log_every: int) -> dict:
    """Fits the reconstruction path for `steps` Adam steps; held-out error and code usage at the end."""
    module = capacity_module(net)
    cfg = types.SimpleNamespace(net=net)  # what tracker_policies reads of a TrackerConfig
    aux_loss = tracker_policies.make_aux_loss(cfg)
    k_init, k_data = jax.random.split(key)
    params = module.init(k_init, as_obs(jnp.asarray(train_x[:2])))
    opt = optax.adam(lr)

    def loss_fn(p, x):
        _, _, aux = module.apply(p, as_obs(x))
        return aux_loss(aux, None), aux

    @jax.jit
    def step(p, o, k, frames):
        x = frames[jax.random.randint(k, (batch,), 0, frames.shape[0])]
        (loss, _), g = jax.value_and_grad(loss_fn, has_aux=True)(p, x)
        upd, o = opt.update(g, o, p)
        return optax.apply_updates(p, upd), o, loss

    @jax.jit
    def evaluate(p, x):
        _, _, aux = module.apply(p, as_obs(x))
        err = jnp.sum(jnp.square(aux["recon"] - aux["recon_target"]), axis=(-1, -2))
        return jnp.mean(err), tracker_policies.code_stats(cfg, aux["indices"])

    train_j, test_j = jnp.asarray(train_x), jnp.asarray(test_x)  # arguments, not constants folded into the jit
    state, t0 = (params, opt.init(params)), time.time()
    for i in range(1, steps + 1):
        state = step(*state, jax.random.fold_in(k_data, i), train_j)[:2]
        if i % log_every == 0 and i < steps:
            err, _ = evaluate(state[0], test_j)
            print(f"  [{i}/{steps}] held-out L_rec {float(err):.3f}  {time.time() - t0:.0f} s", flush=True)
    err, stats = evaluate(state[0], test_j)
    print(f"  [{steps}/{steps}] held-out L_rec {float(err):.3f}  {time.time() - t0:.0f} s", flush=True)
    total_var = float(np.sum(np.var(test_x, axis=0)))
    return dict(held_out_l_rec=float(err), unexplained=float(err) / total_var, bits=capacity_bits(net),
                **{k: float(v) for k, v in stats.items() if np.ndim(v) == 0}, seconds=time.time() - t0)


def normalized_split(r: np.ndarray, clip: np.ndarray, every: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """(train, held-out) frames, z-scored with the training frames' statistics (std floor 1e-2 as constant
    features normalize to 0); clips with index % every == 0 are held out."""
    held = clip % every == 0
    mean, std = r[~held].mean(0), np.maximum(r[~held].std(0), 1e-2)
    z = ((r - mean) / std).astype(np.float32)
    return z[~held], z[held]


def markdown(rows: dict[str, dict]) -> str:
    lines = ["| quantizer | bits per frame | held-out L_rec | unexplained | codes used | perplexity |",
             "|---|---|---|---|---|---|"]
    for name, m in rows.items():
        used = m.get("vq/fraction_used", m.get("ifsq/fraction_used", float("nan")))
        ppl = m.get("vq/perplexity", m.get("ifsq/code_perplexity", float("nan")))
        lines.append(f"| {name} | {m['bits']:.1f} | {m['held_out_l_rec']:.2f} | {m['unexplained']:.3f} | "
                     f"{used:.2f} | {ppl:.0f} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--motions", required=True, help="a motion cache (.npz) or motion files/folders")
    ap.add_argument("--out", required=True)
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--batch", type=int, default=2048)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--only", nargs="*", default=None, help="a subset of the variant names")
    a = ap.parse_args(argv)
    unknown = sorted(set(a.only or ()) - set(DEFAULT_VARIANTS))
    if unknown:
        ap.error(f"--only: no variant named {', '.join(map(repr, unknown))}; the variants are "
                 f"{', '.join(map(repr, DEFAULT_VARIANTS))}")
    lib, _ = load_motions(a.motions)
    train_x, test_x = normalized_split(*reference_features(lib))
    print(f"{train_x.shape[0]} training / {test_x.shape[0]} held-out frames")
    rows = {}
    for name, (policy, fields) in DEFAULT_VARIANTS.items():
        if a.only is not None and name not in a.only:
            continue
        net = dataclasses.replace(networks.TrackerNetConfig.gpu(policy), **fields)
        print(name)
        rows[name] = fit(net, train_x, test_x, a.steps, a.batch, a.lr, jax.random.PRNGKey(a.seed),
                         max(a.steps // 6, 1))
    out = pathlib.Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(dict(args=vars(a), rows=rows), indent=1))
    (out / "results.md").write_text(markdown(rows))
    print(markdown(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
