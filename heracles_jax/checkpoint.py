"""Checkpoints (orbax) of a whole training-state pytree plus its resolved config, and a small deploy artifact.

Training checkpoints: `save(dir, step, state, config)` writes `dir/<step>/{state, config}` through an
orbax CheckpointManager: the step is written into `<step>.orbax-checkpoint-tmp` and renamed when
complete, so a crash mid-save leaves only a tmp folder that latest_step()/restore() ignore (and that the
next save of that step replaces); the previous checkpoint stays loadable. The last `keep` steps are kept.
`restore(dir, target_like, config=...)` restores into the structure, shapes, dtypes and shardings of
`target_like` (e.g. a fresh init_fn(key) state) and raises CheckpointMismatchError naming the problem
when the saved config or tree differs from the current run's. Leaves must be arrays (raw uint32 PRNG
keys, not typed keys); static (non-pytree) fields are not saved and come from `target_like`.
Multi-host: every process must call save/restore (orbax coordinates the writes).

Deploy artifact: `export_policy(path, params, normalizer, config)` writes ONE msgpack file (params,
normalizer statistics, config as JSON text) plus a readable `<path>.json` copy of the config;
`load_policy(path)` returns (params, normalizer, config) with numpy leaves.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import flax.serialization
import jax
import numpy as np
import orbax.checkpoint as ocp

from heracles_jax.normalizer import NormalizerState

POLICY_FORMAT = "heracles-policy-v1"
_MAX_LISTED = 8


class CheckpointMismatchError(ValueError):
    """The checkpoint's config or tree structure differs from the current run's."""


# ----------------------------------------------------------------------------------------------------
# config helpers
# ----------------------------------------------------------------------------------------------------


def config_to_dict(config: Any) -> Any:
    """JSON-ready copy of a config: dataclasses -> dicts, tuples -> lists, numpy scalars -> Python."""
    if dataclasses.is_dataclass(config) and not isinstance(config, type):
        return {f.name: config_to_dict(getattr(config, f.name)) for f in dataclasses.fields(config)}
    if isinstance(config, Mapping):
        return {str(k): config_to_dict(v) for k, v in config.items()}
    if isinstance(config, (list, tuple)):
        return [config_to_dict(v) for v in config]
    if isinstance(config, np.generic):
        return config.item()
    if isinstance(config, np.ndarray):
        return config.tolist()
    if config is None or isinstance(config, (bool, int, float, str)):
        return config
    raise TypeError(f"config value {config!r} of type {type(config).__name__} is not JSON-serialisable")


def _canonical(config: Any) -> Any:
    return json.loads(json.dumps(config_to_dict(config), sort_keys=True))


def config_diff(a: Any, b: Any, prefix: str = "") -> list[str]:
    """Human-readable differences between two JSON trees a (checkpoint) and b (current)."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            p = f"{prefix}.{k}" if prefix else str(k)
            if k not in a:
                out.append(f"{p}: absent in checkpoint, current {b[k]!r}")
            elif k not in b:
                out.append(f"{p}: checkpoint {a[k]!r}, absent in current config")
            else:
                out += config_diff(a[k], b[k], p)
        return out
    return [] if a == b else [f"{prefix or '<root>'}: checkpoint {a!r} != current {b!r}"]


def _listing(items: Sequence[str]) -> str:
    shown = ", ".join(items[:_MAX_LISTED])
    return shown + (f", ... ({len(items) - _MAX_LISTED} more)" if len(items) > _MAX_LISTED else "")


# ----------------------------------------------------------------------------------------------------
# training checkpoints
# ----------------------------------------------------------------------------------------------------


def _manager(
    directory: str | os.PathLike, keep: int | None = None, create: bool = True
) -> ocp.CheckpointManager:
    options = ocp.CheckpointManagerOptions(max_to_keep=keep, create=create, enable_async_checkpointing=False)
    handlers = {"state": ocp.StandardCheckpointHandler(), "config": ocp.JsonCheckpointHandler()}
    return ocp.CheckpointManager(pathlib.Path(directory).absolute(), options=options, item_handlers=handlers)


