"""heracles-jax: Heracles (iFSQ tracker + flow-matching middleware) for the Unitree G1 in JAX/MJX."""

import os as _os

# XLA's CPU backend can wedge its Eigen thread pool on the large vmapped MJX programs of the training loop
# (seen here: an idle hang in block_until_ready after compilation). Single-threaded Eigen avoids it; the
# flag only affects the CPU backend, so GPU runs are unchanged. Must be set before JAX starts a backend.
_FLAG = "--xla_cpu_multi_thread_eigen=false"
if _FLAG.split("=")[0] not in _os.environ.get("XLA_FLAGS", ""):
    _os.environ["XLA_FLAGS"] = (_os.environ.get("XLA_FLAGS", "") + " " + _FLAG).strip()
