"""`make bench`: throughput of raw MJX physics, the tracking env, PPO training (with its phase split) and
the generator, one JSON line per configuration. Ratios are to raw `mjx.step` on the same model, batch and
impl, measured in the same process; the training line also gives its ratio to the env alone.

  python -m train.bench                                               # CPU defaults (small batch)
  python -m train.bench --envs 16384 --impl warp --what raw env train  # the GPU table
  python -m train.bench --envs 16384 --impl warp --what train --dtype float32 bfloat16
  python -m train.bench --envs 16384 --impl warp --what train --ppo-schedule preset 2,4   # a faster update
  python -m train.bench --envs 16384 --impl warp --what train --policy ifsq mlp transformer  # Tab. 4 policies

Training phases (`phase_s`, seconds per iteration, each a separately jitted program timed to completion):
rollout (rollout_len env steps with policy and value inference), advantages (GAE, advantage and observation
normalization), sgd (the rest of the update: num_epochs × num_minibatches steps, normalizer and sampler
updates, metrics; = update − advantages), logging (the host copy of the metrics and the iFSQ code
statistics, as `train.tracker` does every log_every iterations, per iteration at log_every = 10). The
fused iteration that training runs is timed on its own (`iteration_s`); env_steps_per_s comes from it.
The update's arithmetic is XLA's cost analysis of one compiled SGD step (`sgd_flops_per_sample_step`,
`sgd_flops_per_iteration`, per device) and `sgd_tflops_per_s` the rate the timed sgd phase reached: compare
it with the card's dense peak (TF32 / bf16) to see how much faster the update can get without doing less.
`--profile DIR` traces three runs of the update phase with `jax.profiler` into DIR (one folder per training
line) and adds `sgd_profile` (device span, kernel time, idle share, time per kernel category: matmul, fusion,
copy) from `train.profile_summary`, which also writes DIR/.../profile_summary.json with the top kernels.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import json
import pathlib
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any

import jax
import numpy as np

from heracles_jax import bench as raw_bench
from heracles_jax import cli, sim
from train import profile_summary, tracker, tracker_args
from train.tracker_policies import POLICIES


def _best(fn: Callable[[], Any], repeats: int) -> float:
    """Best wall time of `repeats` calls of fn (each blocked to completion); the first call compiles."""
    jax.block_until_ready(fn())
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t0)
    return best


def train_config(num_envs: int, impl: str, preset: str, dtype: str, motions: Sequence[str] = (),
                 encoder_precision: str = "default",
                 schedule: tuple[int, int] | None = None, policy: str = "ifsq",
                 grad_chunks: int = 1) -> tracker.TrackerConfig:
    """The preset's tracker config of `policy` (train.tracker --policy) at this batch, impl and dtype ("preset":
    the preset's own);
    `schedule` = (epochs, minibatches) replaces the preset's PPO schedule (train.tracker --ppo-schedule),
    `grad_chunks` its micro-batches (--grad-chunks)."""
    cfg = tracker.TrackerConfig.preset_config(preset, policy)
    net = dataclasses.replace(cfg.net, dtype=cfg.net.dtype if dtype == "preset" else dtype,
                              encoder_precision=encoder_precision)
    ppo = dataclasses.replace(cfg.ppo, num_envs=num_envs, grad_chunks=grad_chunks)
    if schedule is not None:
        ppo = dataclasses.replace(ppo, num_epochs=schedule[0], num_minibatches=schedule[1])
    return dataclasses.replace(cfg, motions=tuple(motions), ppo=ppo, env=dataclasses.replace(cfg.env, impl=impl),
                               net=net)


def parse_schedule(text: str) -> tuple[int, int] | None:
    """--ppo-schedule's 'EPOCHS,MINIBATCHES' (or 'preset': the preset's own) as a tuple."""
    if text == "preset":
        return None
    try:
        return tracker_args.parse_ppo_schedule(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"{text!r}: {e} (expected EPOCHS,MINIBATCHES, e.g. 2,4, "
                                         "or 'preset')") from None


def parse_warp_option(text: str) -> tuple[str, bool | int | float]:
    """--warp-options' NAME=VALUE (VALUE a Python literal: True, False, a number) as a pair."""
    name, sep, value = text.partition("=")
    try:
        parsed = ast.literal_eval(value)
    except (ValueError, SyntaxError):
        parsed = None
    if not sep or not name or not isinstance(parsed, (bool, int, float)):
        raise argparse.ArgumentTypeError(f"{text!r}: expected NAME=VALUE with VALUE True, False or a number, "
                                         "e.g. run_qacc_smooth=False")
    return name, parsed


