"""MJX's optional warp backend without its import-time noise.

`mujoco.mjx` tries to import `warp` and MJX-warp when it is first imported and *prints* "Failed to import
warp: ..." / "Failed to import mujoco_warp: ..." to stdout when warp-lang is absent (the default install),
which looks like a broken install on every command. `import_mjx_quietly()` (run by `heracles_jax/__init__`)
imports `mujoco.mjx` with stdout captured, keeps exactly those two messages in `IMPORT_MESSAGES` and passes
anything else through. `require_warp()` is what code asking for impl='warp' calls: it raises one
`WarpUnavailableError` that carries the kept messages and the install hint.
"""

from __future__ import annotations

import contextlib
import io
import re
import sys

_NOISE = re.compile(r"^Failed to import (warp|mujoco_warp):")
IMPORT_MESSAGES: list[str] = []  # the messages mujoco.mjx printed at import (empty when warp is usable)
INSTALL_HINT = "pip install -e '.[warp]'"


class WarpUnavailableError(ImportError):
    """impl='warp' was asked for but warp / MJX-warp cannot be imported."""


def import_mjx_quietly() -> None:
    """Import mujoco.mjx, holding back only its "Failed to import warp/mujoco_warp" prints."""
    if "mujoco.mjx" in sys.modules:
        return
    buf = io.StringIO()
    try:
        with contextlib.redirect_stdout(buf):
            import mujoco.mjx  # noqa: F401
    finally:
        for line in buf.getvalue().splitlines(keepends=True):
            if _NOISE.match(line):
                IMPORT_MESSAGES.append(line.strip())
            else:
                sys.stdout.write(line)


def warp_available() -> bool:
    """Whether MJX can run impl='warp' here (warp-lang and MJX-warp both imported)."""
    import_mjx_quietly()
    from mujoco.mjx import warp as mjxw

    return bool(mjxw.WARP_INSTALLED) and mjxw.mujoco_warp is not None


def require_warp() -> None:
    """Raise WarpUnavailableError (one line: why, and how to install) unless impl='warp' can run."""
    if warp_available():
        return
    why = "; ".join(IMPORT_MESSAGES) or "mujoco.mjx could not load its warp backend"
    raise WarpUnavailableError(f"impl='warp' needs warp-lang ({why}): {INSTALL_HINT}")


def graph_mode(name: str):
    """warp's JaxCallableGraphMode member `name` (sim.GRAPH_MODES), as mjx.put_model takes it."""
    require_warp()
    from mujoco.mjx.warp import types as mjxw_types

    mode = getattr(mjxw_types.GraphMode, name, None)
    if mode is None:
        raise ValueError(f"this warp-lang has no graph mode {name!r} (it has "
                         f"{[m.name for m in mjxw_types.GraphMode]})")
    return mode
