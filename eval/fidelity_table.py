"""Hypotheses table: the plan-fidelity probe of several generators / sampler settings on the same starts,
one row each (issue #12): `python -m eval.fidelity_table`.

    python -m eval.fidelity_table --motions data_cache/test_real.npz --starts-cache runs/offref_states.npz \\
        --tracker checkpoints/tracker --row shipped=checkpoints/generator \\
        --row "shipped, eps=0=checkpoints/generator@noise_scale=0" --out runs/fidelity_table

Rows: NAME=GENERATOR[@key=value,...] (sampler overrides as in eval.policy). Rollout states come from
--starts-cache (collected with --tracker when absent, see eval.plan_states). Writes table.md and
table.json (every row's full probe result) into --out.
"""

from __future__ import annotations

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import argparse  # noqa: E402
import json  # noqa: E402
import pathlib  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from collections.abc import Sequence  # noqa: E402

from eval import fidelity_core as fc  # noqa: E402
from eval import plan_fidelity as pf  # noqa: E402

HEAD = ("| variant | on-ref err @2 / 5 / 10 | ratio@10 | window ratio | root ori | spread | replan jump "
        "ref / follow | vel diff (rad/s) | off-ref err @0 → @10: gauss 0.3 / push / fall | "
        "joints outside range: on-ref / push / fall | max speed / limit | root height (m) |")


def parse_row(text: str) -> tuple[str, str, dict]:
    head, _, opts = text.partition("@")
    name, _, gen = head.rpartition("=")  # the name may contain '=' (e.g. "eps=0"), the path may not
    from eval import policy

    over = {}
    for kv in filter(None, opts.split(",")):
        k, _, v = kv.partition("=")
        if k not in policy.SAMPLER_KEYS:
            raise SystemExit(f"error: row {name!r}: unknown sampler key {k!r}")
        val = policy._value(v)
        over[k] = bool(val) if k in ("warm_start", "inpaint", "fixed_noise") else val
    if not name or not gen:
        raise SystemExit(f"error: row {text!r} is not NAME=GENERATOR[@k=v,...]")
    return name, gen, over


def _hb(b: dict | None) -> str:
    if b is None:
        return "-"
    s = b["summary"]
    return f"{s['err0']:.2f} → {s['err10']:.2f}"


def row_md(name: str, r: dict) -> str:
    a, w, off = r["on_ref"]["all"], r["window"], r["off_ref"]
    push, fall = off.get("rollout push"), off.get("rollout fall")
    pct = lambda b: "-" if b is None else f"{100 * b['feasibility']['outside_joint']:.1f}"  # noqa: E731
    fe = w["feasibility"]
    sp = max([fe["speed_ratio_max"]] + [b["feasibility"]["speed_ratio_max"] for b in (push, fall) if b])
    zs = [fe] + [b["feasibility"] for b in (push, fall) if b]
    return (f"| {name} | {a['err2']:.2f} / {a['err5']:.2f} / {a['err10']:.2f} | {a['ratio']:.3f} | "
            f"{a['window_ratio']:.3f} | {a['ori']:.3f} | {w['spread']:.3f} | {w['jump']:.3f} / "
            f"{w['jump_follow']:.3f} | {a['vel_diff']:.2f} | {_hb(off.get('gauss 0.3 rad'))} / {_hb(push)} / "
            f"{_hb(fall)} | {pct(r['window'])} / {pct(push)} / {pct(fall)} % | {sp:.2f} | "
            f"{min(z['height_min'] for z in zs):.2f} .. {max(z['height_max'] for z in zs):.2f} |")


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m eval.fidelity_table", description=__doc__.split("\n\n")[0])
    p.add_argument("--row", action="append", required=True, metavar="NAME=GEN[@k=v,...]")
    p.add_argument("--motions", nargs="*", default=None)
    p.add_argument("--tracker", default=None)
    p.add_argument("--starts-cache", default=None)
    p.add_argument("--max-starts", type=int, default=64)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="runs/fidelity_table")
    args = p.parse_args(argv)
    from eval import policy
    from eval.plan_states import collect_rollout_states, load_or_collect
    from eval.sets import clip_refs
    from heracles_jax.motion import load_motions

    lib, meta = load_motions(list(args.motions) if args.motions else None)
    clips = clip_refs(lib, meta)
    rollout = None
    if args.starts_cache:
        rollout = load_or_collect(args.starts_cache, clips, lambda: collect_rollout_states(
            args.tracker, clips, seed=args.seed))
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    lines, full = [HEAD, "|---" * 13 + "|"], {}
    for text in args.row:
        name, gen_path, over = parse_row(text)
        t0 = time.perf_counter()
        gen = policy.load_generator(gen_path, over)
        r = pf.probe(fc.GeneratorPlanner(gen), clips, gen.cfg.horizon_frames, gen.cfg.fps,
                     per_clip=args.max_starts, seed=args.seed, rollout=rollout)
        full[name] = dict(r, generator=gen_path, sampler=over)
        lines.append(row_md(name, r))
        print(lines[-1], f"({time.perf_counter() - t0:.0f} s)", flush=True)
        (out / "table.md").write_text("\n".join(lines) + "\n")
        (out / "table.json").write_text(json.dumps(full, indent=2, default=float))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
