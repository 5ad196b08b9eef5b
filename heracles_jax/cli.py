"""How every command-line entry point reports bad input: one line on stderr, ``error: ...``, exit status 1.

    if __name__ == "__main__":
        sys.exit(cli.run(main))          # BAD_INPUT raised anywhere below main -> one line, status 1

    with cli.bad_input():                 # inside: ValueError / OSError / KeyError are the user's input
        lib, meta = load_motions(paths)

Both go through SystemExit("error: ..."), so tests can call `main(argv)` and check `SystemExit`. Anything
else (a bug) keeps its traceback.
"""

from __future__ import annotations

import contextlib
import os
import pathlib
from collections.abc import Callable, Iterator, Sequence
from typing import NoReturn

from heracles_jax.mjx_warp import WarpUnavailableError
from heracles_jax.motion.validate import MotionFormatError


class BadInputError(ValueError):
    """Raise this for input the user must fix (a flag value, a missing optional package)."""


# Errors that always mean "bad input" (a path, a file, an optional extra), wherever they are raised.
BAD_INPUT: tuple[type[BaseException], ...] = (BadInputError, MotionFormatError, FileNotFoundError,
                                              NotADirectoryError, IsADirectoryError, PermissionError,
                                              WarpUnavailableError)


def portable_path(path: str | os.PathLike) -> str:
    """A path to record in a run's config: relative to the working directory when it lies below it (the
    checkout root, from where the project's commands run, so the file stays valid on another machine),
    absolute otherwise."""
    full = pathlib.Path(os.path.abspath(path))  # '..' folded, symlinks kept (a linked data folder stays put)
    try:
        return str(full.relative_to(os.path.abspath(os.getcwd())))
    except ValueError:
        return str(full)


def fail(message: object) -> NoReturn:
    """Stop the command with one line ``error: <message>`` on stderr and exit status 1."""
    text = " ".join(str(message).split()) or "failed"
    raise SystemExit(text if text.startswith("error:") else f"error: {text}")


@contextlib.contextmanager
def bad_input(types: tuple[type[BaseException], ...] = (ValueError, OSError, KeyError),
              prefix: str = "") -> Iterator[None]:
    """Inside the block, `types` are the user's fault: report them with `fail` (optionally prefixed)."""
    try:
        yield
    except types as e:
        msg = e.args[0] if isinstance(e, KeyError) and e.args else e
        fail(f"{prefix}{msg}")


def run(main: Callable[[Sequence[str] | None], int | None], argv: Sequence[str] | None = None) -> int:
    """`main(argv)` with BAD_INPUT turned into one line and status 1; returns main's status (None -> 0)."""
    with bad_input(BAD_INPUT):
        return int(main(argv) or 0)
    return 1  # pragma: no cover - bad_input exits
