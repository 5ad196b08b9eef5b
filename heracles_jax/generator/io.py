"""Deploy artifact of a trained generator: ONE msgpack file with params, normalization stats and the
resolved config (JSON text), written atomically at the end of training (`<run>/generator.msgpack`).

`load_generator(path)` accepts that file or the run folder and returns (params, stats, cfg) ready for
`flow.replan(params, stats, cfg, ...)`. It also accepts a sampler-only variant folder written by
`train.generator_variant --link`: only `variant.json`, naming a source generator file (relative to the folder)
and sampler settings, applied to the source's config on load (`linked_source`).
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
from typing import Any

import flax.serialization
import jax
import jax.numpy as jnp
import numpy as np

from heracles_jax.generator.config import GeneratorConfig
from heracles_jax.generator.dataset import NormStats

FORMAT = "heracles-generator-v1"
FILE_NAME = "generator.msgpack"
VARIANT = "variant.json"


def save_generator(path: str | os.PathLike, params: Any, stats: NormStats,
                   cfg: GeneratorConfig) -> pathlib.Path:
    """Write params + stats + config to `path` (a file; a folder gets `generator.msgpack` inside)."""
    path = pathlib.Path(path)
    if path.is_dir():
        path = path / FILE_NAME
    path.parent.mkdir(parents=True, exist_ok=True)
    to_np = lambda t: jax.tree_util.tree_map(lambda x: np.asarray(jax.device_get(x)), t)  # noqa: E731
    payload = {
        "format": FORMAT,
        "params": flax.serialization.to_state_dict(to_np(params)),
        "stats": flax.serialization.to_state_dict(to_np(stats)),
        "config": cfg.to_json(),
    }
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(flax.serialization.msgpack_serialize(payload))
    os.replace(tmp, path)
    return path


def linked_source(folder: str | os.PathLike) -> tuple[pathlib.Path, dict[str, Any]] | None:
    """(source generator file, sampler settings) of a `--link` variant folder; None for any other path.
    A broken link is a ValueError naming its variant.json."""
    folder = pathlib.Path(folder)
    vj = folder / VARIANT
    if not folder.is_dir() or (folder / FILE_NAME).is_file() or not vj.is_file():
        return None
    try:
        spec = json.loads(vj.read_text())
        src, sampler = pathlib.Path(os.path.normpath(folder / spec["source"])), dict(spec["sampler"])
    except (ValueError, KeyError, TypeError) as e:
        raise ValueError(f"{vj}: not a generator variant ({e})") from None
    if not spec.get("link"):
        raise ValueError(f"{vj}: no {FILE_NAME} beside it, and it is not a --link variant")
    if not src.is_file():
        raise ValueError(f"{vj}: its source {src} is not a generator file")
    return src, sampler


def load_generator(path: str | os.PathLike) -> tuple[Any, NormStats, GeneratorConfig]:
    """(params, stats, cfg) from `save_generator`'s file, a training run folder or a `--link` variant folder
    (its source, with the variant's sampler settings in cfg)."""
    link = linked_source(path)
    if link is not None:
        params, stats, cfg = load_generator(link[0])
        try:
            return params, stats, cfg.replace(sampler=dataclasses.replace(cfg.sampler, **link[1]))
        except TypeError as e:
            raise ValueError(f"{pathlib.Path(path) / VARIANT}: bad sampler settings ({e})") from None
    path = pathlib.Path(path)
    if path.is_dir():
        path = path / FILE_NAME
    if not path.is_file():
        raise FileNotFoundError(
            f"generator file {path} does not exist (train one with python -m train.generator)")
    try:
        payload = flax.serialization.msgpack_restore(path.read_bytes())
    except Exception as e:  # noqa: BLE001 - any decoding failure is a bad file
        raise ValueError(f"{path} is not a generator file written by save_generator ({e})") from e
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        fmt = payload.get("format") if isinstance(payload, dict) else None
        raise ValueError(f"{path} is not a {FORMAT} file (format={fmt!r})")
    cfg = GeneratorConfig.from_dict(json.loads(payload["config"]))
    params = jax.tree_util.tree_map(jnp.asarray, payload["params"])
    s = payload["stats"]
    stats = NormStats(**{k: jnp.asarray(s[k]) for k in ("cond_mean", "cond_std", "res_mean", "res_std")})
    return params, stats, cfg
