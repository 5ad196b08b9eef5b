"""A pytree of arrays as a few small files: msgpack bytes split into parts of at most `max_part_bytes`.

Made for the tracker's portable learner state (params, optimizer states, normalizer, sampler, RNG,
iteration): it must come back from the GPU machine, whose output files are capped at 16 MiB each, and be
committed. Layout in `directory`:
  <name>.json              manifest: format, the config (JSON), the parts with sizes and sha256, extra info
  <name>.000.msgpack ...   the parts; their concatenation is flax's msgpack of the tree's state dict
Writes are atomic per file (tmp + rename) and the manifest is written last, so a crash mid-save leaves the
previous manifest pointing at complete parts of the previous save only if the part names differ; a
mismatch between manifest and parts is caught by the sha256 check on load.

`load_tree(directory, name, target_like, config=...)` restores into the structure of `target_like`, checks
every leaf's shape and dtype, and compares the saved config with `config` (keys in `ignore_config_keys`
excepted), raising `TreeFileError` with the differing entries named.
"""

from __future__ import annotations

import hashlib
import json
import os
import pathlib
from collections.abc import Callable, Sequence
from typing import Any

import flax.serialization
import jax
import numpy as np

from heracles_jax import checkpoint

FORMAT = "heracles-tree-parts-v1"
MAX_PART_BYTES = 15 * 2**20  # under the GPU machine's 16 MiB per returned file


class TreeFileError(ValueError):
    """The saved tree or config does not fit the current run, or the files are damaged."""


def _write_atomic(path: pathlib.Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def save_tree(directory: str | os.PathLike, name: str, tree: Any, config: Any, extra: dict | None = None,
              max_part_bytes: int = MAX_PART_BYTES) -> list[pathlib.Path]:
    """Write `tree` (array leaves) as parts + manifest; returns all written paths (manifest last).
    Stale parts of an earlier, larger save of the same name are removed."""
    directory = pathlib.Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    state = flax.serialization.to_state_dict(jax.tree.map(lambda x: np.asarray(jax.device_get(x)), tree))
    blob = flax.serialization.msgpack_serialize(state)
    chunks = [blob[i:i + max_part_bytes] for i in range(0, len(blob), max_part_bytes)] or [b""]
    paths, parts = [], []
    for i, chunk in enumerate(chunks):
        path = directory / f"{name}.{i:03d}.msgpack"
        _write_atomic(path, chunk)
        paths.append(path)
        parts.append({"file": path.name, "bytes": len(chunk), "sha256": hashlib.sha256(chunk).hexdigest()})
    for stale in directory.glob(f"{name}.[0-9][0-9][0-9].msgpack"):
        if stale not in paths:
            stale.unlink()
    manifest = {"format": FORMAT, "parts": parts, "config": checkpoint.config_to_dict(config),
                "extra": checkpoint.config_to_dict(extra or {})}
    mpath = directory / f"{name}.json"
    _write_atomic(mpath, json.dumps(manifest, indent=1).encode())
    return paths + [mpath]


def read_manifest(directory: str | os.PathLike, name: str) -> dict:
    path = pathlib.Path(directory) / f"{name}.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist (no saved {name} in {directory})")
    manifest = json.loads(path.read_text())
    if manifest.get("format") != FORMAT:
        raise TreeFileError(f"{path} is not a {FORMAT} manifest (format={manifest.get('format')!r})")
    return manifest


def _read_blob(directory: pathlib.Path, manifest: dict) -> bytes:
    out = []
    for part in manifest["parts"]:
        path = directory / part["file"]
        if not path.is_file():
            raise TreeFileError(f"{path} is missing (listed in the manifest)")
        data = path.read_bytes()
        if len(data) != part["bytes"] or hashlib.sha256(data).hexdigest() != part["sha256"]:
            raise TreeFileError(f"{path} is damaged or from another save (size/sha256 differ from the manifest)")
        out.append(data)
    return b"".join(out)


def _dtype(x: Any) -> np.dtype:
    return np.dtype(getattr(x, "dtype", None) or np.result_type(x))


def _check_leaves(target_like: Any, restored: Any, where: str) -> None:
    bad = []
    for (path, t), r in zip(jax.tree_util.tree_leaves_with_path(target_like), jax.tree.leaves(restored)):
        if np.shape(t) != np.shape(r) or _dtype(t) != _dtype(r):
            bad.append(f"{jax.tree_util.keystr(path)}: saved {np.shape(r)} {_dtype(r)}, "
                       f"current {np.shape(t)} {_dtype(t)}")
    if bad:
        raise TreeFileError(f"{where} does not fit the current run: {'; '.join(bad[:8])}"
                            + (f" ... ({len(bad) - 8} more)" if len(bad) > 8 else ""))


def load_tree(directory: str | os.PathLike, name: str, target_like: Any, config: Any = None,
              ignore_config_keys: Sequence[str] = (), comparable: Callable[[dict], dict] | None = None
              ) -> tuple[Any, dict]:
    """(tree shaped like `target_like` with numpy leaves, manifest). See the module docstring.
    `comparable` maps both JSON configs (saved, current) before they are compared, e.g. to drop nested
    entries that may differ."""
    directory = pathlib.Path(directory)
    manifest = read_manifest(directory, name)
    where = str(directory / f"{name}.json")
    if config is not None:
        saved = json.loads(json.dumps(manifest["config"], sort_keys=True))
        cur = json.loads(json.dumps(checkpoint.config_to_dict(config), sort_keys=True))
        for k in ignore_config_keys:
            saved.pop(k, None)
            cur.pop(k, None)
        if comparable is not None:
            saved, cur = comparable(saved), comparable(cur)
        diffs = checkpoint.config_diff(saved, cur)
        if diffs:
            raise TreeFileError(f"config of {where} differs from the current run's: {', '.join(diffs[:8])}")
    state = flax.serialization.msgpack_restore(_read_blob(directory, manifest))
    template = jax.tree.map(lambda x: np.zeros(np.shape(x), _dtype(x)), target_like)
    try:
        restored = flax.serialization.from_state_dict(template, state)
    except (ValueError, KeyError, TypeError) as e:
        raise TreeFileError(f"{where}: the saved tree's structure differs from the current run's ({e})") from e
    _check_leaves(target_like, restored, where)
    return restored, manifest
