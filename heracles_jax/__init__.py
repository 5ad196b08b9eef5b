"""heracles-jax: Heracles (iFSQ tracker + flow-matching middleware) for the Unitree G1 in JAX/MJX."""

import os as _os


def _limit_xla_cpu_pool() -> None:
    """Start XLA's CPU client with a one-thread intra-op pool.

    On CPU, the batched LAPACK kernels that MJX's solver calls (Cholesky through jax's FFI) split their batch
    over XLA's intra-op pool and wait for the pieces; when every pool thread is itself inside such a kernel,
    nothing runs the pieces and the program hangs idle (seen on this 2-core machine with the PPO iteration:
    both pool threads parked in ParallelBatchMap). A pool of one runs the pieces inline and cannot deadlock.
    The pool is sized from the CPU affinity when the client is created, so we narrow the affinity to one
    core for that moment and restore it, for every thread of the process: the threads XLA starts meanwhile
    inherit the narrow mask, and left so, two JAX processes whose cores coincide would share one core
    (seen: two generator trainings at 50 % each on a 2-core machine). Skipped on GPU machines and when
    HERACLES_XLA_CPU_POOL=0.
    """
    if _os.environ.get("HERACLES_XLA_CPU_POOL", "1") == "0" or _os.path.exists("/dev/nvidiactl"):
        return
    if not hasattr(_os, "sched_getaffinity"):
        return
    import sys

    if "jax" in sys.modules:
        from jax._src import xla_bridge

        if xla_bridge.backends_are_initialized():
            return
    mask = _os.sched_getaffinity(0)
    core = sorted(mask)[_os.getpid() % len(mask)]
    _os.sched_setaffinity(0, {core})
    try:
        import jax

        jax.devices()
    finally:
        _restore_affinity(mask)


def _restore_affinity(mask: set[int]) -> None:
    """`mask` for every thread of this process (Linux thread ids are valid sched_setaffinity targets)."""
    try:
        tids = [int(t) for t in _os.listdir("/proc/self/task")]
    except OSError:
        tids = [0]
    for tid in tids:
        try:
            _os.sched_setaffinity(tid, mask)
        except OSError:  # a thread that ended meanwhile
            pass


_limit_xla_cpu_pool()

from heracles_jax import mjx_warp as _mjx_warp  # noqa: E402

_mjx_warp.import_mjx_quietly()  # mujoco.mjx prints "Failed to import warp" without warp-lang: hold that back
