"""The command line of `python -m train.tracker`: flags -> (resolved TrackerConfig, out folder, mode).

New runs take a preset (+ policy, envs, impl, seed, dtype, motions); `--resume DIR` and `--continue DIR` take
DIR's config.json and change only what leaves the learner's shapes alone (see `parse`). The usage text is
train.tracker's docstring.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
from typing import NamedTuple

from envs.config import parse_low_termination
from heracles_jax import cli, robot, vq
from heracles_jax.generator import loop
from train.tracker_config import TrackerConfig, config_from_dict
from train.tracker_policies import POLICIES


class Args(NamedTuple):
    cfg: TrackerConfig
    out: pathlib.Path
    resume: bool
    overwrite: bool
    time_limit: float | None
    continue_from: pathlib.Path | None = None
    grow: bool = False  # --grow-corpus: the continued corpus may add clips to the learner's


def _config_of_run(p: argparse.ArgumentParser, flag: str, folder: pathlib.Path) -> TrackerConfig:
    path = folder / "config.json"
    if not path.exists():
        p.error(f"{flag} {folder}: no config.json there")
    try:
        return config_from_dict(json.loads(path.read_text()))
    except (ValueError, TypeError) as e:
        p.error(f"{flag} {folder}: {path} is not a tracker config ({e})")


def build_parser(description: str | None = None) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m train.tracker", description=description,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default=None, choices=["smoke", "gpu", "paper"], help="default smoke")
    p.add_argument("--policy", default=None, choices=list(POLICIES),
                   help="default ifsq; the baselines of the paper's Tab. 4: mlp, transformer, vqvae (BM "
                        "observations), ifsq_bm (BM + height), ifsq_h (proposed + height)")
    p.add_argument("--motions", nargs="*", default=None,
                   help="motion files/folders or a library cache (with --continue: the same clips, e.g. elsewhere)")
    p.add_argument("--envs", type=int, default=None)
    p.add_argument("--iterations", type=int, default=None, help="PPO iterations (each envs × 24 env steps)")
    p.add_argument("--steps", type=int, default=None, help="env steps instead of --iterations")
    p.add_argument("--impl", choices=["jax", "warp"], default=None)
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--critic-lr-fixed", action="store_true",
                   help="critic lr not scaled by the KL factor (ppo.critic_lr_follows_kl=False; also with --continue)")
    p.add_argument("--dtype", choices=["float32", "bfloat16"], default=None,
                   help="matmul dtype of the networks (params stay float32; also with --continue)")
    p.add_argument("--vq-norm", choices=list(vq.NORMS), default=None,
                   help="--policy vqvae, new runs: the codebook on the sphere (l2, the presets') or plain (none, "
                        "the run that diverged; heracles_jax/vq.py)")
    p.add_argument("--vq-groups", type=int, default=None,
                   help="--policy vqvae, new runs: G codebooks, one per vq_dim/G latent channels (G·log2 K bits "
                        "per frame; 1, the paper's single codebook, is every preset's)")
    p.add_argument("--joint-pos-reward", default=None, metavar="W[,SIGMA]",
                   help="add the joint-position term W·exp(-|q - q_ref|^2/SIGMA^2) to the reward (not in the paper's "
                        "Tab. 1a; SIGMA default 1 rad; W 0 = off; also with --continue)")
    p.add_argument("--solver", default=None, metavar="I,LS",
                   help="Newton iterations and line-search iterations of the training physics (default: the "
                        "model's 3,5; also with --continue)")
    p.add_argument("--sampler-difficulty", default=None, choices=["score", "failure"],
                   help="what the adaptive sampler's bin difficulty measures: 'score' (the paper: 1 - mean "
                        "tracking score, at the start bin) or 'failure' (termination hazard where it happens; "
                        "heracles_jax.sampler); also with --continue, whose sampler statistics then start over")
    p.add_argument("--sampler-cap", type=float, default=None, metavar="C",
                   help="the adaptive sampler's cap c of Eq. 17, F^ = min(F, c·mean F) (default 3): a larger c lets "
                        "the hardest bins (e.g. get-ups) take more of the episode starts; also with --continue")
    p.add_argument("--tilt-termination", default=None, metavar="TEST[,RAD]",
                   help="the tilt failure test of training: 'gravity_z' (BeyondMimic's |g_z - g_z,ref| > 0.8, the "
                        "default; blind to lying on the wrong side) or 'gravity_angle[,RAD]' (the evaluator's angle "
                        "between the body-frame gravity directions > RAD, default 1.2); also with --continue")
    p.add_argument("--low-termination", default=None, metavar="Z,SCALE",
                   help="while the reference pelvis is below Z m, training's root and end-effector height failure "
                        "thresholds (0.25 m) are SCALE times larger (e.g. 0.65,2: a lagging rise goes on); default "
                        "off; also with --continue")
    p.add_argument("--ppo-schedule", default=None, metavar="EPOCHS,MINIBATCHES",
                   help="the update's schedule per iteration (default 5,4: the paper's; e.g. 2,4 does 40 %% of "
                        "the update's arithmetic; also with --continue)")
    p.add_argument("--grad-chunks", type=int, default=None, metavar="K",
                   help="split each minibatch's backward pass into K summed micro-batches (the same gradient up "
                        "to rounding, 1/K of the activation memory; default 1); also with --continue")
    p.add_argument("--checkpoint-every", type=int, default=None)
    p.add_argument("--out", default="runs/tracker")
    p.add_argument("--resume", default=None, metavar="DIR", help="continue the run in DIR (its config.json)")
    p.add_argument("--continue", dest="cont", default=None, metavar="DIR",
                   help="continue the learner state in DIR (e.g. checkpoints/tracker: params, optimizers, "
                        "normalizer, sampler, RNG, iteration; fresh envs) into --out, with DIR's config")
    p.add_argument("--grow-corpus", action="store_true",
                   help="with --continue and --motions: the corpus may add clips to the learner's (e.g. mirrored "
                        "ones, `motion build --mirror`); they follow its clips, and their sampler bins start fresh")
    p.add_argument("--generator", default=None, metavar="DIR",
                   help="fine-tune with the generator in the loop: a generator run folder (or generator.msgpack) "
                        "whose plans feed the reference window of --generator-fraction of the envs (rewards "
                        "still compare with the motion library; also with --continue)")
    p.add_argument("--generator-fraction", type=float, default=None, metavar="F",
                   help="share of the envs fed by the generator (default 0.25)")
    p.add_argument("--generator-sampler", default=None, metavar="K=V,...",
                   help="override the generator's sampler, e.g. t_start=0.3,noise_scale=0 (SamplerConfig fields)")
    p.add_argument("--generator-gate", default=None, metavar="H,TILT",
                   help="plans only for generator-fed envs off the reference (root height error > H m or root "
                        "angle > TILT rad), as the gated Heracles loop (e.g. 0.1,0.3); 'off' = always replan")
    p.add_argument("--overwrite", action="store_true", help="start over in an --out that holds a run")
    p.add_argument("--time-limit", type=float, default=None, metavar="S",
                   help="stop (with a checkpoint) after the first iteration that ends S seconds after the start "
                        "(building and compiling count: a wall-clock budget)")
    return p


def parse(argv: list[str] | None = None, description: str | None = None) -> Args:
    p = build_parser(description)
    a = p.parse_args(argv)
    if a.time_limit is not None and a.time_limit < 0:
        p.error(f"--time-limit must be >= 0 seconds, got {a.time_limit}")
    if a.grow_corpus and not (a.cont and a.motions):
        p.error("--grow-corpus goes with --continue DIR --motions ... (the grown corpus)")
    if a.resume and a.cont:
        p.error("--resume and --continue exclude each other (exact resume vs. learner state with fresh envs)")
    cfg, out = _base_config(p, a)
    if a.motions:  # a new run's corpus, or --continue's at another path (checked clip for clip when it loads)
        cfg = dataclasses.replace(cfg, motions=tuple(cli.portable_path(m) for m in a.motions))
    if a.checkpoint_every:
        cfg = dataclasses.replace(cfg, checkpoint_every=a.checkpoint_every)
    cfg = _with_generator_args(p, a, cfg)
    if a.joint_pos_reward is not None:
        cfg = _with_joint_pos_reward(p, a, cfg)
    if a.solver is not None:
        cfg = _with_solver(p, a, cfg)
    if a.tilt_termination is not None:
        cfg = _with_tilt_termination(p, a, cfg)
    if a.low_termination is not None:
        cfg = _with_low_termination(p, a, cfg)
    if a.sampler_difficulty is not None:
        _refuse_with_resume(p, a, "--sampler-difficulty")
        cfg = dataclasses.replace(cfg, sampler=dataclasses.replace(cfg.sampler, difficulty=a.sampler_difficulty))
    if a.sampler_cap is not None:
        _refuse_with_resume(p, a, "--sampler-cap")
        if not a.sampler_cap > 0:
            p.error(f"--sampler-cap {a.sampler_cap}: must be > 0")
        cfg = dataclasses.replace(cfg, sampler=dataclasses.replace(cfg.sampler, cap=a.sampler_cap))
    if a.ppo_schedule is not None:
        cfg = _with_ppo_schedule(p, a, cfg)
    if a.grad_chunks is not None:  # after --envs and --ppo-schedule, which set the minibatch it divides
        cfg = _with_grad_chunks(p, a, cfg)
    if a.critic_lr_fixed and not a.resume:
        cfg = dataclasses.replace(cfg, ppo=dataclasses.replace(cfg.ppo, critic_lr_follows_kl=False))
    if a.iterations is not None or a.steps is not None:
        n = a.iterations if a.iterations is not None else -(-a.steps // (cfg.ppo.num_envs * cfg.ppo.rollout_len))
        cfg = dataclasses.replace(cfg, iterations=n)
    return Args(cfg, out, a.resume is not None, a.overwrite, a.time_limit,
                pathlib.Path(a.cont) if a.cont else None, a.grow_corpus)


def _base_config(p: argparse.ArgumentParser, a: argparse.Namespace) -> tuple[TrackerConfig, pathlib.Path]:
    """The run's config before the recipe flags -> (config, out): a preset's (with --envs, --impl, --seed,
    --dtype), or that of the run in --resume / --continue (which only --impl, and for --continue --envs
    and --dtype, may change)."""
    src = a.resume or a.cont
    if src:
        fixed = ("preset", "policy", "seed") + (("motions", "envs", "dtype", "grad_chunks") if a.resume else ())
        given = [f"--{k.replace('_', '-')}" for k in fixed if getattr(a, k) is not None]
        given += (["--vq-norm"] if a.vq_norm else []) + (["--vq-groups"] if a.vq_groups is not None else [])
        if given:
            p.error(f"{'--resume' if a.resume else '--continue'} takes its config from {src}/config.json; "
                    f"{', '.join(given)} cannot change it")
        cfg = _config_of_run(p, "--resume" if a.resume else "--continue", pathlib.Path(src))
        out = pathlib.Path(a.resume) if a.resume else pathlib.Path(a.out)
        if a.impl:  # physics backend only: same learner, same observations
            cfg = dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, impl=a.impl))
        if a.cont and a.envs:  # the learner state has no per-env leaf
            cfg = dataclasses.replace(cfg, ppo=dataclasses.replace(cfg.ppo, num_envs=a.envs))
        if a.cont and a.dtype:  # arithmetic only: same parameters
            cfg = dataclasses.replace(cfg, net=dataclasses.replace(cfg.net, dtype=a.dtype))
    else:
        out = pathlib.Path(a.out)
        cfg = TrackerConfig.preset_config(a.preset or "smoke", a.policy or "ifsq")
        if a.envs:
            cfg = dataclasses.replace(cfg, ppo=dataclasses.replace(cfg.ppo, num_envs=a.envs))
        if a.impl:
            cfg = dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, impl=a.impl))
        if a.seed is not None:
            cfg = dataclasses.replace(cfg, seed=a.seed)
        if a.dtype:
            cfg = dataclasses.replace(cfg, net=dataclasses.replace(cfg.net, dtype=a.dtype))
        cfg = _vq_flags(p, a, cfg)
    return cfg, out


def _vq_flags(p: argparse.ArgumentParser, a: argparse.Namespace, cfg: TrackerConfig) -> TrackerConfig:
    """--vq-norm / --vq-groups on a new --policy vqvae run."""
    for flag, field, value in (("--vq-norm", "vq_norm", a.vq_norm), ("--vq-groups", "vq_groups", a.vq_groups)):
        if value is None:
            continue
        if cfg.policy != "vqvae":
            p.error(f"{flag} is a setting of --policy vqvae, not of {cfg.policy!r}")
        try:
            cfg = dataclasses.replace(cfg, net=dataclasses.replace(cfg.net, **{field: value}))
        except ValueError as e:
            p.error(f"{flag} {value}: {e}")
    return cfg


def _refuse_with_resume(p: argparse.ArgumentParser, a: argparse.Namespace, flags: str) -> None:
    """Recipe flags change the config, which --resume takes unchanged from its run: one clear error."""
    if a.resume:
        p.error(f"--resume takes its config from {a.resume}/config.json; {flags} cannot change it (use --continue)")


def _with_joint_pos_reward(p: argparse.ArgumentParser, a: argparse.Namespace, cfg: TrackerConfig) -> TrackerConfig:
    """`cfg` with --joint-pos-reward W[,SIGMA] in env.reward (rewards.RewardConfig.joint_pos)."""
    _refuse_with_resume(p, a, "--joint-pos-reward")
    parts = [x.strip() for x in a.joint_pos_reward.split(",")]
    try:
        if not 1 <= len(parts) <= 2:
            raise ValueError("expected W or W,SIGMA")
        w, sigma = float(parts[0]), float(parts[1]) if len(parts) == 2 else cfg.env.reward.joint_pos_sigma
        reward = dataclasses.replace(cfg.env.reward, joint_pos=w, joint_pos_sigma=sigma)
    except ValueError as e:
        p.error(f"--joint-pos-reward {a.joint_pos_reward!r}: {e}")
    return dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, reward=reward))


def parse_ppo_schedule(text: str) -> tuple[int, int]:
    """'EPOCHS,MINIBATCHES' (--ppo-schedule of train.tracker and train.bench) -> (epochs, minibatches), both
    at least 1; ValueError otherwise."""
    try:
        epochs, minibatches = (int(x) for x in text.split(","))
    except ValueError:
        raise ValueError(f"{text!r} is not two integers") from None
    if epochs < 1 or minibatches < 1:
        raise ValueError("epochs and minibatches must be at least 1")
    return epochs, minibatches


def _with_ppo_schedule(p: argparse.ArgumentParser, a: argparse.Namespace, cfg: TrackerConfig) -> TrackerConfig:
    """`cfg` with --ppo-schedule EPOCHS,MINIBATCHES as ppo.num_epochs / num_minibatches."""
    _refuse_with_resume(p, a, "--ppo-schedule")
    try:
        epochs, minibatches = parse_ppo_schedule(a.ppo_schedule)
        samples = cfg.ppo.num_envs * cfg.ppo.rollout_len
        if samples % minibatches:
            raise ValueError(f"{minibatches} minibatches do not divide the {samples:,} samples of an iteration")
        ppo = dataclasses.replace(cfg.ppo, num_epochs=epochs, num_minibatches=minibatches)
    except ValueError as e:
        p.error(f"--ppo-schedule {a.ppo_schedule!r}: {e} (expected EPOCHS,MINIBATCHES, e.g. 2,4)")
    return dataclasses.replace(cfg, ppo=ppo)


def _with_grad_chunks(p: argparse.ArgumentParser, a: argparse.Namespace, cfg: TrackerConfig) -> TrackerConfig:
    """`cfg` with --grad-chunks K as ppo.grad_chunks (memory only: the same gradient; refused with --resume
    by `_base_config`); K must divide the minibatch."""
    minibatch = cfg.ppo.num_envs * cfg.ppo.rollout_len // cfg.ppo.num_minibatches
    if a.grad_chunks < 1 or minibatch % a.grad_chunks:
        p.error(f"--grad-chunks {a.grad_chunks}: must be at least 1 and divide the minibatch of {minibatch:,} "
                f"samples")
    return dataclasses.replace(cfg, ppo=dataclasses.replace(cfg.ppo, grad_chunks=a.grad_chunks))


def _with_solver(p: argparse.ArgumentParser, a: argparse.Namespace, cfg: TrackerConfig) -> TrackerConfig:
    """`cfg` with --solver I,LS as env.solver (robot.load_mj_model(solver=...))."""
    _refuse_with_resume(p, a, "--solver")
    try:
        solver = robot.parse_solver(a.solver)
    except ValueError as e:
        p.error(f"--solver: {e}")
    return dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, solver=solver))


def _with_tilt_termination(p: argparse.ArgumentParser, a: argparse.Namespace, cfg: TrackerConfig) -> TrackerConfig:
    """`cfg` with --tilt-termination TEST[,RAD] in env.termination (envs.config.TerminationConfig.tilt_test)."""
    _refuse_with_resume(p, a, "--tilt-termination")
    test, _, rad = a.tilt_termination.partition(",")
    term = cfg.env.termination
    try:
        if rad and test != "gravity_angle":
            raise ValueError("a threshold in rad goes with gravity_angle only")
        term = dataclasses.replace(term, tilt_test=test, tilt_angle=float(rad) if rad else term.tilt_angle)
    except ValueError as e:
        p.error(f"--tilt-termination {a.tilt_termination!r}: {e}")
    return dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, termination=term))


def _with_low_termination(p: argparse.ArgumentParser, a: argparse.Namespace, cfg: TrackerConfig) -> TrackerConfig:
    """`cfg` with --low-termination Z,SCALE in env.termination (TerminationConfig.low_ref_z, low_ref_scale)."""
    _refuse_with_resume(p, a, "--low-termination")
    try:
        z, scale = parse_low_termination(a.low_termination)
    except ValueError as e:
        p.error(f"--low-termination {a.low_termination!r}: {e}")
    term = dataclasses.replace(cfg.env.termination, low_ref_z=z, low_ref_scale=scale)
    return dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, termination=term))


def _with_generator_args(p: argparse.ArgumentParser, a: argparse.Namespace, cfg: TrackerConfig) -> TrackerConfig:
    """`cfg` with the --generator* options applied (a run's config may carry a generator already)."""
    given = [f for f in ("generator", "generator_fraction", "generator_sampler", "generator_gate")
             if getattr(a, f) is not None]
    if not given:
        return cfg
    _refuse_with_resume(p, a, ", ".join("--" + f.replace("_", "-") for f in given))
    g = cfg.generator
    path = cli.portable_path(a.generator) if a.generator else g.path
    if not path:
        p.error("--generator-fraction / --generator-sampler / --generator-gate need --generator DIR")
    try:
        sampler = tuple(loop.sampler_overrides(a.generator_sampler).items()) if a.generator_sampler is not None \
            else g.sampler
        gate = g.gate if a.generator_gate is None else _gate(a.generator_gate)
        g = dataclasses.replace(g, path=path, sampler=sampler, gate=gate,
                                fraction=g.fraction if a.generator_fraction is None else a.generator_fraction)
    except ValueError as e:
        p.error(str(e))
    return dataclasses.replace(cfg, generator=g)


def _gate(text: str) -> tuple[float, ...]:
    """`--generator-gate` 'H,TILT' -> (H, TILT); 'off' -> ()."""
    if text.strip().lower() == "off":
        return ()
    try:
        return tuple(float(x) for x in text.split(","))
    except ValueError:
        raise ValueError(f"--generator-gate {text!r}: expected H,TILT (metres, radians) or 'off'") from None
