"""brax PPO as the peer baseline of our PPO, on our tracking env: `python -m train.bench_brax`.

    python -m train.bench_brax --envs 16 --steps 2000 --impl jax --out runs/bench_brax        # CPU smoke
    python -m train.bench_brax --envs 16384 --steps 100000000 --impl warp \
        --motions data_cache/train_real.npz --out runs/bench_brax --trainers brax ours        # the GPU line
    python -m train.bench_brax --out runs/bench_brax --replot                                 # curve.png again

Trains our env through the brax adapter (envs/brax_env.py) with `brax.training.agents.ppo.train`, and with
`--trainers ... ours` our PPO (`train.tracker`) at the same env-step budget. Each trainer may run in a call
of its own into the same --out (a GPU call's limit may not hold both compiles): curve.csv keeps the rows of
the trainers not run now, and is written after every brax evaluation, so a run cut short leaves its curve.
Writes to --out: bench_brax.jsonl (one line per trainer: env steps/s with the first iteration's compile
excluded, compile_s, train_s), curve.csv (trainer, env_steps, episode_return, episode_length,
episode_score = mean tracking score s_t, wall_s = training time: the first update's compile in, setup
and evaluations out), curve.png, and ours/ (our run).

Matched to ours (the TrackerConfig preset: smoke on the CPU, gpu otherwise): envs, env config, 24-step
rollouts, epochs, 4 minibatches, γ, λ, clip (policy and value), entropy, grad-norm clip, advantage
normalization, the KL-adaptive lr rule (target, ×1.5, bounds), observation normalization with our std floor
and clip (through the network factory), value loss weight (brax halves its squared error), a Gaussian policy
with a learned log std and its initial value, an MLP actor of our MLP baseline's widths on the flattened
actor observation (ours: iFSQ, 1.36 M parameters at gpu), our critic widths on the privileged observation.
Not matchable in brax: one Adam for actor and critic (lr = our actor lr; ours: actor 2e-3, critic 1e-3), no
adaptive bin sampler (uniform start bins), a done env restarts at its first state (envs/brax_env.py), no
iFSQ reconstruction loss. The curves: brax's is its evaluator's (its default report: one episode of
--eval-envs envs, stochastic policy, before training and after each epoch, timed apart from training); ours
is the mean return of the training episodes that ended in the logged iteration.

Compile: brax's first epoch (one training step per epoch here) holds the compile; env steps/s comes from the
later epochs. Ours likewise from its logged rows after the first iteration.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import pathlib
import pickle
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from envs.brax_env import BraxTrackingEnv, wrap_for_training
from envs.tracking import TrackingEnv
from heracles_jax import cli, networks, runlog
from heracles_jax.motion import load_motions
from train import tracker
from train.ppo_math import PPOConfig
from train.tracker_policies import POLICIES

CURVE_KEYS = ("trainer", "env_steps", "episode_return", "episode_length", "episode_score", "wall_s")
BRAX_PARAMS = "brax_params.pkl"
MAX_EPOCHS = 10  # brax "epochs" (progress_fn calls): the first holds the compile


def install_device_put_replicated_shim() -> None:
    """brax 0.14.2's ppo.train calls `jax.device_put_replicated`, which jax removed (brax issue #671; the fix
    is not released). Equivalent: the value stacked once per device and laid out one slice per device, on a
    mesh axis named as brax's pmap axis: the sharding its training epoch returns, so that the second epoch
    does not compile again (with another axis name it did: +75 s on this CPU)."""
    if hasattr(jax, "device_put_replicated"):
        return
    from brax.training.agents.ppo import train as brax_ppo

    axis = brax_ppo._PMAP_AXIS_NAME

    def device_put_replicated(x: Any, devices: Sequence[jax.Device]) -> Any:
        mesh = jax.sharding.Mesh(np.asarray(devices), (axis,))
        sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec(axis))

        def put(v: Any) -> jax.Array:
            v = jnp.asarray(v)
            v = v.astype(v.dtype)  # not weak-typed (python scalars): else the first evaluation compiles twice
            return jax.device_put(jnp.broadcast_to(v[None], (len(devices), *v.shape)), sharding)

        return jax.tree.map(put, x)

    jax.device_put_replicated = device_put_replicated  # brax #671


def brax_ppo_kwargs(p: PPOConfig, num_envs: int, episode_length: int) -> dict[str, Any]:
    """brax ppo.train arguments equal to our PPOConfig (module docstring): one rollout of num_envs × rollout_len
    per update, split into num_minibatches minibatches of num_envs / num_minibatches trajectories."""
    if num_envs % p.num_minibatches:
        raise ValueError(f"--envs {num_envs} must be a multiple of the {p.num_minibatches} minibatches")
    return dict(
        num_envs=num_envs, episode_length=episode_length, unroll_length=p.rollout_len,
        batch_size=num_envs // p.num_minibatches, num_minibatches=p.num_minibatches,
        num_updates_per_batch=p.num_epochs, discounting=p.gamma, gae_lambda=p.gae_lambda,
        clipping_epsilon=p.clip_eps, clipping_epsilon_value=p.clip_eps if p.clip_value_loss else None,
        entropy_cost=p.entropy_coef, learning_rate=p.actor_lr,
        learning_rate_schedule="ADAPTIVE_KL" if p.kl_target else None, desired_kl=p.kl_target or 0.01,
        learning_rate_schedule_min_lr=p.lr_min, learning_rate_schedule_max_lr=p.lr_max,
        max_grad_norm=p.max_grad_norm, normalize_advantage=p.normalize_advantages,
        vf_loss_coefficient=2.0 * p.value_loss_coef,  # brax: 0.5 · coef · mean(err²); ours: coef · mean(err²)
        normalize_observations=p.normalize_obs, reward_scaling=1.0,
    )


def _our_normalization(normalize: Callable, std_min: float, clip: float) -> Callable:
    """brax's running-statistics normalization with our conventions: std floored at std_min, output clipped
    to ±clip (brax's own: floor 1e-6, no clip; tests/test_normalizer_brax.py)."""

    def pre(obs: Any, stats: Any) -> Any:
        stats = stats.replace(std=jax.tree.map(lambda s: jnp.maximum(s, std_min), stats.std))
        return jax.tree.map(lambda y: jnp.clip(y, -clip, clip), normalize(obs, stats))

    return pre


def network_factory(net: networks.TrackerNetConfig, p: PPOConfig) -> Callable:
    """brax PPO networks of our sizes: MLP actor (net.mlp_actor_hidden) on 'state', critic (net.critic_hidden)
    on 'privileged_state', our activation, Gaussian with a learned log std from net.init_log_std, the small
    init of our action heads on the mean layer."""
    from brax.training.agents.ppo import networks as ppo_networks

    def make(obs_size: Any, action_size: int, preprocess_observations_fn: Callable = lambda x, _: x) -> Any:
        pre = _our_normalization(preprocess_observations_fn, p.obs_std_min, p.obs_clip) if p.normalize_obs \
            else preprocess_observations_fn
        return ppo_networks.make_ppo_networks(
            obs_size, action_size, preprocess_observations_fn=pre, policy_hidden_layer_sizes=net.mlp_actor_hidden,
            value_hidden_layer_sizes=net.critic_hidden, activation=networks.ACTIVATIONS[net.activation],
            policy_obs_key="state", value_obs_key="privileged_state", distribution_type="normal",
            noise_std_type="log", init_noise_std=math.exp(net.init_log_std),
            policy_network_kernel_init_fn=jax.nn.initializers.lecun_normal,
            value_network_kernel_init_fn=jax.nn.initializers.lecun_normal,
            mean_kernel_init_fn=jax.nn.initializers.variance_scaling,
            mean_kernel_init_kwargs=dict(scale=0.01, mode="fan_in", distribution="truncated_normal"),
        )

    return make


def budget(total_steps: int, steps_per_update: int) -> tuple[int, int]:
    """(updates, epochs): at least total_steps env steps in whole updates (at least 2) that split evenly into
    2..MAX_EPOCHS brax epochs, as few extra updates as that takes (both trainers run updates · steps_per_update
    env steps)."""
    updates = max(2, -(-total_steps // steps_per_update))
    while True:
        divisors = [d for d in range(2, MAX_EPOCHS + 1) if updates % d == 0]
        if divisors:
            return updates, max(divisors)
        updates += 1


def steady_rate(steps: Sequence[float], wall: Sequence[float]) -> tuple[float, float | None]:
    """(env steps/s, compile s) from cumulative (env steps, wall s) points whose first holds the compile."""
    if len(steps) < 2:
        return steps[-1] / wall[-1], None
    rate = (steps[-1] - steps[0]) / (wall[-1] - wall[0])
    return rate, wall[0] - steps[0] / rate


def run_brax(cfg: tracker.TrackerConfig, updates: int, epochs: int, num_eval_envs: int, out: pathlib.Path,
             on_rows: Callable[[list[dict]], None] = lambda rows: None) -> tuple[dict, list[dict]]:
    """Train with brax PPO: (summary, curve rows); its final parameters go to out/BRAX_PARAMS. The curve is
    brax's default report, its evaluator: one episode (up to the episode cap) of num_eval_envs envs with the
    stochastic policy before training and after each epoch; brax times it apart from training. on_rows(rows so
    far) after each evaluation."""
    from brax.training.agents.ppo import train as brax_ppo

    install_device_put_replicated_shim()
    lib, _ = load_motions(list(cfg.motions) if cfg.motions else None)
    env = TrackingEnv(cfg.env, num_envs=cfg.ppo.num_envs)
    benv = BraxTrackingEnv(env, env.make_params(lib), actor_keys=networks.actor_obs_keys(cfg.net.policy))
    per_update = cfg.ppo.num_envs * cfg.ppo.rollout_len
    rows: list[dict] = []
    epoch_points: list[tuple[int, float]] = []
    t0 = time.perf_counter()

    total = updates * per_update

    def progress(step: int, m: dict) -> None:  # before training and after each epoch: brax's evaluator
        if "training/walltime" in m:  # training time only (evaluations excluded)
            epoch_points.append((int(step), float(m["training/walltime"])))
        elapsed = time.perf_counter() - t0  # a line per evaluation, so a run cut short shows how far it got
        print("brax PPO " + runlog.progress_line(int(step), total, int(step) / max(elapsed, 1e-9), elapsed,
                                                 f"return {float(m['eval/episode_reward']):.2f}"), flush=True)
        rows.append(dict(trainer="brax", env_steps=int(step), episode_return=float(m["eval/episode_reward"]),
                         episode_length=float(m["eval/avg_episode_length"]),
                         episode_score=float(m["eval/episode_score_per_step"]),
                         wall_s=float(m.get("training/walltime", 0.0))))
        on_rows(rows)

    print(f"brax PPO: {updates} updates of {per_update:,} env steps, {epochs} evaluations; compiling", flush=True)
    _, params, _ = brax_ppo.train(
        environment=benv, num_timesteps=total, wrap_env_fn=wrap_for_training, seed=cfg.seed,
        num_evals=epochs + 1, num_eval_envs=num_eval_envs, progress_fn=progress,
        network_factory=network_factory(cfg.net, cfg.ppo),
        **brax_ppo_kwargs(cfg.ppo, cfg.ppo.num_envs, cfg.env.max_episode_steps),
    )
    with (out / BRAX_PARAMS).open("wb") as f:  # (normalizer, policy, value) as numpy, for one evaluator over both
        pickle.dump(jax.tree.map(np.asarray, jax.device_get(params)), f)
    rate, compile_s = steady_rate([s for s, _ in epoch_points], [w for _, w in epoch_points])
    summary = dict(what="brax_ppo", env_steps=total, env_steps_per_s=rate, compile_s=compile_s,
                   train_s=epoch_points[-1][1], total_s=time.perf_counter() - t0,
                   policy_hidden=list(cfg.net.mlp_actor_hidden), value_hidden=list(cfg.net.critic_hidden),
                   final_episode_return=rows[-1]["episode_return"] if rows else None)
    return summary, rows


def run_ours(cfg: tracker.TrackerConfig, updates: int, out: pathlib.Path) -> tuple[dict, list[dict]]:
    """Train with our PPO (train.tracker, checkpoint only at the end) into out: (summary, curve rows)."""
    log_every = max(1, min(cfg.log_every, updates // 20))
    cfg = dataclasses.replace(cfg, iterations=updates, checkpoint_every=updates, log_every=log_every)
    t0 = time.perf_counter()
    tracker.train(cfg, out, overwrite=True, quiet=True)
    m = runlog.CsvLog(out / "metrics.csv", resume=True, tensorboard=False).read()
    rate, compile_s = steady_rate(m["env_steps"], m["wall_s"])
    cols = zip(m["env_steps"], m["episode/return"], m["episode/length"], m["episode/score"], m["wall_s"])
    rows = [dict(trainer="ours", env_steps=int(s), episode_return=float(r), episode_length=float(n),
                 episode_score=float(c), wall_s=float(w)) for s, r, n, c, w in cols]
    summary = dict(what="ours_ppo", env_steps=int(m["env_steps"][-1]), env_steps_per_s=rate, compile_s=compile_s,
                   train_s=float(m["wall_s"][-1]), total_s=time.perf_counter() - t0, policy=cfg.policy,
                   final_episode_return=rows[-1]["episode_return"])
    return summary, rows


def write_curves(out: pathlib.Path, rows: list[dict]) -> None:
    """curve.csv and curve.png (episode return against env steps and against wall time, one line per trainer)."""
    with (out / "curve.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=CURVE_KEYS)
        w.writeheader()
        w.writerows(rows)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.5))
    for trainer in sorted({r["trainer"] for r in rows}):
        rs = [r for r in rows if r["trainer"] == trainer]
        for ax, x in zip(axes, ("env_steps", "wall_s")):
            ax.plot([r[x] for r in rs], [r["episode_return"] for r in rs], label=f"{trainer} PPO")
            ax.set_xlabel("env steps" if x == "env_steps" else "training wall s (first compile included)")
            ax.set_ylabel("episode return")
            ax.grid(alpha=0.3)
    axes[0].legend()
    fig.tight_layout()
    fig.savefig(out / "curve.png", dpi=90)
    plt.close(fig)


def bench_config(a: argparse.Namespace, device: str) -> tracker.TrackerConfig:
    preset = a.preset or ("smoke" if device == "cpu" else "gpu")
    cfg = tracker.TrackerConfig.preset_config(preset, a.policy)
    sampler = dataclasses.replace(cfg.sampler, eta=0.0) if a.ours_sampler == "uniform" else cfg.sampler
    return dataclasses.replace(
        cfg, seed=a.seed, motions=tuple(cli.portable_path(m) for m in a.motions), sampler=sampler,
        ppo=dataclasses.replace(cfg.ppo, num_envs=a.envs), env=dataclasses.replace(cfg.env, impl=a.impl))


def read_curve(out: pathlib.Path) -> list[dict]:
    """The rows of out/curve.csv (none if it is absent), numbers parsed."""
    path = out / "curve.csv"
    if not path.exists():
        return []
    with path.open(newline="") as f:
        rows = list(csv.DictReader(f))
    try:
        return [dict(r, env_steps=int(r["env_steps"]), **{k: float(r[k]) for k in CURVE_KEYS[2:]}) for r in rows]
    except (KeyError, ValueError) as e:
        raise cli.BadInputError(f"{path}: not a curve of train.bench_brax ({e})") from e


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--envs", type=int, default=16)
    p.add_argument("--steps", type=int, default=2000, help="env-step budget of each trainer")
    p.add_argument("--impl", choices=["jax", "warp"], default="jax")
    p.add_argument("--motions", nargs="*", default=(), help="library cache (default: the synthetic corpus)")
    p.add_argument("--preset", choices=["smoke", "gpu", "paper"], default=None, help="default smoke on CPU, else gpu")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--eval-envs", type=int, default=128, help="envs of brax's evaluator (its curve)")
    p.add_argument("--ours-sampler", choices=["adaptive", "uniform"], default="adaptive",
                   help="our PPO's start bins: the adaptive sampler (default) or uniform ones as brax's (η = 0)")
    p.add_argument("--policy", choices=list(POLICIES), default="ifsq",
                   help="our PPO's actor (train.tracker --policy); brax's MLP reads the same observation keys "
                        "(mlp: both an MLP of the same widths on BM observations)")
    p.add_argument("--trainers", nargs="+", choices=["brax", "ours"], default=["brax"],
                   help="which to train, in this order (default brax); the others' rows in --out stay")
    p.add_argument("--replot", action="store_true", help="only write curve.png again from --out's curve.csv")
    p.add_argument("--out", default="runs/bench_brax")
    a = p.parse_args(argv)
    out = pathlib.Path(a.out)
    if a.replot:
        rows = read_curve(out)
        if not rows:
            raise cli.BadInputError(f"{out / 'curve.csv'}: no curve to plot")
        write_curves(out, rows)
        return
    device = jax.devices()[0].device_kind
    cfg = bench_config(a, device)
    out.mkdir(parents=True, exist_ok=True)
    updates, epochs = budget(a.steps, a.envs * cfg.ppo.rollout_len)
    common = dict(impl=a.impl, envs=a.envs, preset=cfg.preset, device=device, rollout_len=cfg.ppo.rollout_len,
                  ours_sampler=a.ours_sampler, policy=a.policy,
                  epochs=cfg.ppo.num_epochs, minibatches=cfg.ppo.num_minibatches, updates=updates)
    kept = [r for r in read_curve(out) if r["trainer"] not in a.trainers]
    runs = {"brax": lambda: run_brax(cfg, updates, epochs, min(a.envs, a.eval_envs), out,
                                     on_rows=lambda rows: write_curves(out, kept + rows)),
            "ours": lambda: run_ours(cfg, updates, out / "ours")}
    with (out / "bench_brax.jsonl").open("a") as log:
        for name in a.trainers:
            summary, curve = runs[name]()
            kept += curve
            line = json.dumps({**summary, **common})
            print(line, flush=True)
            log.write(line + "\n")
            write_curves(out, kept)


if __name__ == "__main__":
    sys.exit(cli.run(main))
