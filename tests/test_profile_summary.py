"""train/profile_summary.py: kernel time summed from a jax.profiler trace (issue #13's "where the time goes")."""

import gzip
import json

import pytest

from heracles_jax import cli
from train import profile_summary as ps


def _gpu_trace():
    # two streams of one GPU plus host events that must not count; µs timestamps as the profiler writes them
    meta = [dict(ph="M", name="process_name", pid=1, args=dict(name="/device:GPU:0")),
            dict(ph="M", name="process_name", pid=2, args=dict(name="/host:CPU")),
            dict(ph="M", name="thread_name", pid=2, tid=9, args=dict(name="python"))]
    k = [("sm90_xmma_gemm_f32f32_tf32f32", 0, 40), ("loop_add_fusion", 50, 10), ("input_reduce_fusion", 60, 20),
         ("sm90_xmma_gemm_f32f32_tf32f32", 100, 40), ("Memcpy DtoD", 150, 5), ("loop_add_fusion", 160, 10),
         ("triton_softmax_1", 180, 20)]
    ev = [dict(ph="X", pid=1, tid=7, ts=t, dur=d, name=n) for n, t, d in k]
    ev.append(dict(ph="X", pid=2, tid=9, ts=0, dur=1000, name="PjitFunction(update)"))
    return dict(traceEvents=meta + ev)


def test_summary_sums_device_kernels_by_name_and_category():
    s = ps.summarize(ps.device_events(_gpu_trace()), calls=2)
    busy = 40 + 10 + 20 + 40 + 5 + 10 + 20  # 145 µs on the device; the host's 1,000 µs event is not a kernel
    assert s["busy_s"] == pytest.approx(busy / 2e6) and s["span_s"] == pytest.approx(200 / 2e6)
    assert s["idle_fraction"] == pytest.approx(1 - busy / 200) and s["kernels_per_call"] == 3.5
    cats = {r["name"]: r for r in s["categories"]}
    assert cats["matmul"]["s_per_call"] == pytest.approx(80 / 2e6) and cats["matmul"]["count_per_call"] == 1
    assert cats["fusion"]["share"] == pytest.approx(40 / busy) and cats["copy"]["share"] == pytest.approx(5 / busy)
    assert cats["other"]["share"] == pytest.approx(20 / busy)
    assert sum(r["share"] for r in s["categories"]) == pytest.approx(1.0)
    assert s["top"][0]["name"].startswith("sm90_xmma_gemm") and [r["name"] for r in s["categories"]][0] == "matmul"
    assert "matmul" in ps.format_summary(s)


def test_cpu_trace_of_a_jitted_function(tmp_path):
    # no device process on a CPU-only machine: the XLA executor threads stand in
    import jax
    import jax.numpy as jnp

    f = jax.jit(lambda x: jnp.tanh(x @ x.T).sum())
    x = jnp.ones((64, 32))
    f(x).block_until_ready()
    with jax.profiler.trace(str(tmp_path)):
        for _ in range(2):
            f(x).block_until_ready()
    s = ps.summarize(ps.device_events(ps.load_trace(tmp_path)), calls=2)
    assert s["kernels_per_call"] >= 1 and s["busy_s"] > 0
    ps.main([str(tmp_path), "--calls", "2"])


def test_bad_traces_are_one_clear_error(tmp_path):
    with pytest.raises(cli.BadInputError, match="no \\*.trace.json.gz"):
        ps.load_trace(tmp_path)
    bad = tmp_path / "plugins" / "profile" / "r"
    bad.mkdir(parents=True)
    (bad / "h.trace.json.gz").write_bytes(b"not gzip")
    with pytest.raises(cli.BadInputError, match="not a readable gzip JSON trace"):
        ps.load_trace(tmp_path)
    with gzip.open(bad / "h.trace.json.gz", "wt") as f:
        json.dump(dict(traceEvents=[]), f)
    with pytest.raises(cli.BadInputError, match="no device kernels"):
        ps.summarize(ps.device_events(ps.load_trace(tmp_path)))
