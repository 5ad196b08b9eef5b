"""Train the tracker with PPO in MJX: `python -m train.tracker` (`make train-tracker`).

    python -m train.tracker                               # smoke preset on the synthetic corpus (CPU, minutes)
    python -m train.tracker --preset gpu --motions data_cache/real.npz --impl warp --iterations 2000
    python -m train.tracker --resume runs/tracker          # continue exactly where it stopped
    python -m train.tracker --continue checkpoints/tracker --generator runs/gen --generator-fraction 0.25 \
        --out runs/tracker_ft                              # fine-tune with the generator in the loop

Writes to --out: config.json (resolved), ckpt/ (orbax, full TrainState: params, optimizers, normalizer,
sampler, env state, RNG, step), metrics.csv + curves.png, policy.msgpack (+ .json; the deploy artifact the
evaluator loads).
"""

from __future__ import annotations

import json
import pathlib
import shutil
import sys
import time
from collections.abc import Sequence
from typing import Any

import jax
import numpy as np

from envs.generated import make_env
from heracles_jax import checkpoint, cli, motion, networks, runlog, tree_file
from heracles_jax import sampler as sampler_lib
from heracles_jax.motion import load_motions
from train import ppo, tracker_args
from train.tracker_args import Args  # noqa: F401 (parse's result)
from train.tracker_config import TrackerConfig, config_from_dict  # noqa: F401 (the CLI's config)
from train.tracker_policies import POLICIES, PolicyPreset, code_usage_fn, make_aux_loss  # noqa: F401

CURVES = ("episode/return", "episode/length", "episode/score", "reward/mean_step", "env/track/joint_err",
          "env/terminated", "loss/aux",
          "lr/factor", "sampler/entropy", "env/nonfinite", "env/mix/score_generator", "env/mix/score_library")


def build(cfg: TrackerConfig, devices=None, phases: bool = False, clip_order: list[str] | None = None,
          grow: bool = False):
    """(env, env_params, init_fn, iteration_fn, actor, meta) for a config; phases=True appends the
    phase-split functions of ppo.make_train_fns (for `make bench`). `clip_order` (a learner state's clips,
    see `recorded_clip_order`) puts the corpus's clips in that order, so the bin sampler's state keeps
    meaning the same bins; a corpus of other clips is refused, except (`grow`) one that adds clips, which
    follow the learner's."""
    lib, meta = load_motions(list(cfg.motions) if cfg.motions else None)
    if clip_order is not None:
        try:
            lib, meta = motion.reorder_clips(lib, meta, clip_order, where=f"motions {list(cfg.motions)}",
                                             allow_extra=grow)
        except ValueError as e:
            hint = "" if grow else " (--grow-corpus accepts a corpus that adds clips)"
            raise SystemExit(f"{e}: the learner state was trained on other clips{hint}") from None
    env, params = make_env(cfg.env, cfg.ppo.num_envs, cfg.generator, lib)
    actor, critic = networks.make_tracker_networks(cfg.net)
    fns = ppo.make_train_fns(
        env, actor, critic, cfg.ppo, aux_loss_fn=make_aux_loss(cfg), sampler_cfg=cfg.sampler,
        bin_clip=lib.bin_clip, devices=devices, env_params=params, phases=phases,
    )
    return (env, params, *fns[:2], actor, meta) + tuple(fns[2:])


def export(out: pathlib.Path, ts: Any, cfg: TrackerConfig, meta, path: pathlib.Path | None = None) -> pathlib.Path:
    """The deploy artifact (`path`, default out/policy.msgpack): actor params + normalizer + the resolved config."""
    conf = checkpoint.config_to_dict(cfg)
    conf["motion_clips"] = list(meta.clip_names)
    return checkpoint.export_policy(path or out / "policy.msgpack", ts.actor_params, ts.normalizer, conf)


LEARNER = "learner"  # the portable learner state: learner.json + learner.NNN.msgpack (heracles_jax.tree_file)
CONTINUE_IGNORED = ("iterations", "checkpoint_every", "log_every", "generator")  # may change when continuing
# (and ppo.num_envs / env.impl, compared below through the learner tree and the rest of the config)


def save_learner(out: pathlib.Path, ts: Any, conf: dict, env_steps: int,
                 clip_names: Sequence[str]) -> list[pathlib.Path]:
    """The portable learner state of `ts` (no env state) beside the deploy file; each part <= 15 MiB.
    `env_steps` is the run's total (runs continued with another env count make it differ from
    iteration · envs · rollout_len); `clip_names` the corpus order its bin sampler's state follows."""
    return tree_file.save_tree(out, LEARNER, ppo.learner_state(ts), conf,
                               extra={"iteration": int(ts.iteration), "env_steps": int(env_steps),
                                      "clip_names": list(clip_names)})