def _raw_lines(n: int, impl: str, a: argparse.Namespace, device: str) -> dict:
    """The raw line, then one per --graph-modes entry and one with --warp-options (each with its ratio to the
    default and, for the options, how far the envs' final qpos moved from the default run's); the raw line."""
    opts = dict(a.warp_options) if impl == "warp" else {}
    raw, q_default = raw_bench.raw_run(n, impl, a.steps, a.dr)
    print(json.dumps({**raw, "device": device}), flush=True)
    for gm in a.graph_modes if impl == "warp" else []:
        r = raw_bench.bench_raw(n, impl, a.steps, a.dr, graph_mode=gm)
        r["ratio_to_default_mode"] = r["control_steps_per_s"] / raw["control_steps_per_s"]
        print(json.dumps({**r, "device": device}), flush=True)
    if opts:
        r, q = raw_bench.raw_run(n, impl, a.steps, a.dr, warp_options=opts)
        r["ratio_to_default_options"] = r["control_steps_per_s"] / raw["control_steps_per_s"]
        r["max_abs_dqpos_vs_default"] = float(np.max(np.abs(q - q_default)))
        print(json.dumps({**r, "device": device}), flush=True)
    return raw


def bench_train(num_envs: int, impl: str, preset: str = "gpu", dtype: str = "preset", iterations: int = 5,
                motions: Sequence[str] = (), log_every: int = 10, phases: bool = True,
                encoder_precision: str = "default", init_policy: str | None = None,
                profile: str | None = None, schedule: tuple[int, int] | None = None,
                policy: str = "ifsq", grad_chunks: int = 1) -> dict:
    """Env steps/s of the fused PPO iteration and the seconds of each phase (module docstring).
    `init_policy` (a run folder with policy.msgpack) starts from a trained actor, where the first-minibatch
    KL (rollout vs update forward pass of the same params) is worth reading."""
    cfg = train_config(num_envs, impl, preset, dtype, motions, encoder_precision, schedule, policy, grad_chunks)
    dtype = cfg.net.dtype
    env, _, init_fn, iteration_fn, actor, _, *phase_fns = tracker.build(cfg, phases=phases)
    usage = tracker.code_usage_fn(actor, cfg)
    if init_policy:
        ts0, _ = tracker.warm_start_from_policy(cfg, init_fn, pathlib.Path(init_policy))
    else:
        ts0 = init_fn(jax.random.PRNGKey(0))
    state = {"ts": ts0}

    def fused():
        state["ts"], m = iteration_fn(state["ts"])
        return m

    t0 = time.perf_counter()
    jax.block_until_ready(fused())
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(iterations):
        m = fused()
    jax.block_until_ready(m)
    iteration_s = (time.perf_counter() - t0) / iterations
    ts = state["ts"]
    phase_s = _phase_seconds(phase_fns[0], ts, m, usage, log_every) if phases else {}
    sgd = _sgd_roofline(phase_fns[0]["sgd_cost"](ts), phase_s.get("sgd")) if phases else {}
    if profile and phases:
        sub = profile_name(cfg, dtype, encoder_precision)
        sgd["sgd_profile"] = _profile_update(phase_fns[0], ts, pathlib.Path(profile) / sub)
    steps = cfg.ppo.num_envs * cfg.ppo.rollout_len
    return dict(what="train", impl=impl, envs=num_envs, preset=preset, policy=policy, dtype=dtype,
                encoder_precision=encoder_precision, init_policy=init_policy,
                kl_first_minibatch=float(m["kl/first_minibatch"]), kl=float(m["kl"]),
                clip_fraction_first_minibatch=float(m["clip_fraction/first_minibatch"]),
                rollout_len=cfg.ppo.rollout_len, epochs=cfg.ppo.num_epochs, minibatches=cfg.ppo.num_minibatches,
                grad_chunks=grad_chunks,
                env_steps_per_s=steps / iteration_s, iteration_s=iteration_s, compile_s=compile_s,
                phase_s=phase_s, phase_fraction={k: v / sum(phase_s.values()) for k, v in phase_s.items()},
                **sgd,
                nonfinite=float(m["env/nonfinite"]))


