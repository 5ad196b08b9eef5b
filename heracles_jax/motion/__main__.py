"""CLI: ``python -m heracles_jax.motion build SRC... --out LIB.npz`` and ``... info LIB.npz``.

Exit status: 0 on success, 1 on a bad motion file or another error (message on stderr).
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import defaultdict

import numpy as np

from heracles_jax.motion import formats, process


def _table(names, cats, lengths, fps: float, bin_frames: int) -> str:
    from heracles_jax.motion.library import make_bins

    per = defaultdict(lambda: [0, 0, 0])
    bins = make_bins(lengths, bin_frames)[2]
    nb = np.bincount(bins, minlength=len(lengths))
    for c, n, b in zip(cats, lengths, nb):
        per[c][0] += 1
        per[c][1] += int(n)
        per[c][2] += int(b)
    lines = [f"{'category':16s} {'clips':>5s} {'frames':>9s} {'seconds':>9s} {'bins':>6s}"]
    for c in sorted(per, key=lambda k: -per[k][1]):
        k, n, b = per[c]
        lines.append(f"{c:16s} {k:5d} {n:9d} {n / fps:9.1f} {b:6d}")
    total = int(np.sum(lengths))
    lines.append(f"{'total':16s} {len(names):5d} {total:9d} {total / fps:9.1f} {int(nb.sum()):6d}")
    lines.append(f"fps {fps:g}, bin {bin_frames} frames ({bin_frames / fps:g} s)")
    return "\n".join(lines)


def _clip_lines(names, cats, lengths, fps: float) -> str:
    return "\n".join(
        f"  {n:40s} {c:16s} {int(k):7d} frames {k / fps:8.1f} s" for n, c, k in zip(names, cats, lengths)
    )


def cmd_build(a: argparse.Namespace) -> int:
    from heracles_jax.motion.build import BuildConfig, build_library
    from heracles_jax.motion.library import save_library

    cfg = BuildConfig(
        fps=a.fps,
        bin_seconds=a.bin_seconds,
        source_fps=a.source_fps,
        skip_bad=a.skip_bad,
        interp=a.interp,
        fk=a.fk,
        mirror=tuple(a.mirror),
        floor=tuple(a.floor),
    )
    t0 = time.perf_counter()
    lib, meta, report = build_library(a.sources, cfg)
    t1 = time.perf_counter()
    path = save_library(a.out, lib, meta)
    t2 = time.perf_counter()
    print(report.summary())
    print(
        _table(meta.clip_names, meta.clip_categories, np.asarray(lib.clip_length), meta.fps, meta.bin_frames)
    )
    size = path.stat().st_size
    print(
        f"built {lib.num_frames} frames in {t1 - t0:.1f} s; wrote {path} ({size / 2**20:.2f} MiB) in "
        f"{t2 - t1:.1f} s"
    )
    return 0


def cmd_info(a: argparse.Namespace) -> int:
    from heracles_jax.motion import is_cache_file

    if len(a.sources) == 1 and is_cache_file(a.sources[0]):
        from heracles_jax.motion.library import read_cache_qpos

        _, h = read_cache_qpos(a.sources[0])
        names, cats, lengths, fps, bf = (
            h["clip_names"],
            h["clip_categories"],
            h["clip_length"],
            h["fps"],
            h["bin_frames"],
        )
    else:
        from heracles_jax.motion.build import BuildConfig, load_clips

        cfg = BuildConfig(fps=a.fps, bin_seconds=a.bin_seconds, source_fps=a.source_fps, skip_bad=a.skip_bad)
        clips, report = load_clips(a.sources, cfg)
        print(report.summary())
        names, cats = [c.name for c in clips], [c.category for c in clips]
        lengths, fps, bf = [len(c.qpos) for c in clips], cfg.fps, cfg.bin_frames
    if a.clips:
        print(_clip_lines(names, cats, lengths, fps))
    print(_table(names, cats, np.asarray(lengths), fps, bf))
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m heracles_jax.motion", description=__doc__)
    sub = p.add_subparsers(dest="cmd", required=True)
    for name in ("build", "info"):
        s = sub.add_parser(name)
        s.add_argument("sources", nargs="+", help="motion files or folders (info: also a library cache)")
        s.add_argument("--fps", type=float, default=process.CONTROL_FPS, help="library (control) rate")
        s.add_argument("--bin-seconds", type=float, default=1.0, help="adaptive-sampling bin length (s)")
        s.add_argument(
            "--source-fps",
            type=float,
            default=None,
            help=f"rate of files that carry none (CSV default {formats.CSV_DEFAULT_FPS:g})",
        )
        s.add_argument("--skip-bad", action="store_true", help="skip bad files (listed) instead of stopping")
        if name == "build":
            s.add_argument("--out", required=True, help="output cache file (.npz)")
            s.add_argument("--interp", choices=("linear", "cubic"), default="linear")
            s.add_argument("--fk", choices=("mjx", "host"), default="mjx")
            s.add_argument("--mirror", nargs="*", default=[], metavar="PATTERN",
                           help="clip-name patterns (e.g. 'fallAndGetUp*') also added left-right mirrored, as "
                                "NAME_mirror (heracles_jax.motion.mirror)")
            s.add_argument("--floor", nargs="*", default=[], metavar="PATTERN",
                           help="clip-name patterns (e.g. '*' or 'fallAndGetUp*') whose frames that sink below the "
                                "floor are lifted onto it (heracles_jax.motion.floor)")
        else:
            s.add_argument("--clips", action="store_true", help="also list every clip")
    a = p.parse_args(argv)
    try:
        return cmd_build(a) if a.cmd == "build" else cmd_info(a)
    except Exception as e:  # noqa: BLE001 - the CLI reports every failure as one line and a non-zero status
        print(f"error: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