def learner_iteration(folder: pathlib.Path, manifest: dict | None = None) -> int:
    """The iteration `folder`'s learner state was saved at (save_learner's extra.iteration); `manifest`: its
    learner.json when already read. A manifest without it is a BadInputError naming the file."""
    manifest = tree_file.read_manifest(folder, LEARNER) if manifest is None else manifest
    it = manifest.get("extra", {}).get("iteration")
    if not isinstance(it, int):
        raise cli.BadInputError(f"{pathlib.Path(folder) / (LEARNER + '.json')} names no iteration "
                                "(extra.iteration)")
    return it


def _without_batch_and_impl(conf: dict) -> dict:
    """A continued run may change the env count, the physics backend and its solver budget, the matmul dtype,
    whether the critic's lr follows the KL factor, the update's epochs, minibatches and micro-batches, the optional
    joint-position reward, the sampler's
    difficulty measure and cap and the tilt and near-ground termination tests: none of them shapes the learner."""
    conf = json.loads(json.dumps(conf))
    conf.get("ppo", {}).pop("num_envs", None)
    conf.get("env", {}).pop("impl", None)
    conf.get("env", {}).pop("solver", None)  # the Newton budget (physics, like impl; absent in older runs)
    conf.get("net", {}).pop("dtype", None)
    # the update's rule, --ppo-schedule, --grad-chunks
    for k in ("critic_lr_follows_kl", "num_epochs", "num_minibatches", "grad_chunks"):
        conf.get("ppo", {}).pop(k, None)
    for k in ("joint_pos", "joint_pos_sigma"):  # the optional reward term (--joint-pos-reward): not the learner's shape
        conf.get("env", {}).get("reward", {}).pop(k, None)
    for k in ("difficulty", "failure_horizon", "cap"):  # what the sampler's d measures, its cap c (--sampler-*)
        conf.get("sampler", {}).pop(k, None)
    for k in ("tilt_test", "tilt_angle", "low_ref_z", "low_ref_scale"):  # --tilt-/--low-termination: when episodes end
        conf.get("env", {}).get("termination", {}).pop(k, None)
    conf.pop("motions", None)  # where the corpus lies; its clips are matched by build(clip_order=...)
    return conf


def _with_defaults(conf: dict) -> dict:
    """`conf` with every field the saved run predates at its default (through config_from_dict, as the run's
    config.json loads: a field absent in an older run means its default). So a checkpoint or learner written
    before a field existed (e.g. net.vq_norm) is taken; a changed field is still refused by name."""
    return checkpoint.config_to_dict(config_from_dict(conf))


def _comparable_learner_config(conf: dict) -> dict:
    """`_with_defaults`, then `_without_batch_and_impl`: what --continue compares."""
    return _without_batch_and_impl(_with_defaults(conf))


def recorded_clip_order(src: pathlib.Path) -> list[str] | None:
    """The clip order a run in `src` was trained in: its learner state's (learner.json), else its deploy
    file's (policy.msgpack.json); None when neither records it."""
    learner = src / f"{LEARNER}.json"
    if learner.is_file():
        names = tree_file.read_manifest(src, LEARNER).get("extra", {}).get("clip_names")
        if names is not None:
            return list(names)
    side = src / "policy.msgpack.json"
    names = json.loads(side.read_text()).get("motion_clips") if side.is_file() else None
    return None if names is None else list(names)


def load_learner(src: pathlib.Path, ts: Any, conf: dict, num_clips: int | None = None) -> Any:
    """`ts` (fresh envs) with the learner state saved in `src`; refuses a learner of another config.
    `num_clips`: the learner's clips are the first `num_clips` of a grown corpus (`build(grow=True)`): its
    sampler covers their bins, and the bins of the added clips start fresh (`sampler.grow`)."""
    full = ts.sampler
    scfg = config_from_dict(conf).sampler if num_clips is not None else None
    if num_clips is not None:  # a template of the learner's own bins, the first ones of the grown corpus
        b0 = int(np.sum(np.asarray(full.bin_clip) < num_clips))
        ts = ts.replace(sampler=sampler_lib.init(b0, scfg, full.bin_clip[:b0]))
    learner, _ = tree_file.load_tree(src, LEARNER, ppo.learner_state(ts), config=conf,
                                     ignore_config_keys=CONTINUE_IGNORED, comparable=_comparable_learner_config)
    ts = ppo.with_learner(ts, learner)
    if ts.sampler.num_bins < full.num_bins:
        print(f"grown corpus: {full.num_bins - ts.sampler.num_bins} new bins start fresh in the sampler")
        ts = ts.replace(sampler=sampler_lib.grow(ts.sampler, full.bin_clip, scfg))
    return ts