def _fill_empty(tree: Any) -> Any:
    """Orbax refuses zero-size arrays (e.g. mjx.Data.act of a model without activations): store a
    one-element stand-in; `restore` puts the target's empty leaf back."""
    return jax.tree.map(lambda x: np.zeros((1,), x.dtype) if np.size(x) == 0 else x, tree)


def save(
    directory: str | os.PathLike, step: int, state: Any, config: Any, keep: int = 3
) -> pathlib.Path:
    """Write `state` (any array pytree) and the JSON of `config` as checkpoint `step`; keep the last `keep`.

    Returns the step folder. Blocks until the checkpoint is committed.
    """
    directory = pathlib.Path(directory).absolute()
    cfg = _canonical(config)
    mngr = _manager(directory, keep=keep)
    try:
        if step in mngr.all_steps():
            raise ValueError(f"checkpoint step {step} already exists in {directory}")
        args = ocp.args.Composite(state=ocp.args.StandardSave(_fill_empty(state)), config=ocp.args.JsonSave(cfg))
        mngr.save(int(step), args=args)
        mngr.wait_until_finished()
    finally:
        mngr.close()
    return directory / str(int(step))


def all_steps(directory: str | os.PathLike) -> list[int]:
    """Committed checkpoint steps in `directory`, ascending ([] when none or no folder)."""
    directory = pathlib.Path(directory)
    if not directory.is_dir():
        return []
    mngr = _manager(directory, create=False)
    try:
        return sorted(int(s) for s in mngr.all_steps())
    finally:
        mngr.close()


def latest_step(directory: str | os.PathLike) -> int | None:
    """Latest committed step in `directory` (None when there is none); unfinished saves are ignored."""
    steps = all_steps(directory)
    return steps[-1] if steps else None


def _resolve_step(directory: pathlib.Path, step: int | None) -> int:
    steps = all_steps(directory)
    if not steps:
        raise FileNotFoundError(f"no committed checkpoint in {directory}")
    if step is None:
        return steps[-1]
    if step not in steps:
        raise FileNotFoundError(f"checkpoint step {step} not in {directory} (available: {steps})")
    return step


def load_config(directory: str | os.PathLike, step: int | None = None) -> dict:
    """The config JSON saved with checkpoint `step` (default: latest)."""
    directory = pathlib.Path(directory).absolute()
    step = _resolve_step(directory, step)
    mngr = _manager(directory, create=False)
    try:
        return mngr.restore(step, args=ocp.args.Composite(config=ocp.args.JsonRestore()))["config"]
    finally:
        mngr.close()


def _path_str(path: Sequence[Any]) -> str:
    parts = []
    for p in path:
        for attr in ("name", "key", "idx"):
            if hasattr(p, attr):
                parts.append(str(getattr(p, attr)))
                break
        else:
            parts.append(str(p))
    return ".".join(parts)


def _leaf_table(tree: Any) -> dict[str, tuple[tuple[int, ...], str]]:
    leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
    return {_path_str(p): (tuple(np.shape(x)), str(np.dtype(x.dtype))) for p, x in leaves}


def _check_tree(saved_meta: Any, target_like: Any, where: str) -> None:
    saved = _leaf_table(saved_meta)
    current = _leaf_table(target_like)
    problems = []
    missing = sorted(set(current) - set(saved))
    extra = sorted(set(saved) - set(current))
    if missing:
        problems.append(f"missing in checkpoint: {_listing(missing)}")
    if extra:
        problems.append(f"in checkpoint but not in the current state: {_listing(extra)}")
    bad = [
        f"{k} checkpoint {saved[k][0]} {saved[k][1]} vs current {current[k][0]} {current[k][1]}"
        for k in sorted(set(saved) & set(current))
        if saved[k] != current[k]
    ]
    if bad:
        problems.append(f"shape/dtype mismatch: {_listing(bad)}")
    if problems:
        raise CheckpointMismatchError(f"state tree of checkpoint {where} does not match the current run: "
                                      + "; ".join(problems))


