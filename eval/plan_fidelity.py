"""Plan-fidelity probe of the generator, open loop (no physics in the measures): `python -m eval.plan_fidelity`.

    python -m eval.plan_fidelity --generator checkpoints/generator --motions data_cache/test_real.npz \\
        --tracker checkpoints/tracker --out runs/plan_fidelity
    python -m eval.plan_fidelity --generator runs/gen --motions data_cache/test_real.npz \\
        --sampler noise_scale=0 --starts-cache runs/offref_states.npz

Measures (issue #12; measure definitions in eval.fidelity_core), all 29-joint L2 in rad:
  on-reference   start = the reference frame t exactly, target = the reference at t + lookahead (H by
                 default, as eval.heracles): plan error vs the true reference at frames 2 / 5 / 10, ratio
                 plan / hold-still (keep the start pose) at frame H and over the window (frames 1..H),
                 root orientation error, implied joint velocities vs the reference's; per category;
  window-level   sample spread (two seeds, same state), replan jump (plan at t vs plan at t + 2 on their
                 common frames; 'ref': the second plan starts on the reference at t + 2, 'follow': at the
                 first plan's frame 2, i.e. as if the tracker followed it exactly);
  off-reference  start states the tracker really visits: CPU MuJoCo rollouts of --tracker under pushes,
                 the state some steps after each push and during falls (cached in --starts-cache), and
                 Gaussian joint noise (--sigma); error to the reference at frame 0 vs frame H (head-back
                 < 1: the plan heads back), spread, replan jump (rollout: plan from the state at t vs from
                 the state at t + 2), feasibility (joint range, joint speed / motor velocity limit, root
                 height).
Writes results.md and results.json into --out. `check` tests results against thresholds (on-reference
ratio at the horizon <= 0.15 by default). `eval_section` is the compact version `make eval` appends to its
report for every method with a generator.
"""

from __future__ import annotations

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import pathlib  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable, Sequence  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402

from eval import fidelity_core as fc  # noqa: E402

FRAMES = (2, 5, 10)
THRESHOLDS: dict[str, float] = {"on_ref.all.ratio": 0.15}


def _block(planner: Callable, s0: fc.Starts, s2: fc.Starts, seed: int, fps: float, lim: fc.Limits,
           jump: bool = True, follow: bool = True) -> dict[str, Any]:
    """Summary, spread, replan jumps and feasibility of one set of problems. s2: the same problems two
    frames later (target t + 2 + lookahead); 'jump' plans from s2's own states, 'jump_follow' from the
    first plan's frame 2."""
    plan = planner(s0, seed)
    ps = fc.per_start(s0, plan, fps)
    out: dict[str, Any] = dict(by_category=fc.by_category(ps, s0.category, FRAMES),
                               spread=fc.spread(planner, s0, seed), feasibility=fc.feasibility(plan, fps, lim))
    if jump:
        out["jump"] = fc.replan_jump(plan, planner(s2, seed))
    if follow:
        s2f = dataclasses.replace(s2, state=fc.plan_frame_state(plan, 2))
        out["jump_follow"] = fc.replan_jump(plan, planner(s2f, seed))
    return out