def profile_name(cfg: tracker.TrackerConfig, dtype: str, encoder_precision: str) -> str:
    """The --profile subfolder of one training line: dtype, encoder precision, PPO schedule, micro-batches."""
    tag = "" if cfg.policy == "ifsq" else f"{cfg.policy}_"
    chunks = "" if cfg.ppo.grad_chunks == 1 else f"k{cfg.ppo.grad_chunks}"
    return f"{tag}{dtype}_{encoder_precision}_e{cfg.ppo.num_epochs}m{cfg.ppo.num_minibatches}{chunks}"


def _sgd_roofline(cost: dict, sgd_s: float | None) -> dict:
    """The update's arithmetic (XLA's count of one SGD step, ppo phases' 'sgd_cost') per sample and per
    iteration, and the rate the timed sgd phase achieved: how far it is from the card's peak."""
    per_iter = cost["flops"] * cost["steps_per_iteration"]
    out = {"sgd_flops_per_sample_step": cost["flops"] / cost["samples"], "sgd_flops_per_iteration": per_iter,
           "sgd_bytes_per_sample_step": cost["bytes_accessed"] / cost["samples"],
           "sgd_flops_source": cost.get("flops_source", "lowered")}
    if sgd_s:
        out["sgd_tflops_per_s"] = per_iter / sgd_s / 1e12
    return out


def _phase_seconds(phases: dict, ts: Any, m: dict, usage: Callable | None, log_every: int) -> dict[str, float]:
    """Seconds per iteration of rollout, advantages, the rest of the update, and host logging."""
    ts_b, traj, boot = phases["rollout"](ts)
    roll_s = _best(lambda: phases["rollout"](ts), 2)
    adv_s = _best(lambda: phases["advantages"](ts_b, traj, boot), 2)
    upd_s = _best(lambda: phases["update"](ts_b, traj, boot), 2)

    def host_log():
        out = jax.device_get(m)
        if usage is not None:
            out.update(jax.device_get(usage(ts.actor_params, ts.normalizer, ts.env_state.obs)))
        return out

    return {"rollout": roll_s, "advantages": adv_s, "sgd": upd_s - adv_s, "logging": _best(host_log, 2) / log_every}


