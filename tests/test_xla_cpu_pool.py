"""heracles_jax's XLA CPU client setup: a one-thread intra-op pool (no deadlock in MJX's batched LAPACK calls),
and no thread left pinned to the one core used while the client was created."""

import json
import os
import subprocess
import sys

import pytest

PROBE = """
import collections, json, os
import heracles_jax, jax.numpy as jnp
jnp.ones(3).sum().block_until_ready()
tasks = os.listdir('/proc/self/task')
names = collections.Counter(open(f'/proc/self/task/{t}/comm').read().strip() for t in tasks)
masks = sorted({tuple(sorted(os.sched_getaffinity(int(t)))) for t in tasks})
print(json.dumps({"eigen": names.get("tf_XLAEigen", 0), "masks": masks}))
"""


def _probe(**env) -> dict:
    proc = subprocess.run([sys.executable, "-c", PROBE], env={**os.environ, "JAX_PLATFORMS": "cpu", **env},
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(not hasattr(os, "sched_getaffinity") or not os.path.isdir("/proc/self/task"),
                    reason="needs Linux thread affinity")
def test_one_thread_pool_and_every_thread_keeps_the_process_cores():
    mask = sorted(os.sched_getaffinity(0))
    out = _probe()
    assert out["eigen"] == 1
    assert out["masks"] == [mask]  # a thread left on one core would show as a second, narrower mask
    if len(mask) > 1:  # the switch off: XLA's default pool, one thread per core
        assert _probe(HERACLES_XLA_CPU_POOL="0")["eigen"] == len(mask)