def probe(planner: Callable, clips: Sequence[Any], horizon: int, fps: float = 50.0,
          lookahead: int | None = None, per_clip: int = 64, seed: int = 0, sigmas: Sequence[float] = (0.3,),
          rollout: dict[str, np.ndarray] | None = None, lim: fc.Limits | None = None) -> dict[str, Any]:
    """All measures of `planner` on `clips` (ClipRef). `rollout`: states from `collect_rollout_states`."""
    lim = fc.Limits.g1() if lim is None else lim
    la = horizon if lookahead is None else int(lookahead)
    rng = np.random.default_rng(seed)
    s0 = fc.sample_on_ref(clips, horizon, la, per_clip, rng, margin=2)
    s2 = fc.make_starts(clips, s0.clip, s0.t + 2, horizon, la)
    res: dict[str, Any] = dict(horizon=horizon, lookahead=la, seed=seed, frames=list(FRAMES))
    on = _block(planner, s0, s2, seed, fps, lim)
    res["on_ref"] = on.pop("by_category")
    res["window"] = on
    res["reference_feasibility"] = fc.feasibility(s0.ref_state(), fps, lim)
    off: dict[str, Any] = {}
    for sg in sigmas:
        sn = fc.perturb_joints(s0, float(sg), np.random.default_rng(seed + 1))
        b = _block(planner, sn, s2, seed, fps, lim, jump=False)
        off[f"gauss {sg:g} rad"] = dict(b, summary=b.pop("by_category")["all"])
    if rollout is not None:
        for kind in sorted(set(rollout["kind"].tolist())):
            m = rollout["kind"] == kind
            a, c = _rollout_starts(clips, rollout, m, horizon, la)
            b = _block(planner, a, c, seed, fps, lim, follow=False)  # jump: rollout state at t + 2
            off[f"rollout {kind}"] = dict(b, summary=b.pop("by_category")["all"])
    res["off_ref"] = off
    return res


def _rollout_starts(clips, r, m, horizon, la) -> tuple[fc.Starts, fc.Starts]:
    out = []
    for k in ("qpos0", "qpos2"):
        q = r[k][m]
        state = dict(root_pos=q[:, :3], root_quat=q[:, 3:7], joint_pos=q[:, 7:])
        out.append(fc.make_starts(clips, r["clip"][m], r["t"][m] + (2 if k == "qpos2" else 0), horizon, la,
                                  state))
    return out[0], out[1]


# ----------------------------------------------------------------------------------------------------------
# pass / fail


def lookup(res: dict, path: str) -> Any:
    for k in path.split("."):
        res = res[k]
    return res


def check(res: dict, thresholds: dict[str, float] | None = None) -> tuple[bool, list[str]]:
    """(all passed, one line per threshold): each `path <= limit` (path: dotted keys into `probe`'s
    result, e.g. 'on_ref.all.ratio'). NaN fails."""
    lines, ok = [], True
    for path, limit in (THRESHOLDS if thresholds is None else thresholds).items():
        v = float(lookup(res, path))
        good = bool(v <= limit)
        ok &= good
        lines.append(f"{'PASS' if good else 'FAIL'} {path} = {v:.3f} (<= {limit:g})")
    return ok, lines


# ----------------------------------------------------------------------------------------------------------
# markdown


def _f(x: Any, nd: int = 3) -> str:
    return "-" if x is None or (isinstance(x, float) and not np.isfinite(x)) else f"{x:.{nd}f}"