def _profile_update(phases: dict, ts: Any, out: pathlib.Path, calls: int = 3) -> dict:
    """Trace `calls` runs of the update phase (compiled and warm already) into out; the kernel summary."""
    ts_b, traj, boot = phases["rollout"](ts)
    jax.block_until_ready(phases["update"](ts_b, traj, boot))
    with jax.profiler.trace(str(out)):
        for _ in range(calls):
            jax.block_until_ready(phases["update"](ts_b, traj, boot))
    summary = profile_summary.summarize(profile_summary.device_events(profile_summary.load_trace(out)), calls)
    (out / "profile_summary.json").write_text(json.dumps(summary, indent=1))
    return {k: summary[k] for k in ("span_s", "busy_s", "idle_fraction", "kernels_per_call", "categories")}


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--envs", type=int, nargs="+", default=[64])
    p.add_argument("--impl", nargs="+", default=["jax"], choices=["jax", "warp"])
    p.add_argument("--steps", type=int, default=10, help="control steps per timed raw/env call")
    p.add_argument("--what", nargs="+", default=["raw", "env"], choices=["raw", "env", "train", "generator"])
    p.add_argument("--dr", action="store_true", help="randomize friction and CoM in the raw benchmark")
    p.add_argument("--preset", default=None, choices=["smoke", "gpu", "paper"],
                   help="tracker preset of the training line (default: gpu, smoke on the CPU)")
    p.add_argument("--dtype", nargs="+", default=["preset"], choices=["preset", "float32", "bfloat16"],
                   help="matmul dtype(s) of the training line (default: the preset's, bf16 heads for gpu iFSQ)")
    p.add_argument("--iterations", type=int, default=5, help="timed PPO iterations")
    p.add_argument("--no-phases", action="store_true", help="time the fused iteration only (3 fewer compiles)")
    p.add_argument("--ppo-schedule", nargs="+", type=parse_schedule, default=[None], metavar="E,M",
                   help="PPO schedules of the training line: EPOCHS,MINIBATCHES or 'preset' (default)")
    p.add_argument("--grad-chunks", nargs="+", type=int, default=[1], metavar="K",
                   help="micro-batches per minibatch of the training line (train.tracker --grad-chunks)")
    p.add_argument("--encoder-precision", nargs="+", default=["default"], choices=["highest", "default"])
    p.add_argument("--policy", nargs="+", default=["ifsq"], choices=list(POLICIES),
                   help="training lines of these tracker policies (train.tracker --policy; Tab. 4)")
    p.add_argument("--init-policy", default=None, metavar="DIR", help="start from DIR/policy.msgpack")
    p.add_argument("--profile", default=None, metavar="DIR", help="trace the update phase into DIR (docstring)")
    p.add_argument("--motions", nargs="*", default=(), help="motion cache of the training line (default synthetic)")
    p.add_argument("--generator-batch", type=int, default=256, help="batch of the batched-replan benchmark")
    p.add_argument("--graph-modes", nargs="+", default=[], choices=sim.GRAPH_MODES,
                   help="warp only: also the raw line under each of these CUDA-graph capture modes (ratio to mjx's "
                        "default mode; WARP_STAGED captures once for every call)")
    p.add_argument("--warp-options", nargs="+", type=parse_warp_option, default=[], metavar="NAME=VALUE",
                   help="warp only: also the raw line with these MJX-warp options set (sim.put_model), e.g. "
                        "run_qacc_smooth=False of mujoco-mjx 4.1, with its ratio to the default and its physics "
                        "drift from the default run")
    a = p.parse_args(argv)
    for flag, val in (("--graph-modes", a.graph_modes), ("--warp-options", a.warp_options)):
        if val and ("warp" not in a.impl or "raw" not in a.what):
            p.error(f"{flag} needs --impl warp and --what raw")
    device = jax.devices()[0].device_kind
    preset = a.preset or ("smoke" if device == "cpu" else "gpu")
    for impl in a.impl:
        for n in a.envs:
            raw, env_rate = None, None
            if "raw" in a.what or "env" in a.what:
                raw = _raw_lines(n, impl, a, device)
            if "env" in a.what:
                from envs.bench import bench_env

                r = bench_env(n, impl, a.steps)
                env_rate = r["control_steps_per_s"]
                r["ratio_to_raw"] = env_rate / raw["control_steps_per_s"]
                print(json.dumps({**r, "device": device}), flush=True)
            combos = [(pol, d, e, s, k) for pol in a.policy for s in a.ppo_schedule for d in a.dtype
                      for e in a.encoder_precision for k in a.grad_chunks]
            for pol, dtype, enc, sched, k in combos if "train" in a.what else []:
                r = bench_train(n, impl, preset, dtype, a.iterations, a.motions, phases=not a.no_phases,
                                encoder_precision=enc, init_policy=a.init_policy, profile=a.profile,
                                schedule=sched, policy=pol, grad_chunks=k)
                if raw is not None:
                    r["ratio_to_raw"] = r["env_steps_per_s"] / raw["control_steps_per_s"]
                if env_rate is not None:
                    r["ratio_to_env"] = r["env_steps_per_s"] / env_rate
                print(json.dumps({**r, "device": device}), flush=True)
    if "generator" in a.what:
        raw_bench.bench_generator(device, a.generator_batch)


if __name__ == "__main__":
    sys.exit(cli.run(main))
