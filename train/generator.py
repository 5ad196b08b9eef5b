"""Offline training of the flow-matching trajectory generator: `python -m train.generator`.

    python -m train.generator                      # preset `small`, synthetic default corpus, ~2 min on CPU
    python -m train.generator --preset smoke --steps 200 --out runs/gen_smoke
    python -m train.generator --motions ../shared/motions/lafan1_g1 --preset gpu --out runs/gen_gpu
    python -m train.generator --resume runs/gen_smoke --steps 400   # continue (same config, more steps)

Writes into --out: config.json (resolved config), checkpoints/<step>/ (orbax: params, AdamW state,
normalization stats, RNG key, step), curves.csv + curves.png (train / validation loss; the same scalars as
TensorBoard events.out.tfevents.*.curves), and
generator.msgpack (params + stats + config for deployment, see heracles_jax.generator.io).
A resumed run restores the full state and retraces the uninterrupted run exactly (batches and noise are
drawn from fold_in(key, step)).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import os
import pathlib
import sys
import time
from collections.abc import Sequence
from typing import Any

import jax
import numpy as np

from heracles_jax import checkpoint as ckpt
from heracles_jax import cli, runlog
from heracles_jax.generator import dataset as ds
from heracles_jax.generator import flow
from heracles_jax.generator.config import PRESETS, GeneratorConfig
from heracles_jax.generator.io import save_generator
from heracles_jax.generator.transformer import param_count

CSV_FIELDS = ("step", "epoch", "train_loss", "val_loss", "lr", "samples_per_s", "elapsed_s")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m train.generator", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", choices=PRESETS, default="small", help="config preset (default: small)")
    p.add_argument("--state-dim", type=int, choices=(38, 35), default=38,
                   help="38 (with root position) or 35")
    p.add_argument("--motions", nargs="*", default=None,
                   help="motion files / folders / library caches (default: the synthetic default corpus)")
    p.add_argument("--no-warm-start", action="store_true", help="ablation: sample from pure noise at t = 1")
    p.add_argument("--no-inpaint", action="store_true", help="ablation: no first-token inpainting")
    p.add_argument("--no-noisy-state", action="store_true", help="ablation: no start-state noise (Eq. 20)")
    p.add_argument("--no-kin-weighting", action="store_true", help="ablation: uniform loss weights (Eq. 21)")
    p.add_argument("--cond-time", action="store_true",
                   help="extension (issue #12): the time to the target, log(l / H), joins the condition")
    p.add_argument("--max-segment-s", type=float, default=None,
                   help="longest segment l_max in seconds (Eq. 19; preset 2.0; 0.2 = H: target always at H)")
    p.add_argument("--epochs", type=float, default=None, help="training length in epochs (overrides preset)")
    p.add_argument("--steps", type=int, default=None, help="training length in steps (overrides epochs)")
    p.add_argument("--batch-size", type=int, default=None)
    p.add_argument("--lr", type=float, default=None)
    p.add_argument("--out", default=None, help="run folder (default: runs/generator_<preset>_<state-dim>)")
    p.add_argument("--resume", default=None, help="run folder to resume (its config.json is used)")
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--ckpt-every", type=int, default=None, help="checkpoint every N steps (0: only at the end)")
    p.add_argument("--log-every", type=int, default=None, help="log (and validate) every N steps")
    p.add_argument("--no-progress", action="store_true", help="no tqdm bar")
    return p


def resolve_config(args: argparse.Namespace) -> GeneratorConfig:
    """Preset + flags -> config (or the saved config of --resume, with --steps / --epochs overrides)."""
    if args.resume:
        path = pathlib.Path(args.resume) / "config.json"
        if not path.is_file():
            raise FileNotFoundError(f"--resume {args.resume}: no config.json (not a generator run folder)")
        cfg = GeneratorConfig.from_dict(json.loads(path.read_text()))
        t = cfg.train
        if args.steps is not None:
            t = dataclasses.replace(t, steps=args.steps)
        elif args.epochs is not None:
            t = dataclasses.replace(t, epochs=args.epochs, steps=0)
        return cfg.replace(train=t)
    cfg = GeneratorConfig.preset(args.preset, args.state_dim)
    d, t, s, mdl = cfg.data, cfg.train, cfg.sampler, cfg.model
    if args.cond_time:
        mdl = dataclasses.replace(mdl, cond_time=True)
    if args.max_segment_s is not None:
        d = dataclasses.replace(d, max_segment_s=args.max_segment_s)
    if args.no_noisy_state:
        d = dataclasses.replace(d, noisy_state=False)
    if args.no_kin_weighting:
        d = dataclasses.replace(d, kin_weighting=False)
    if args.no_warm_start:
        s = dataclasses.replace(s, warm_start=False)
    if args.no_inpaint:
        s = dataclasses.replace(s, inpaint=False)
    if args.steps is not None:
        t = dataclasses.replace(t, steps=args.steps)
    elif args.epochs is not None:
        t = dataclasses.replace(t, epochs=args.epochs, steps=0)
    if args.batch_size is not None:
        t = dataclasses.replace(t, batch_size=args.batch_size)
    if args.lr is not None:
        t = dataclasses.replace(t, lr=args.lr)
    if args.seed is not None:
        t = dataclasses.replace(t, seed=args.seed)
    if args.ckpt_every is not None:
        t = dataclasses.replace(t, ckpt_every=args.ckpt_every)
    if args.log_every is not None:
        t = dataclasses.replace(t, log_every=args.log_every)
    return cfg.replace(model=mdl, data=d, train=t, sampler=s)


def load_motions(sources: Sequence[str] | None, fps: float) -> ds.MotionArrays:
    """The motion corpus as MotionArrays: the synthetic default corpus, or files / folders / caches."""
    from heracles_jax import motion

    if sources:
        missing = [s for s in sources if not pathlib.Path(s).exists()]
        if missing:
            raise FileNotFoundError(f"--motions: not found: {', '.join(missing)}")
    lib, meta = motion.load_motions(list(sources) if sources else None)
    m = ds.MotionArrays.from_library(lib, meta)
    if abs(m.fps - fps) > 1e-6:
        raise ValueError(f"motion library is at {m.fps} Hz, the generator expects {fps} Hz")
    return m


def _read_rows(path: pathlib.Path, upto: int) -> list[dict[str, str]]:
    if not path.is_file():
        return []
    with path.open() as f:
        return [r for r in csv.DictReader(f) if int(r["step"]) <= upto]


def _write_rows(path: pathlib.Path, rows: list[dict[str, Any]]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=CSV_FIELDS)
        w.writeheader()
        w.writerows(rows)
    os.replace(tmp, path)


def plot_curves(rows: list[dict[str, Any]], path: pathlib.Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = [int(r["step"]) for r in rows]
    fig, ax = plt.subplots(figsize=(6, 4))
    for key, label in (("train_loss", "train"), ("val_loss", "validation")):
        ys = [float(r[key]) if r[key] not in ("", None) else np.nan for r in rows]
        if np.any(np.isfinite(ys)):
            ax.plot(steps, ys, label=label)
    ax.set_xlabel("step")
    ax.set_ylabel("flow-matching loss (Eq. 7, weighted)")
    ax.set_yscale("log")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _init_or_restore(cfg: GeneratorConfig, opt, stats, ckpt_dir: pathlib.Path, resume: bool, out):
    """A fresh train state, or (resume) the latest committed checkpoint's state and stats."""
    state = flow.init_train_state(cfg, opt, cfg.train.seed)
    if not resume:
        return state, stats
    if ckpt.latest_step(ckpt_dir) is None:
        raise FileNotFoundError(f"--resume {out}: no committed checkpoint in {ckpt_dir}")
    restored = ckpt.restore(ckpt_dir, {"train": state, "stats": stats}, config=cfg.to_dict(),
                            ignore_config_keys=("train",))
    return restored["train"], restored["stats"]


