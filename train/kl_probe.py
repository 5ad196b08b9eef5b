"""How sensitive is a tracker's policy to Adam-sized parameter steps, per sub-network (issue #13)?

The KL-adaptive lr of PPO settles where one update moves the policy by about the target KL. This probe says
which part of the actor sets that pace: it moves only one sub-network (e.g. the iFSQ encoder, or the action
head) by `steps` Adam-sized steps of size lr in a fixed random sign direction (Adam's update has magnitude
~lr per parameter), and reports the KL between the old and new action Gaussians on reference-initialized
states of the training env, and for the encoder how many samples change a code.

    python -m train.kl_probe --policy checkpoints/tracker/policy.msgpack --motions data_cache/train_real.npz
"""

from __future__ import annotations

import argparse
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from heracles_jax import checkpoint, networks
from heracles_jax import normalizer as norm_lib
from train import tracker
from train.export_policy import template_config


def probe_states(policy_conf: dict, motions: str, envs: int, seed: int = 1) -> tuple[dict, object]:
    """(the actor's normalized observations on `envs` reference-initialized states, the actor module)."""
    conf = {k: v for k, v in policy_conf.items() if k != "motion_clips"}
    cfg = dataclasses.replace(template_config(tracker.config_from_dict(conf), envs), motions=(motions,))
    _, _, init_fn, _, actor, _ = tracker.build(cfg)
    return init_fn(jax.random.PRNGKey(seed)).env_state.obs, actor


def moved(params, part: str, lr: float, steps: int, key: jax.Array):
    """`params` with every leaf under params/<part> moved by steps·lr in a random sign direction."""
    flat, tree = jax.tree_util.tree_flatten_with_path(params)
    out = []
    for i, (path, leaf) in enumerate(flat):
        names = [getattr(p, "key", None) for p in path]
        hit = part in names[:2]
        out.append(leaf + steps * lr * jnp.sign(jax.random.normal(jax.random.fold_in(key, i), leaf.shape))
                   if hit else leaf)
    return jax.tree_util.tree_unflatten(tree, out)


def kl_rows(actor, params, nobs: dict, parts, lrs, steps: int, seed: int = 0) -> list[dict]:
    """One row per (part, lr): mean / median / p99 KL and the share of samples with a changed code."""
    apply = jax.jit(lambda p: actor.apply(p, nobs))
    mu0, log_std, aux0 = apply(params)
    std = jnp.exp(log_std)
    rows = []
    for part in parts:
        for lr in lrs:
            mu, _, aux = apply(moved(params, part, lr, steps, jax.random.PRNGKey(seed)))
            kl = np.asarray(0.5 * jnp.sum(jnp.square((mu - mu0) / std), -1))  # same std before and after
            codes = "indices" in aux0
            flips = float(np.mean(np.any(np.asarray(aux["indices"] != aux0["indices"]), -1))) if codes else 0.0
            rows.append(dict(part=part, lr=lr, steps=steps, kl_mean=float(kl.mean()),
                             kl_median=float(np.median(kl)), kl_p99=float(np.quantile(kl, 0.99)),
                             code_change=flips))
    return rows


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--policy", default="checkpoints/tracker/policy.msgpack")
    p.add_argument("--motions", default="data_cache/train_real.npz", help="library cache for the states")
    p.add_argument("--envs", type=int, default=512)
    p.add_argument("--parts", nargs="+", default=["encoder", "action_decoder"])
    p.add_argument("--lrs", nargs="+", type=float, default=[1e-5, 1e-4, 1e-3])
    p.add_argument("--steps", type=int, default=20, help="Adam-sized steps (5 epochs x 4 minibatches)")
    a = p.parse_args(argv)
    params, nstate, conf = checkpoint.load_policy(a.policy)
    obs, actor = probe_states(conf, a.motions, a.envs)
    keys = networks.actor_obs_keys(conf["net"]["policy"])
    nobs = {k: v for k, v in norm_lib.normalize(nstate, obs).items() if k in keys}
    print(f"policy std {float(np.exp(np.asarray(params['params']['log_std'])).mean()):.3f}, {a.envs} states")
    print("| part | lr | KL mean | KL median | KL p99 | samples with a changed code |\n|---|---|---|---|---|---|")
    for r in kl_rows(actor, params, nobs, a.parts, a.lrs, a.steps):
        print(f"| {r['part']} | {r['lr']:.0e} × {r['steps']} | {r['kl_mean']:.4g} | {r['kl_median']:.4g} | "
              f"{r['kl_p99']:.4g} | {r['code_change']:.3f} |")


if __name__ == "__main__":
    main()
