"""Where a profiled program's device time goes: the kernels of a `jax.profiler` trace, summed.

    python -m train.profile_summary runs/bench/profile            # a trace folder of `train.bench --profile`

`train.bench --profile DIR` traces the PPO update phase (issue #13: find where the time goes before changing
it) and writes this summary beside the trace as profile_summary.json. The trace is the profiler's Chrome
trace (`plugins/profile/<run>/*.trace.json.gz`). Device events are those of the processes whose name holds
"/device:" (one per GPU; their threads are CUDA streams); on a CPU-only trace, the XLA executor threads
of "/host:CPU" (names starting "tf_XLA") stand in, so the tool runs anywhere.

Summary: `span_s` (first kernel start to last kernel end), `busy_s` (kernel time, overlapping streams
counted once each: the sum over kernels), `idle_fraction` (1 - busy / span: launch gaps and host syncs),
`kernels` (count), and per category (matmul: cuBLAS / CUTLASS GEMMs; fusion: XLA's fused elementwise and
reduction kernels; copy: memcpy / memset; other) and per kernel name the time, count and share of busy time,
largest first. With `calls` (how often the profiled function ran), per-call figures are divided by it.
"""

from __future__ import annotations

import argparse
import collections
import gzip
import json
import pathlib
import sys
from collections.abc import Iterable, Mapping, Sequence

from heracles_jax import cli

MATMUL_MARKERS = ("gemm", "cutlass", "xmma", "cublas", "nvjet", "matmul", "dot", "wgmma")
COPY_MARKERS = ("memcpy", "memset")


def category(name: str) -> str:
    """matmul | copy | fusion | other, from a kernel's name (case-insensitive)."""
    low = name.lower()
    if any(m in low for m in MATMUL_MARKERS):
        return "matmul"
    if any(m in low for m in COPY_MARKERS):
        return "copy"
    if "fusion" in low or low.startswith(("loop_", "input_", "wrapped_")):
        return "fusion"
    return "other"


def device_events(trace: Mapping) -> list[dict]:
    """The complete ('X') events of the trace's device processes, or of the CPU's XLA threads without one."""
    ev = trace.get("traceEvents", [])
    meta = [e for e in ev if e.get("ph") == "M"]
    procs = {e["pid"]: e.get("args", {}).get("name", "") for e in meta if e.get("name") == "process_name"}
    threads = {(e["pid"], e.get("tid")): e.get("args", {}).get("name", "") for e in meta
               if e.get("name") == "thread_name"}
    dev = {pid for pid, name in procs.items() if "/device:" in name}
    if dev:
        keep = lambda e: e.get("pid") in dev  # noqa: E731
    else:
        keep = lambda e: threads.get((e.get("pid"), e.get("tid")), "").startswith("tf_XLA")  # noqa: E731
    return [e for e in ev if e.get("ph") == "X" and keep(e) and "dur" in e
            and not str(e.get("name", "")).startswith(("end: ", "ThreadpoolListener"))]


def summarize(events: Iterable[Mapping], calls: int = 1, top: int = 25) -> dict:
    """The summary of the module docstring from device events (µs timestamps, as the profiler writes)."""
    events = list(events)
    if not events:
        raise cli.BadInputError("the trace holds no device kernels (was the profiled function run inside it?)")
    calls = max(1, calls)
    start = min(float(e["ts"]) for e in events)
    end = max(float(e["ts"]) + float(e["dur"]) for e in events)
    busy = sum(float(e["dur"]) for e in events)
    by_name: dict[str, list[float]] = collections.defaultdict(lambda: [0.0, 0])
    for e in events:
        acc = by_name[str(e["name"])]
        acc[0] += float(e["dur"])
        acc[1] += 1
    by_cat: dict[str, list[float]] = collections.defaultdict(lambda: [0.0, 0])
    for name, (dur, n) in by_name.items():
        acc = by_cat[category(name)]
        acc[0] += dur
        acc[1] += n

    def rows(table: Mapping[str, list[float]], limit: int | None) -> list[dict]:
        ranked = sorted(table.items(), key=lambda kv: -kv[1][0])[:limit]
        return [dict(name=k, s_per_call=d / 1e6 / calls, count_per_call=n / calls, share=d / busy)
                for k, (d, n) in ranked]

    return dict(calls=calls, span_s=(end - start) / 1e6 / calls, busy_s=busy / 1e6 / calls,
                idle_fraction=max(0.0, 1.0 - busy / (end - start)) if end > start else 0.0,
                kernels_per_call=len(events) / calls, categories=rows(by_cat, None), top=rows(by_name, top))


def load_trace(folder: pathlib.Path) -> dict:
    """The newest `*.trace.json.gz` under folder (a profiler log dir, or the run folder inside it)."""
    found = sorted(pathlib.Path(folder).rglob("*.trace.json.gz"), key=lambda p: p.stat().st_mtime)
    if not found:
        raise cli.BadInputError(f"{folder}: no *.trace.json.gz (a jax.profiler trace folder) found")
    try:
        with gzip.open(found[-1], "rt") as f:
            return json.load(f)
    except (OSError, EOFError, json.JSONDecodeError) as e:
        raise cli.BadInputError(f"{found[-1]}: not a readable gzip JSON trace ({e})") from e


def format_summary(s: Mapping) -> str:
    lines = [f"per call: span {s['span_s'] * 1e3:.2f} ms, kernels busy {s['busy_s'] * 1e3:.2f} ms "
             f"(idle {s['idle_fraction']:.0%}), {s['kernels_per_call']:.0f} kernels"]
    lines += [f"  {r['name']:<8} {r['s_per_call'] * 1e3:8.2f} ms  {r['share']:6.1%}  x{r['count_per_call']:.0f}"
              for r in s["categories"]]
    lines += [f"  {r['s_per_call'] * 1e3:8.3f} ms {r['share']:6.1%} x{r['count_per_call']:<5.0f} {r['name'][:90]}"
              for r in s["top"]]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("trace", help="a jax.profiler trace folder")
    p.add_argument("--calls", type=int, default=None, help="runs of the profiled function (default: the "
                   "folder's profile_summary.json says, else 1)")
    p.add_argument("--top", type=int, default=25)
    a = p.parse_args(argv)
    folder = pathlib.Path(a.trace)
    calls = a.calls
    if calls is None and (folder / "profile_summary.json").exists():
        calls = json.loads((folder / "profile_summary.json").read_text()).get("calls", 1)
    print(format_summary(summarize(device_events(load_trace(folder)), calls or 1, a.top)))


if __name__ == "__main__":
    sys.exit(cli.run(main))