def _curve_row(cfg: GeneratorConfig, step: int, n: int, train_size: int, train_loss: float,
               val_loss: float | None, lr: float, dt: float, elapsed: float) -> dict[str, str]:
    """One curves.csv row (CSV_FIELDS) after a chunk of n steps that took dt seconds."""
    return dict(step=step, epoch=f"{step * cfg.train.batch_size / train_size:.3f}",
                train_loss=f"{train_loss:.6g}", val_loss=f"{val_loss:.6g}" if val_loss is not None else "",
                lr=f"{lr:.4g}", samples_per_s=f"{n * cfg.train.batch_size / dt:.1f}", elapsed_s=f"{elapsed:.1f}")


def _progress_bar(cfg: GeneratorConfig, total: int, initial: int, enabled: bool):
    if not enabled:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=initial, unit="step", dynamic_ncols=True, desc=f"generator[{cfg.name}]")


def run(cfg: GeneratorConfig, motion: ds.MotionArrays, out: str | os.PathLike, resume: bool = False,
        progress: bool = True, cache_dir: Any = None, stop_at: int | None = None) -> dict[str, Any]:
    """Train (or resume) into `out`; returns a summary dict. `stop_at` ends early at that step (tests)."""
    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.time()
    train, val, info = ds.build_dataset(motion, cfg, seed=cfg.train.seed, cache_dir=cache_dir,
                                        progress=progress)
    n_total = flow.total_steps(cfg.train, train.size)
    opt = flow.make_optimizer(cfg.train, n_total)
    ckpt_dir = out / "checkpoints"
    stats = ds.compute_stats(train, jax.random.PRNGKey(cfg.train.seed + 1), cfg)
    state, stats = _init_or_restore(cfg, opt, stats, ckpt_dir, resume, out)
    (out / "config.json").write_text(cfg.to_json())
    step = last_ckpt = int(state.step)
    rows = _read_rows(out / "curves.csv", step) if resume else []
    # TensorBoard beside curves.csv, same column names; a resumed run hides the steps after its checkpoint
    tb = runlog.TensorBoardLog(out, "curves", resume=resume, purge_step=step + 1 if resume else None)
    ev_val = flow.make_eval_loss(cfg, val.size, cfg.train.val_batches) if val is not None else None
    end = n_total if stop_at is None else min(n_total, stop_at)
    chunks: dict[int, Any] = {}
    bar = _progress_bar(cfg, n_total, step, progress)
    train_loss = float("nan")
    while step < end:
        n = min(cfg.train.log_every - step % cfg.train.log_every, end - step)
        if n not in chunks:
            chunks[n] = flow.make_train_chunk(cfg, opt, n, n_total)
        t0 = time.time()
        state, metrics = chunks[n](state, train, stats)
        train_loss = float(np.mean(np.asarray(metrics["loss"])))
        if not np.isfinite(train_loss):
            raise FloatingPointError(f"generator training diverged at step {step + n}: loss {train_loss}")
        dt = max(time.time() - t0, 1e-9)
        step += n
        val_loss = float(ev_val(state.params, val, stats)) if ev_val is not None else None
        rows.append(_curve_row(cfg, step, n, train.size, train_loss, val_loss, float(metrics["lr"]), dt,
                               time.time() - t_start))
        tb.write({k: float(v) for k, v in rows[-1].items() if v != ""}, step=step)
        if bar is not None:
            bar.update(n)
            bar.set_postfix(loss=f"{train_loss:.4f}", val=f"{val_loss if val_loss is not None else float('nan'):.4f}",
                            samples_s=f"{n * cfg.train.batch_size / dt:.0f}")
        if (cfg.train.ckpt_every and step - last_ckpt >= cfg.train.ckpt_every) or step == end:
            _write_rows(out / "curves.csv", rows)
            if step not in ckpt.all_steps(ckpt_dir):
                ckpt.save(ckpt_dir, step, {"train": state, "stats": stats}, cfg.to_dict())
            last_ckpt = step
    if bar is not None:
        bar.close()
    tb.close()
    return _finish(cfg, out, rows, state, stats, dict(step=step, total_steps=n_total, train_loss=train_loss,
                   num_train=info.num_train, num_val=info.num_val, train_clips=info.train_clips,
                   val_clips=info.val_clips, elapsed_s=time.time() - t_start))


