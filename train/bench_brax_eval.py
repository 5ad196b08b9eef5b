"""One evaluator over both final policies of `train.bench_brax`: `python -m train.bench_brax_eval OUT`.

    python -m train.bench_brax --trainers brax ours --out runs/bench_brax ...     # writes both final policies
    python -m train.bench_brax_eval runs/bench_brax --eval-envs 128               # then this, on any machine

train.bench_brax's curves are two estimators: brax's evaluator (start bins drawn uniformly) and our training
episodes (start bins from the adaptive sampler, which leans towards the bins the policy fails in). This runs
brax's own evaluator (`brax.training.acting.Evaluator`: one episode of each of --eval-envs envs, the adapter
of envs/brax_env.py wrapped as brax PPO wraps its eval env, start bins uniform) over brax PPO's final
parameters (OUT/brax_params.pkl) and our PPO's final policy (OUT/ours/policy.msgpack, its observation
rebuilt from brax's flat one), with the same key, so the same starts and noise for both, once with the
action means and once with sampled actions (brax's default report). Writes OUT/shared_eval.json and
OUT/shared_eval.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import pickle
import sys
import time
from collections.abc import Callable
from typing import Any

import jax
import numpy as np

from envs.brax_env import BraxTrackingEnv, wrap_for_training
from envs.tracking import TrackingEnv
from heracles_jax import cli, networks
from heracles_jax.motion import load_motions
from train import tracker
from train.bench_brax import BRAX_PARAMS, network_factory
from train.tracker_config import load_policy_file

MODES = {"mean": True, "sampled": False}  # name -> deterministic


def load_ours(path: pathlib.Path) -> tuple[tracker.TrackerConfig, Any, Callable]:
    """(config, (params, normalizer), policy_fn(params, normalizer, obs, key=None)) of a train.tracker policy."""
    try:
        cfg, params, normalizer, fn = load_policy_file(path)
    except ValueError as e:
        raise cli.BadInputError(str(e)) from e
    return cfg, (params, normalizer), fn


def ours_make_policy(benv: BraxTrackingEnv, policy_fn: Callable) -> Callable:
    """brax's make_policy(params, deterministic) for our policy: obs['state'] back to our actor's keys."""

    def make_policy(params: Any, deterministic: bool = False) -> Callable:
        actor_params, normalizer = params

        def policy(obs: dict[str, jax.Array], key: jax.Array) -> tuple[jax.Array, dict]:
            o = benv.actor_obs(obs["state"])
            return policy_fn(actor_params, normalizer, o, None if deterministic else key), {}

        return policy

    return make_policy


def brax_make_policy(benv: BraxTrackingEnv, cfg: tracker.TrackerConfig) -> Callable:
    """brax PPO's make_policy for the networks train.bench_brax trained (network_factory, brax's normalizer)."""
    from brax.training.acme import running_statistics
    from brax.training.agents.ppo import networks as ppo_networks

    nets = network_factory(cfg.net, cfg.ppo)(benv.observation_size, benv.action_size,
                                             running_statistics.normalize)
    return ppo_networks.make_inference_fn(nets)


def check_brax_inputs(path: pathlib.Path, params: Any, benv: BraxTrackingEnv) -> None:
    """brax's parameters must read the observation our run's actor reads (both trained with one --policy)."""
    want = benv.observation_size["state"]
    got = tuple(np.shape(params[0].mean["state"])) if hasattr(params[0], "mean") else None
    if got != want:
        raise cli.BadInputError(f"{path}: brax's actor reads a state of shape {got}, our run's actor keys "
                                f"{benv.actor_keys} make {want} (train both with one --policy)")


def evaluate(benv: BraxTrackingEnv, episode_length: int, make_policy: Callable, params: Any, deterministic: bool,
             num_envs: int, key: jax.Array) -> dict:
    """brax's evaluator, one episode per env: mean and std of the return, mean length and score per step."""
    from brax.training import acting

    ev = acting.Evaluator(wrap_for_training(benv, episode_length=episode_length),
                          lambda p: make_policy(p, deterministic=deterministic), num_eval_envs=num_envs,
                          episode_length=episode_length, action_repeat=1, key=key)
    t0 = time.perf_counter()
    m = ev.run_evaluation(params, training_metrics={})
    return dict(episode_return=float(m["eval/episode_reward"]), return_std=float(m["eval/episode_reward_std"]),
                episode_length=float(m["eval/avg_episode_length"]),
                episode_score=float(m["eval/episode_score_per_step"]), eval_s=time.perf_counter() - t0)


def table(rows: list[dict]) -> str:
    lines = ["| trainer | actions | episode return (± std over envs) | episode length | score per step |",
             "|---|---|---|---|---|"]
    lines += [f"| {r['trainer']} PPO | {r['actions']} | {r['episode_return']:.1f} ± {r['return_std']:.1f} | "
              f"{r['episode_length']:.1f} | {r['episode_score']:.3f} |" for r in rows]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("out", help="train.bench_brax's --out, holding brax_params.pkl and ours/policy.msgpack")
    p.add_argument("--eval-envs", type=int, default=128)
    p.add_argument("--impl", choices=["jax", "warp"], default="jax")
    p.add_argument("--motions", nargs="*", default=None, help="library cache (default: our run's config)")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    out = pathlib.Path(a.out)
    brax_path, ours_path = out / BRAX_PARAMS, out / "ours" / "policy.msgpack"
    for f in (brax_path, ours_path):
        if not f.is_file():
            raise cli.BadInputError(f"{f}: missing (run train.bench_brax --trainers brax ours --out {out})")
    cfg, ours_params, ours_fn = load_ours(ours_path)
    with brax_path.open("rb") as f:
        try:
            brax_params = pickle.load(f)
        except (pickle.UnpicklingError, EOFError, AttributeError) as e:
            raise cli.BadInputError(f"{brax_path}: not brax parameters of train.bench_brax ({e})") from e
    env_cfg = dataclasses.replace(cfg.env, impl=a.impl)
    lib, _ = load_motions(a.motions if a.motions is not None else (list(cfg.motions) or None))
    env = TrackingEnv(env_cfg, num_envs=a.eval_envs)
    benv = BraxTrackingEnv(env, env.make_params(lib), actor_keys=networks.actor_obs_keys(cfg.net.policy))
    check_brax_inputs(brax_path, brax_params, benv)
    policies = {"brax": (brax_make_policy(benv, cfg), brax_params),
                "ours": (ours_make_policy(benv, ours_fn), ours_params)}
    key, rows = jax.random.PRNGKey(a.seed), []
    for trainer, (make_policy, params) in policies.items():
        for mode, deterministic in MODES.items():
            r = evaluate(benv, env_cfg.max_episode_steps, make_policy, params, deterministic, a.eval_envs, key)
            rows.append(dict(trainer=trainer, actions=mode, **r))
            print(f"{trainer} PPO, {mode} actions: return {r['episode_return']:.2f} ± {r['return_std']:.2f}, "
                  f"length {r['episode_length']:.1f}, score {r['episode_score']:.3f} ({r['eval_s']:.0f} s)", flush=True)
    meta = dict(policy=cfg.policy, eval_envs=a.eval_envs, impl=a.impl, seed=a.seed,
                episode_length=env_cfg.max_episode_steps, device=jax.devices()[0].device_kind,
                brax_params=str(brax_path), ours_policy=str(ours_path))
    (out / "shared_eval.json").write_text(json.dumps(dict(meta, rows=rows), indent=2))
    (out / "shared_eval.md").write_text(table(rows))
    print(table(rows), end="")


if __name__ == "__main__":
    sys.exit(cli.run(main))
