"""Train the tracker with PPO in MJX: `python -m train.tracker` (`make train-tracker`).

    python -m train.tracker                               # smoke preset on the synthetic corpus (CPU, minutes)
    python -m train.tracker --preset gpu --motions data_cache/real.npz --impl warp --iterations 2000
    python -m train.tracker --resume runs/tracker          # continue exactly where it stopped

Writes to --out: config.json (resolved), ckpt/ (orbax, full TrainState: params, optimizers, normalizer,
sampler, env state, RNG, step), metrics.csv + curves.png, policy.msgpack (+ .json; the deploy artifact the
evaluator loads).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from envs.config import EnvConfig
from envs.tracking import TrackingEnv
from heracles_jax import checkpoint, networks, quant, runlog
from heracles_jax import sampler as sampler_lib
from heracles_jax.motion import load_motions
from train import ppo

CURVES = ("episode/return", "episode/length", "episode/score", "reward/mean_step", "env/track/joint_err",
          "env/terminated", "loss/aux",
          "lr/factor", "sampler/entropy", "env/nonfinite")


@dataclasses.dataclass(frozen=True)
class TrackerConfig:
    preset: str = "smoke"
    policy: str = "ifsq"  # ifsq | mlp
    iterations: int = 40
    seed: int = 0
    motions: tuple[str, ...] = ()  # empty: the synthetic default corpus
    bin_seconds: float = 1.0
    checkpoint_every: int = 20
    log_every: int = 5
    env: EnvConfig = EnvConfig.smoke()
    ppo: ppo.PPOConfig = ppo.PPOConfig.smoke()
    net: networks.TrackerNetConfig = networks.TrackerNetConfig.smoke()
    sampler: sampler_lib.SamplerConfig = sampler_lib.SamplerConfig.smoke()

    @classmethod
    def preset_config(cls, name: str, policy: str = "ifsq") -> TrackerConfig:
        bm = policy == "mlp"
        if name == "smoke":
            # CPU minutes: a smaller initial action noise (std 0.37 instead of 1) so that the action-rate
            # penalty does not dominate the first iterations of such a short run.
            net = dataclasses.replace(networks.TrackerNetConfig.smoke(policy), init_log_std=-1.0)
            return cls(preset=name, policy=policy, iterations=80, env=EnvConfig.smoke(bm_obs=bm), net=net)
        if name == "gpu":
            return cls(preset=name, policy=policy, iterations=3000, checkpoint_every=200, log_every=10,
                       env=EnvConfig.gpu(bm_obs=bm), ppo=dataclasses.replace(ppo.PPOConfig.gpu(), num_envs=16384),
                       net=networks.TrackerNetConfig.gpu(policy), sampler=sampler_lib.SamplerConfig())
        if name == "paper":
            return cls(preset=name, policy=policy, iterations=100_000, checkpoint_every=1000, log_every=50,
                       env=EnvConfig.paper(bm_obs=bm), ppo=ppo.PPOConfig.paper(),
                       net=networks.TrackerNetConfig.paper(policy), sampler=sampler_lib.SamplerConfig())
        raise ValueError(f"unknown preset {name!r} (smoke | gpu | paper)")


def config_from_dict(d: dict) -> TrackerConfig:
    """Inverse of checkpoint.config_to_dict for TrackerConfig (as written to config.json)."""
    from envs import config as ec
    from heracles_jax import rewards

    def build(cls, v):
        if not dataclasses.is_dataclass(cls):
            return tuple(v) if isinstance(v, list) else v
        kw = {}
        hints = {f.name: f for f in dataclasses.fields(cls)}
        sub = {"env": ec.EnvConfig, "ppo": ppo.PPOConfig, "net": networks.TrackerNetConfig,
               "sampler": sampler_lib.SamplerConfig, "reward": rewards.RewardConfig,
               "randomization": ec.RandomizationConfig, "noise": ec.ObsNoiseConfig,
               "termination": ec.TerminationConfig}
        for k, val in v.items():
            if k not in hints:
                raise ValueError(f"config key {k!r} is not a field of {cls.__name__}")
            kw[k] = build(sub[k], val) if k in sub and isinstance(val, dict) else (
                tuple(tuple(x) if isinstance(x, list) else x for x in val) if isinstance(val, list) else val)
        return cls(**kw)

    return build(TrackerConfig, d)


def make_aux_loss(cfg: TrackerConfig):
    if cfg.policy != "ifsq":
        return None
    return lambda aux, obs: networks.recon_loss(aux["recon"], obs["ref_window"])


def build(cfg: TrackerConfig, devices=None):
    """(env, env_params, init_fn, iteration_fn, actor, meta) for a config."""
    lib, meta = load_motions(list(cfg.motions) if cfg.motions else None)
    env = TrackingEnv(cfg.env, num_envs=cfg.ppo.num_envs)
    params = env.make_params(lib)
    actor, critic = networks.make_tracker_networks(cfg.net)
    init_fn, iteration_fn = ppo.make_train_fns(
        env, actor, critic, cfg.ppo, aux_loss_fn=make_aux_loss(cfg), sampler_cfg=cfg.sampler,
        bin_clip=lib.bin_clip, devices=devices, env_params=params,
    )
    return env, params, init_fn, iteration_fn, actor, meta


def code_usage_fn(actor, cfg: TrackerConfig):
    """Jitted iFSQ code statistics of the current observations (for logging), or None for the MLP."""
    if cfg.policy != "ifsq":
        return None
    norm_cfg = cfg.ppo.normalizer_config

    @jax.jit
    def usage(actor_params, normalizer, obs):
        from train import normalizer as norm_lib

        _, _, aux = actor.apply(actor_params, norm_lib.normalize(normalizer, obs, norm_cfg))
        u = quant.code_usage(aux["indices"], cfg.net.levels)
        return {"ifsq/fraction_used": jnp.mean(u["fraction_used"]), "ifsq/perplexity": jnp.mean(u["perplexity"]),
                "ifsq/code_perplexity": u["code_perplexity"], "ifsq/unique_codes": u["unique_codes"]}

    return usage


def export(out: pathlib.Path, ts: Any, cfg: TrackerConfig, meta) -> pathlib.Path:
    """The deploy artifact: actor params + normalizer + the resolved config."""
    conf = checkpoint.config_to_dict(cfg)
    conf["motion_clips"] = list(meta.clip_names)
    return checkpoint.export_policy(out / "policy.msgpack", ts.actor_params, ts.normalizer, conf)


def train(cfg: TrackerConfig, out: pathlib.Path, resume: bool = False, quiet: bool = False,
          overwrite: bool = False, time_limit: float | None = None) -> Any:
    """Run (or resume) PPO into `out`. `time_limit` (s) stops after the first iteration that ends past it,
    with a checkpoint and the exported policy, so that `--resume` continues from there."""
    ckpt_dir = out / "ckpt"
    if not resume and checkpoint.latest_step(ckpt_dir) is not None:
        if not overwrite:
            raise SystemExit(f"{out} already holds a tracker run; continue it with --resume {out}, "
                             f"or pass --overwrite to start over there")
        import shutil

        shutil.rmtree(ckpt_dir)
    out.mkdir(parents=True, exist_ok=True)
    conf = checkpoint.config_to_dict(cfg)
    (out / "config.json").write_text(json.dumps(conf, indent=2))
    env, params, init_fn, iteration_fn, actor, meta = build(cfg)
    ts = init_fn(jax.random.PRNGKey(cfg.seed))
    start = 0
    if resume and checkpoint.latest_step(ckpt_dir) is not None:
        ts = checkpoint.restore(ckpt_dir, ts, config=conf, ignore_config_keys=("iterations",))
        start = int(ts.iteration)
        print(f"resumed from {ckpt_dir} at iteration {start}")
    log = runlog.CsvLog(out / "metrics.csv", resume=resume)
    # rows logged after the checkpoint we resume from are dropped; wall time continues from the last kept row
    wall0 = log.truncate("iteration", start).get("wall_s", 0.0) if resume else 0.0
    usage = code_usage_fn(actor, cfg)
    steps_per_it = cfg.ppo.num_envs * cfg.ppo.rollout_len
    t_start, t_last, it_last = time.perf_counter(), time.perf_counter(), start
    print(f"tracker: preset={cfg.preset} policy={cfg.policy} envs={cfg.ppo.num_envs} impl={cfg.env.impl} "
          f"clips={len(meta.clip_names)} bins={env.num_bins} iterations {start}->{cfg.iterations} out={out}")
    for it in range(start, cfg.iterations):
        ts, m = iteration_fn(ts)
        done = it + 1
        out_of_time = time_limit is not None and time.perf_counter() - t_start > time_limit
        if done % cfg.log_every == 0 or done == cfg.iterations or done == start + 1 or out_of_time:
            m = jax.device_get(m)
            if usage is not None:
                m.update(jax.device_get(usage(ts.actor_params, ts.normalizer, ts.env_state.obs)))
            now = time.perf_counter()
            rate = (done - it_last) * steps_per_it / max(now - t_last, 1e-9)
            t_last, it_last = now, done
            row = {"iteration": done, "env_steps": done * steps_per_it, "wall_s": wall0 + now - t_start,
                   "steps_per_s": rate, **{k: v for k, v in m.items() if np.ndim(v) == 0}}
            log.write(row)
            if not quiet:
                extra = (f"score {row.get('episode/score', float('nan')):.3f} "
                         f"len {row.get('episode/length', float('nan')):.1f} "
                         f"reward {row.get('reward/mean_step', float('nan')):.3f}")
                rest = (cfg.iterations - done) * steps_per_it
                print(runlog.progress_line(done * steps_per_it, cfg.iterations * steps_per_it, rate,
                                           now - t_start, extra) + ("" if rest else " done"), flush=True)
        if done % cfg.checkpoint_every == 0 or done == cfg.iterations or out_of_time:
            if checkpoint.latest_step(ckpt_dir) != done:
                checkpoint.save(ckpt_dir, done, ts, conf)
            export(out, ts, cfg, meta)
        if out_of_time:
            print(f"time limit {time_limit:.0f} s reached at iteration {done}: checkpoint written; continue with "
                  f"--resume {out}", flush=True)
            break
    runlog.plot_curves(out / "metrics.csv", out / "curves.png", "env_steps", CURVES,
                       f"tracker {cfg.preset}/{cfg.policy}")
    return ts


def parse(argv: list[str] | None = None) -> tuple[TrackerConfig, pathlib.Path, bool, bool, float | None]:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="smoke", choices=["smoke", "gpu", "paper"])
    p.add_argument("--policy", default="ifsq", choices=["ifsq", "mlp"])
    p.add_argument("--motions", nargs="*", default=None, help="motion files/folders or a library cache")
    p.add_argument("--envs", type=int, default=None)
    p.add_argument("--iterations", type=int, default=None, help="PPO iterations (each envs × 24 env steps)")
    p.add_argument("--steps", type=int, default=None, help="env steps instead of --iterations")
    p.add_argument("--impl", choices=["jax", "warp"], default=None)
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--checkpoint-every", type=int, default=None)
    p.add_argument("--out", default="runs/tracker")
    p.add_argument("--resume", default=None, metavar="DIR", help="continue the run in DIR (its config.json)")
    p.add_argument("--overwrite", action="store_true", help="start over in an --out that holds a run")
    p.add_argument("--time-limit", type=float, default=None, metavar="S",
                   help="stop (with a checkpoint) after the first iteration that ends S seconds into the run")
    a = p.parse_args(argv)
    if a.time_limit is not None and a.time_limit < 0:
        p.error(f"--time-limit must be >= 0 seconds, got {a.time_limit}")
    if a.resume:
        out = pathlib.Path(a.resume)
        path = out / "config.json"
        if not path.exists():
            p.error(f"--resume {out}: no config.json there")
        cfg = config_from_dict(json.loads(path.read_text()))
    else:
        out = pathlib.Path(a.out)
        cfg = TrackerConfig.preset_config(a.preset, a.policy)
        if a.motions:
            cfg = dataclasses.replace(cfg, motions=tuple(str(pathlib.Path(m).absolute()) for m in a.motions))
        if a.envs:
            cfg = dataclasses.replace(cfg, ppo=dataclasses.replace(cfg.ppo, num_envs=a.envs))
        if a.impl:
            cfg = dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, impl=a.impl))
        if a.seed is not None:
            cfg = dataclasses.replace(cfg, seed=a.seed)
        if a.checkpoint_every:
            cfg = dataclasses.replace(cfg, checkpoint_every=a.checkpoint_every)
    if a.iterations is not None or a.steps is not None:
        n = a.iterations if a.iterations is not None else -(-a.steps // (cfg.ppo.num_envs * cfg.ppo.rollout_len))
        cfg = dataclasses.replace(cfg, iterations=n)
    return cfg, out, a.resume is not None, a.overwrite, a.time_limit


def main(argv: list[str] | None = None) -> None:
    cfg, out, resume, overwrite, time_limit = parse(argv)
    train(cfg, out, resume=resume, overwrite=overwrite, time_limit=time_limit)


if __name__ == "__main__":
    main()