def _restart_sampler_if_d_changed(ts: Any, saved: dict, cfg: sampler_lib.SamplerConfig) -> Any:
    """`ts` with its sampler's statistics restarted when the saved run's d measured something else (another
    `difficulty` or `failure_horizon`; fields absent in older runs mean the defaults)."""
    default = sampler_lib.SamplerConfig()
    keys = ("difficulty", "failure_horizon")
    before = tuple(saved.get(k, getattr(default, k)) for k in keys)
    if before == tuple(getattr(cfg, k) for k in keys):
        return ts
    print(f"sampler difficulty {before} -> {(cfg.difficulty, cfg.failure_horizon)}: its per-bin statistics "
          f"start over (no second warm-up)")
    return ts.replace(sampler=sampler_lib.restart(ts.sampler, cfg))


def _start_state(cfg: TrackerConfig, conf: dict, init_fn, ckpt_dir: pathlib.Path, resume: bool,
                 continue_from: pathlib.Path | None, num_clips: int | None = None) -> tuple[Any, int]:
    """Fresh, exactly resumed (--resume: orbax, with env state) or continued (--continue: learner state,
    envs restarted by reference-state initialization) TrainState, and its iteration. `num_clips`: continued
    on a grown corpus whose first `num_clips` clips are the learner's (`load_learner`)."""
    if continue_from is not None and not (continue_from / f"{LEARNER}.json").is_file():
        return warm_start_from_policy(cfg, init_fn, continue_from)
    if continue_from is not None:
        manifest = tree_file.read_manifest(continue_from, LEARNER)
        it0 = learner_iteration(continue_from, manifest)
        # new envs drawn with a key of their own, so a continued run does not replay the first resets
        ts = load_learner(continue_from, init_fn(jax.random.fold_in(jax.random.PRNGKey(cfg.seed), it0)), conf,
                          num_clips=num_clips)
        print(f"continuing the learner state of {continue_from} at iteration {int(ts.iteration)} (fresh envs)")
        ts = _restart_sampler_if_d_changed(ts, manifest["config"].get("sampler", {}), cfg.sampler)
        return ts, int(ts.iteration)
    ts = init_fn(jax.random.PRNGKey(cfg.seed))
    if resume and checkpoint.latest_step(ckpt_dir) is not None:
        ts = checkpoint.restore(ckpt_dir, ts, config=conf, ignore_config_keys=("iterations",),
                                comparable=_with_defaults)
        print(f"resumed from {ckpt_dir} at iteration {int(ts.iteration)}")
    return ts, int(ts.iteration)


def warm_start_from_policy(cfg: TrackerConfig, init_fn, src: pathlib.Path) -> tuple[Any, int]:
    """A run that shipped only its deploy file (no learner state): actor params and normalizer from
    src/policy.msgpack; critic, optimizers and sampler start fresh (the critic relearns its values while
    the KL-adaptive lr keeps the policy steps small). The iteration count goes on from src/metrics.csv."""
    path = src / "policy.msgpack"
    if not path.is_file():
        raise SystemExit(f"--continue {src}: neither {LEARNER}.json nor policy.msgpack there")
    params, normalizer, _ = checkpoint.load_policy(path)
    rows = runlog.CsvLog(src / "metrics.csv", resume=True).read() if (src / "metrics.csv").is_file() else {}
    it0 = int(rows["iteration"][-1]) if len(rows.get("iteration", ())) else 0
    ts = init_fn(jax.random.fold_in(jax.random.PRNGKey(cfg.seed), it0))
    learner = dict(ppo.learner_state(ts), actor_params=params, normalizer=normalizer,
                   iteration=np.asarray(it0, np.int32))  # the rest (critic, optimizers, sampler) as init
    ts = ppo.with_learner(ts, jax.device_get(learner))
    print(f"continuing {path} at iteration {it0}: actor and normalizer loaded, no learner state there, so the "
          f"critic, both optimizers and the sampler start fresh", flush=True)
    return ts, it0