def restore(
    directory: str | os.PathLike,
    target_like: Any,
    config: Any | None = None,
    step: int | None = None,
    ignore_config_keys: Sequence[str] = (),
    comparable: Callable[[dict], dict] | None = None,
) -> Any:
    """Restore checkpoint `step` (default: latest) into the structure/shardings of `target_like`.

    With `config`, the saved config must equal it (top-level keys in `ignore_config_keys` excepted), else
    CheckpointMismatchError lists the differing entries; the tree (paths, shapes, dtypes) is always checked.
    `comparable` maps both JSON configs (saved, current) before they are compared, e.g. to fill the defaults
    of fields a checkpoint predates.
    """
    directory = pathlib.Path(directory).absolute()
    step = _resolve_step(directory, step)
    where = f"{directory / str(step)}"
    mngr = _manager(directory, create=False)
    try:
        if config is not None:
            saved_cfg = mngr.restore(step, args=ocp.args.Composite(config=ocp.args.JsonRestore()))["config"]
            cur = _canonical(config)
            if comparable is not None:
                saved_cfg, cur = comparable(saved_cfg), comparable(cur)
            if isinstance(saved_cfg, dict) and isinstance(cur, dict):
                for k in ignore_config_keys:
                    saved_cfg.pop(k, None)
                    cur.pop(k, None)
            diffs = config_diff(saved_cfg, cur)
            if diffs:
                raise CheckpointMismatchError(
                    f"config of checkpoint {where} differs from the current run's: {_listing(diffs)}"
                )
        meta = mngr.item_metadata(step)["state"]
        filled = _fill_empty(target_like)
        _check_tree(getattr(meta, "tree", meta), filled, where)
        abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, filled)
        out = mngr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract)))
        return jax.tree.map(lambda t, x: t if np.size(t) == 0 else x, target_like, out["state"])
    finally:
        mngr.close()


# ----------------------------------------------------------------------------------------------------
# deploy artifact
# ----------------------------------------------------------------------------------------------------


def _to_numpy(tree: Any) -> Any:
    return jax.tree.map(lambda x: np.asarray(jax.device_get(x)), tree)


def export_policy(path: str | os.PathLike, params: Any, normalizer: Any, config: Any) -> pathlib.Path:
    """Write params + normalizer (a NormalizerState or None) + config to one msgpack file (atomically)
    and the config to `<path>.json`. Returns the msgpack path."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    cfg = _canonical(config)
    norm = None if normalizer is None else flax.serialization.to_state_dict(_to_numpy(normalizer))
    payload = {
        "format": POLICY_FORMAT,
        "params": flax.serialization.to_state_dict(_to_numpy(params)),
        "normalizer": norm if norm is not None else {},
        "has_normalizer": normalizer is not None,
        "config": json.dumps(cfg, sort_keys=True),
    }
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(flax.serialization.msgpack_serialize(payload))
    os.replace(tmp, path)
    side = path.with_name(path.name + ".json")
    side_tmp = side.with_name(side.name + ".tmp")
    side_tmp.write_text(json.dumps(cfg, indent=2, sort_keys=True))
    os.replace(side_tmp, side)
    return path


def load_policy(path: str | os.PathLike) -> tuple[Any, Any, dict]:
    """(params, normalizer, config) from export_policy's file; normalizer is a
    heracles_jax.normalizer.NormalizerState (None when exported without one), leaves numpy."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"policy file {path} does not exist")
    try:
        payload = flax.serialization.msgpack_restore(path.read_bytes())
    except Exception as e:  # any decoding failure means a bad file
        raise ValueError(f"{path} is not a policy file written by export_policy ({e})") from e
    if not isinstance(payload, dict) or payload.get("format") != POLICY_FORMAT:
        raise ValueError(f"{path} is not a {POLICY_FORMAT} file (format={payload.get('format')!r})")
    normalizer = None
    if payload["has_normalizer"]:
        n = payload["normalizer"]
        normalizer = NormalizerState(count=np.asarray(n["count"]), mean=dict(n["mean"]), m2=dict(n["m2"]))
    return payload["params"], normalizer, json.loads(payload["config"])