def markdown(res: dict, title: str = "Plan fidelity") -> str:
    h = res["horizon"]
    fr = [j for j in res["frames"] if j <= h]
    lines = [f"## {title}\n", f"Horizon H = {h} frames, target = reference at t + {res['lookahead']}; "
             "29-joint L2 (rad); ratio = plan error / hold-still error (ratio of means).\n",
             "### On the reference\n",
             "| category | starts | " + " | ".join(f"err@{j}" for j in fr) + f" | hold@{h} | ratio@{h} | "
             "window ratio | root ori (rad) | vel diff (rad/s) |", "|---" * (len(fr) + 7) + "|"]
    for c, s in res["on_ref"].items():
        lines.append(f"| {c} | {s['n']} | " + " | ".join(_f(s[f'err{j}']) for j in fr) +
                     f" | {_f(s[f'hold{h}'])} | {_f(s['ratio'])} | {_f(s['window_ratio'])} | {_f(s['ori'])} |"
                     f" {_f(s['vel_diff'])} |")
    w = res["window"]
    lines += ["\n### Window level (on the reference)\n",
              "| sample spread | replan jump (ref start) | replan jump (follow) | vel diff (rad/s) |",
              "|---|---|---|---|",
              f"| {_f(w['spread'])} | {_f(w.get('jump'))} | {_f(w.get('jump_follow'))} | "
              f"{_f(res['on_ref']['all']['vel_diff'])} |"]
    lines += ["\n### Off the reference\n",
              f"| start states | starts | err@0 | err@{h} | hold@{h} | head-back (err@{h} / err@0) | "
              "spread | replan jump | vel diff | joints outside range | max speed / limit | root height (m) |",
              "|---" * 12 + "|"]
    for name, b in res["off_ref"].items():
        s, fe = b["summary"], b["feasibility"]
        jump = b.get("jump", b.get("jump_follow"))
        lines.append(f"| {name} | {s['n']} | {_f(s['err0'])} | {_f(s[f'err{h}'])} | {_f(s[f'hold{h}'])} | "
                     f"{_f(s['head_back'])} | {_f(b['spread'])} | {_f(jump)} | {_f(s['vel_diff'])} | "
                     f"{100 * fe['outside_joint']:.2f} % | {_f(fe['speed_ratio_max'], 2)} | "
                     f"{fe['height_min']:.2f} .. {fe['height_max']:.2f} |")
    lines += ["\n### Feasibility (frames 1..H)\n",
              "| plans | joints outside range | frames with a joint outside | max speed / limit | "
              "speeds over limit | root height (m) | height outside bound |", "|---" * 7 + "|"]
    rows = [("on-reference plans", res["window"]["feasibility"]), ("the reference itself",
                                                                    res["reference_feasibility"])]
    rows += [(f"{k} plans", b["feasibility"]) for k, b in res["off_ref"].items()]
    for name, fe in rows:
        lines.append(f"| {name} | {100 * fe['outside_joint']:.2f} % | {100 * fe['frames_outside']:.1f} % | "
                     f"{_f(fe['speed_ratio_max'], 2)} | {100 * fe['over_speed']:.2f} % | "
                     f"{fe['height_min']:.2f} .. {fe['height_max']:.2f} | {100 * fe['height_outside']:.1f} % |")
    if "check" in res:
        lines += ["\n### Check\n"] + [f"- {x}" for x in res["check"]["lines"]]
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------------------------------------
# make eval hook


def eval_section(methods: Sequence[Any], clips: Sequence[Any], seed: int = 0, per_clip: int = 16,
                 log: Callable = print) -> str:
    """Markdown 'Plan fidelity' section for `eval.sim2sim`: one row per method with a generator
    (on-reference and Gaussian off-reference measures; the CLI adds rollout states). '' if none."""
    from eval import policy

    rows, seen = [], set()
    if not any(c.length > 12 + 2 for c in clips):  # no clip longer than a horizon: nothing to probe
        return ""
    for m in methods:
        over, la = m.sampler_overrides(), m.option("lookahead")
        key = (m.generator, tuple(sorted(over.items())), la)
        if not m.generator or key in seen:  # e.g. a gated row: the same generator and sampler, probed once
            continue
        seen.add(key)
        t0 = time.perf_counter()
        gen = policy.load_generator(m.generator, over)
        res = probe(fc.GeneratorPlanner(gen), clips, gen.cfg.horizon_frames, gen.cfg.fps, la, per_clip, seed)
        ok, _ = check(res)
        a, w, g = res["on_ref"]["all"], res["window"], res["off_ref"]["gauss 0.3 rad"]["summary"]
        h = res["horizon"]
        rows.append(f"| {m.name} | " + " / ".join(_f(a.get(f"err{j}"), 2) for j in FRAMES if j <= h) +
                    f" | {_f(a['ratio'])} | {_f(a['window_ratio'])} | {_f(a['ori'])} | {_f(w['spread'])} | "
                    f"{_f(w['jump'])} | {_f(a['vel_diff'], 2)} | {_f(g['err0'], 2)} → {_f(g[f'err{h}'], 2)} | "
                    f"{'pass' if ok else 'FAIL'} |")
        log(f"plan fidelity of {m.name}: ratio {a['ratio']:.3f} ({time.perf_counter() - t0:.0f} s)")
    if not rows:
        return ""
    head = ("### Plan fidelity (open loop, no physics)\n\nStart exactly on the reference at t, target = "
            "reference at t + lookahead; 29-joint L2 (rad), ratio = plan / hold-still at the horizon "
            f"(pass: <= {THRESHOLDS['on_ref.all.ratio']}); off-ref: joints + N(0, 0.3 rad). Full probe: "
            "`python -m eval.plan_fidelity`.\n\n"
            "| Method | err @2 / 5 / 10 | ratio | window ratio | root ori | spread | replan jump | "
            "vel diff (rad/s) | off-ref err @0 → @H | check |\n" + "|---" * 10 + "|\n")
    return head + "\n".join(rows) + "\n"