def _prepare_out(out: pathlib.Path, resume: bool, overwrite: bool, continue_from: pathlib.Path | None) -> None:
    ckpt_dir = out / "ckpt"
    if not resume and checkpoint.latest_step(ckpt_dir) is not None:
        if not overwrite:
            raise SystemExit(f"{out} already holds a tracker run; continue it with --resume {out}, "
                             f"or pass --overwrite to start over there")
        shutil.rmtree(ckpt_dir)
    out.mkdir(parents=True, exist_ok=True)
    if continue_from is not None and continue_from.resolve() != out.resolve():
        src_csv = continue_from / "metrics.csv"
        if src_csv.is_file():  # the curve goes on from the source run's
            shutil.copyfile(src_csv, out / "metrics.csv")


START = "start.json"  # how a run in --out began: {"continue_from": DIR or null, "grow": bool}


def _resume_source(out: pathlib.Path, resume: bool, continue_from: pathlib.Path | None, grow: bool
                   ) -> tuple[pathlib.Path | None, bool]:
    """(continue_from, grow) of this call (`train` records how a new run began in out/start.json). A --resume of
    a run that stopped before its first checkpoint begins the same way again: a continued run from its
    source's learner state (not from scratch with the source's config), a fresh one from scratch."""
    if not resume:
        return continue_from, grow
    if checkpoint.latest_step(out / "ckpt") is not None:
        return None, grow
    start = out / START
    if not start.is_file():
        if (out / "metrics.csv").is_file():  # a run from before start.json: it may have been a continued one
            raise SystemExit(f"--resume {out}: no checkpoint in {out / 'ckpt'} and no {START} saying how the "
                             f"run began; start it again with its first command (and --overwrite)")
        print(f"--resume {out}: no checkpoint yet, so the run starts from iteration 0 with its config", flush=True)
        return None, grow
    began = json.loads(start.read_text())
    if began.get("continue_from") is None:
        print(f"--resume {out}: no checkpoint yet, so the run starts again from iteration 0", flush=True)
        return None, grow
    src = pathlib.Path(began["continue_from"])
    print(f"--resume {out}: no checkpoint yet, so it continues again from {src} (as it began)", flush=True)
    return src, bool(began.get("grow", False))


def train(cfg: TrackerConfig, out: pathlib.Path, resume: bool = False, quiet: bool = False,
          overwrite: bool = False, time_limit: float | None = None,
          continue_from: pathlib.Path | None = None, grow: bool = False) -> Any:
    """Run, resume (`resume`: exact, from out/ckpt) or continue (`continue_from`: a folder with a learner
    state, e.g. checkpoints/tracker) PPO into `out`. `time_limit` (s, counted from this call: building and
    compiling included) stops after the first iteration that ends past it, with a checkpoint, the learner
    state and the exported policy."""
    t_call = time.perf_counter()
    continue_from = None if continue_from is None else pathlib.Path(continue_from)
    ckpt_dir = out / "ckpt"
    continue_from, grow = _resume_source(out, resume, continue_from, grow)
    _prepare_out(out, resume, overwrite, continue_from)
    if not resume:
        src = None if continue_from is None else str(continue_from)
        (out / START).write_text(json.dumps(dict(continue_from=src, grow=grow)))
    conf = checkpoint.config_to_dict(cfg)
    (out / "config.json").write_text(json.dumps(conf, indent=2))
    order = recorded_clip_order(continue_from) if continue_from is not None else None
    env, params, init_fn, iteration_fn, actor, meta = build(cfg, clip_order=order, grow=grow)
    # grown: the learner's clips are the first ones of the corpus (build put them there)
    ts, start = _start_state(cfg, conf, init_fn, ckpt_dir, resume, continue_from,
                             len(order) if grow and order is not None else None)
    log = runlog.CsvLog(out / "metrics.csv", resume=resume or continue_from is not None)
    # rows logged after the state we start from are dropped; wall time continues from the last kept row
    wall0 = log.truncate("iteration", start).get("wall_s", 0.0) if start else 0.0
    usage = code_usage_fn(actor, cfg)
    steps_per_it = cfg.ppo.num_envs * cfg.ppo.rollout_len
    steps0 = _logged_env_steps(log, start, steps_per_it)
    t_start, t_last, it_last = time.perf_counter(), time.perf_counter(), start
    print(_banner(cfg, env.num_bins, len(meta.clip_names), start, out))
    for it in range(start, cfg.iterations):
        ts, m = iteration_fn(ts)
        done = it + 1
        out_of_time = time_limit is not None and time.perf_counter() - t_call > time_limit
        if done % cfg.log_every == 0 or done == cfg.iterations or done == start + 1 or out_of_time:
            m = jax.device_get(m)
            if usage is not None:
                m.update(jax.device_get(usage(ts.actor_params, ts.normalizer, ts.env_state.obs)))
            now = time.perf_counter()
            rate = (done - it_last) * steps_per_it / max(now - t_last, 1e-9)
            t_last, it_last = now, done
            row = {"iteration": done, "env_steps": steps0 + (done - start) * steps_per_it,
                   "wall_s": wall0 + now - t_start, "steps_per_s": rate,
                   **{k: v for k, v in m.items() if np.ndim(v) == 0}}
            log.write(row)
            if not quiet:
                print(_progress(row, done, cfg, start, steps_per_it, now - t_start), flush=True)
        if done % cfg.checkpoint_every == 0 or done == cfg.iterations or out_of_time:
            # the small portable files first (learner state, deploy file: seconds), the full state (with the
            # envs': 1.4 GB at 16,384 envs) last, so a call cut off while it writes still returns them
            save_learner(out, ts, conf, steps0 + (done - start) * steps_per_it, meta.clip_names)
            export(out, ts, cfg, meta)
            if checkpoint.latest_step(ckpt_dir) != done:
                checkpoint.save(ckpt_dir, done, ts, conf)
        if out_of_time:
            print(f"time limit {time_limit:.0f} s reached at iteration {done}: checkpoint and learner state "
                  f"written; continue with --resume {out} (same machine) or --continue {out}", flush=True)
            break
    runlog.plot_curves(out / "metrics.csv", out / "curves.png", "env_steps", CURVES,
                       f"tracker {cfg.preset}/{cfg.policy}")
    return ts