def _finish(cfg: GeneratorConfig, out: pathlib.Path, rows: list, state, stats, summary: dict) -> dict[str, Any]:
    """curves.csv + curves.png + generator.msgpack; the summary dict `run` returns."""
    _write_rows(out / "curves.csv", rows)
    n_params = param_count(cfg)
    if rows:
        plot_curves(rows, out / "curves.png", f"generator {cfg.name} ({cfg.state_dim}-D, {n_params / 1e6:.2f} M)")
    save_generator(out / "generator.msgpack", state.params, stats, cfg)
    val_loss = float(rows[-1]["val_loss"]) if rows and rows[-1]["val_loss"] else float("nan")
    return dict(summary, val_loss=val_loss, params=n_params, out=str(out), state=state, stats=stats)


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from heracles_jax.robot import REPO_ROOT

    jax.config.update("jax_compilation_cache_dir", str(REPO_ROOT / ".cache" / "jax"))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    cfg = resolve_config(args)
    out = pathlib.Path(args.resume or args.out or f"runs/generator_{cfg.name}_{cfg.state_dim}")
    if not args.resume and ckpt.latest_step(out / "checkpoints") is not None:
        print(f"error: {out} already holds a run; use --resume {out} or another --out", file=sys.stderr)
        return 2
    sources = args.motions
    meta_path = out / "run.json"
    if args.resume and not sources and meta_path.is_file():
        sources = json.loads(meta_path.read_text()).get("motions")
    with cli.bad_input():
        motion = load_motions(sources, cfg.fps)
    out.mkdir(parents=True, exist_ok=True)
    meta_path.write_text(json.dumps({"motions": sources, "argv": list(argv or sys.argv[1:])}, indent=2))
    print(f"generator: preset {cfg.name}, {cfg.state_dim}-D state, {param_count(cfg):,} parameters, "
          f"{motion.num_clips} clips -> {out}")
    res = run(cfg, motion, out, resume=bool(args.resume), progress=not args.no_progress)
    print(f"done: step {res['step']}/{res['total_steps']}, train loss {res['train_loss']:.4f}, "
          f"val loss {res['val_loss']:.4f}, {res['num_train']} train / {res['num_val']} val tuples, "
          f"{res['elapsed_s']:.0f} s -> {out}")
    return 0


if __name__ == "__main__":
    sys.exit(cli.run(main))
