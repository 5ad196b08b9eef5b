"""A trained generator with other sampler settings baked into its deploy file (a sampler-only variant).

Some ablations change only how a generator samples, not how it was trained: Tab. 6's "w/o warm start" is
the control generator sampled from pure noise at t = 1. A folder `checkpoints/generator_<tag>/` with its own
`generator.msgpack` lets `make eval` list it like any trained ablation:

    python -m train.generator_variant runs/gen_base --set warm_start=0 --out checkpoints/generator_nowarm

The weights and normalization stats are copied unchanged; only the config's sampler differs, and
`variant.json` beside the file records the source and the settings. With `--link` the folder holds only
`variant.json`, its source a path relative to the folder (no second copy of the weights;
`heracles_jax.generator.io.load_generator` applies the settings when it loads the folder):

    python -m train.generator_variant checkpoints/generator --set warm_start=0 --link --out checkpoints/generator_nowarm
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib

from heracles_jax.generator import io, loop


def write_variant(src: str | pathlib.Path, overrides: dict, out: str | pathlib.Path,
                  link: bool = False) -> pathlib.Path:
    """`src`'s generator with `overrides` (SamplerConfig fields) applied, written into `out`; its path (with
    `link`: only `out`/variant.json, naming the source relative to `out`; that file's path)."""
    params, stats, cfg = io.load_generator(src)
    cfg = loop.with_sampler(cfg, overrides)  # refuses unknown settings, also for a link
    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if link:
        chained = io.linked_source(src)  # a link of a link points at the weights, with both settings
        source, overrides = (chained[0], {**chained[1], **overrides}) if chained else (
            pathlib.Path(src) / io.FILE_NAME if pathlib.Path(src).is_dir() else pathlib.Path(src), overrides)
        rel = os.path.relpath(os.path.abspath(source), os.path.abspath(out))  # symlinks kept as named
        (out / io.FILE_NAME).unlink(missing_ok=True)  # a stale copy would shadow the link
        spec = {"source": rel, "sampler": overrides, "link": True}
        (out / io.VARIANT).write_text(json.dumps(spec, indent=2) + "\n")
        return out / io.VARIANT
    path = io.save_generator(out / io.FILE_NAME, params, stats, cfg)
    (out / io.VARIANT).write_text(json.dumps({"source": str(src), "sampler": overrides}, indent=2) + "\n")
    return path


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("src", help="a generator run folder or generator.msgpack")
    p.add_argument("--set", required=True, metavar="K=V,...", help="sampler settings, e.g. warm_start=0")
    p.add_argument("--out", required=True, help="the folder to write generator.msgpack into")
    p.add_argument("--link", action="store_true", help="write only variant.json, pointing at the source")
    a = p.parse_args(argv)
    try:
        overrides = loop.sampler_overrides(a.set)
        if not overrides:
            p.error("--set names no sampler setting")
        path = write_variant(a.src, overrides, a.out, link=a.link)
    except (ValueError, FileNotFoundError) as e:
        raise SystemExit(f"generator_variant: {e}") from None
    print(f"wrote {path} ({', '.join(f'{k}={v}' for k, v in overrides.items())})")


if __name__ == "__main__":
    main()