# ----------------------------------------------------------------------------------------------------------
# CLI


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m eval.plan_fidelity", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    p.add_argument("--generator", required=True, help="generator run folder or generator.msgpack")
    p.add_argument("--motions", nargs="*", default=None, help="motion files or a library cache "
                   "(default: the synthetic corpus)")
    p.add_argument("--tracker", default=None, help="tracker for the off-reference rollout states")
    p.add_argument("--out", default="runs/plan_fidelity")
    p.add_argument("--max-starts", type=int, default=64, help="on-reference starts per clip")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--lookahead", type=int, default=None, help="target frame offset (default: H)")
    p.add_argument("--sigma", nargs="*", type=float, default=[0.3], help="Gaussian joint noise (rad)")
    p.add_argument("--sampler", nargs="*", default=[], metavar="KEY=VALUE",
                   help="sampler overrides, e.g. noise_scale=0 fixed_noise=1 t_start=0.8 steps=10")
    p.add_argument("--starts-cache", default=None, help="npz of rollout states: read if present, else "
                   "written (default: <out>/rollout_states.npz)")
    p.add_argument("--rollout-windows", type=int, default=2, help="rollout windows per clip")
    p.add_argument("--rollout-seconds", type=float, default=8.0)
    p.add_argument("--push", type=float, default=1.0, help="push size (m/s) of the rollouts")
    p.add_argument("--push-interval", type=float, default=1.0)
    p.add_argument("--max-threshold", nargs="*", default=[], metavar="PATH=LIMIT",
                   help="extra/other thresholds for the check (default on_ref.all.ratio=0.15)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from eval import policy
    from eval.plan_states import collect_rollout_states, load_or_collect
    from eval.sets import clip_refs
    from heracles_jax.motion import load_motions

    over = {}
    for kv in args.sampler:
        k, _, v = kv.partition("=")
        if k not in policy.SAMPLER_KEYS:
            raise SystemExit(f"error: unknown sampler key {k!r} (known: {policy.SAMPLER_KEYS})")
        val = policy._value(v)
        over[k] = bool(val) if k in ("warm_start", "inpaint", "fixed_noise") else val
    gen = policy.load_generator(args.generator, over)
    lib, meta = load_motions(list(args.motions) if args.motions else None)
    clips = clip_refs(lib, meta)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rollout = None
    if args.tracker or args.starts_cache:
        cache = pathlib.Path(args.starts_cache) if args.starts_cache else out / "rollout_states.npz"
        rollout = load_or_collect(cache, clips, lambda: collect_rollout_states(
            args.tracker, clips, args.rollout_windows, args.rollout_seconds, args.push, args.push_interval,
            seed=args.seed))
    t0 = time.perf_counter()
    res = probe(fc.GeneratorPlanner(gen), clips, gen.cfg.horizon_frames, gen.cfg.fps, args.lookahead,
                args.max_starts, args.seed, args.sigma, rollout)
    thr = dict(THRESHOLDS)
    thr.update({k: float(v) for k, _, v in (t.partition("=") for t in args.max_threshold)})
    ok, lines = check(res, thr)
    res.update(check=dict(passed=ok, lines=lines), generator=str(args.generator), sampler=over,
               motions=args.motions, probe_s=time.perf_counter() - t0,
               config=dict(model=dataclasses.asdict(gen.cfg.model), sampler=dataclasses.asdict(gen.cfg.sampler)))
    md = markdown(res, f"Plan fidelity of {args.generator}")
    (out / "results.md").write_text(md)
    (out / "results.json").write_text(json.dumps(res, indent=2, default=float))
    print(md)
    print(f"wrote {out / 'results.md'}, {out / 'results.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