def _banner(cfg: TrackerConfig, num_bins: int, num_clips: int, start: int, out: pathlib.Path) -> str:
    """The run's first line: preset, sizes, iterations and every non-default recipe switch."""
    g, r = cfg.generator, cfg.env.reward
    return (f"tracker: preset={cfg.preset} policy={cfg.policy} envs={cfg.ppo.num_envs} impl={cfg.env.impl} "
            f"clips={num_clips} bins={num_bins} iterations {start}->{cfg.iterations} out={out}"
            + (f" generator={g.path} fraction={g.fraction}" + (f" gate={g.gate}" if g.gate else "")
               if g.enabled else "")
            + (f" joint_pos_reward={r.joint_pos},{r.joint_pos_sigma}" if r.joint_pos else "")
            + (f" solver={cfg.env.solver[0]},{cfg.env.solver[1]}" if cfg.env.solver else "")
            + (f" sampler_difficulty={cfg.sampler.difficulty}" if cfg.sampler.difficulty != "score" else "")
            + (f" tilt_termination=gravity_angle,{cfg.env.termination.tilt_angle:g}"
               if cfg.env.termination.tilt_test == "gravity_angle" else "")
            + (f" low_termination={cfg.env.termination.low_ref_z:g},{cfg.env.termination.low_ref_scale:g}"
               if cfg.env.termination.low_ref_z > 0 and cfg.env.termination.low_ref_scale > 1 else ""))


def _progress(row: dict, done: int, cfg: TrackerConfig, start: int, steps_per_it: int, elapsed: float) -> str:
    """The progress line of a logged iteration: steps done / total, rate, ETA, episode score and length."""
    extra = (f"score {row.get('episode/score', float('nan')):.3f} "
             f"len {row.get('episode/length', float('nan')):.1f} "
             f"reward {row.get('reward/mean_step', float('nan')):.3f}")
    return runlog.progress_line((done - start) * steps_per_it, (cfg.iterations - start) * steps_per_it,
                                row["steps_per_s"], elapsed, extra) + ("" if cfg.iterations - done else " done")


def _logged_env_steps(log: runlog.CsvLog, start: int, steps_per_it: int) -> int:
    """Env steps done before `start`: the last kept row's count (runs continued with another batch size
    keep an exact total), else start · steps_per_it."""
    rows = log.read() if start else {}
    if "env_steps" in rows and len(rows["env_steps"]) and rows["iteration"][-1] == start:
        return int(rows["env_steps"][-1])
    return start * steps_per_it


def parse(argv: list[str] | None = None) -> Args:
    """The flags of `python -m train.tracker` (train.tracker_args.parse, with this module's usage text)."""
    return tracker_args.parse(argv, __doc__)


def main(argv: list[str] | None = None) -> None:
    a = parse(argv)
    # a learner/checkpoint of another config, or damaged files: one line, not a traceback
    with cli.bad_input((tree_file.TreeFileError, checkpoint.CheckpointMismatchError)):
        train(a.cfg, a.out, resume=a.resume, overwrite=a.overwrite, time_limit=a.time_limit,
              continue_from=a.continue_from, grow=a.grow)


if __name__ == "__main__":
    sys.exit(cli.run(main))
