"""Recorded rollouts: what `python -m eval.sim2sim --record N` keeps and `python -m eval.replay` shows.

    RESULTS/trajectories/<method>__<set>__<clip>.npz   one unpushed rollout (compressed, float32):
        qpos      (T, nq)  the robot's qpos at each control frame (T < L when the episode stopped early)
        ref_qpos  (L, nq)  the reference qpos of each frame of the clip
        completed (T,)     the frame passed the CR test (bool)
        fps, method, set, clip
    RESULTS/trajectories/index.json                      {"format": 1, "recordings": [entry, ...]}
        entry: method, set, clip, category, file (name inside the folder), frames, ref_frames, fps, cr, stopped

Only numpy and json here: the replay viewer reads these files without JAX.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import re
import sys
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

FORMAT = 1
DIRNAME = "trajectories"
INDEX = "index.json"
ALL = sys.maxsize  # `--record all`


def parse_count(text: str) -> int:
    """argparse type of `--record`: a clip count >= 0, or `all`."""
    if text.strip().lower() == "all":
        return ALL
    try:
        n = int(text)
    except ValueError:
        n = -1
    if n < 0:
        raise argparse.ArgumentTypeError(f"expected a clip count >= 0 or 'all', got {text!r}")
    return n


def slug(s: str) -> str:
    """A file-name-safe form of a method or clip name."""
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", s).strip("_")


def file_stem(method: str, set_name: str, clip: str) -> str:
    return f"{slug(method)}__{slug(set_name)}__{slug(clip)}"


def save(path: str | pathlib.Path, qpos: np.ndarray, ref_qpos: np.ndarray, completed: np.ndarray, fps: float,
         method: str, set_name: str, clip: str) -> pathlib.Path:
    """Write one recording (see the module docstring); returns its path."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez_compressed(tmp, qpos=np.asarray(qpos, np.float32), ref_qpos=np.asarray(ref_qpos, np.float32),
                        completed=np.asarray(completed, bool), fps=np.float32(fps), method=np.str_(method),
                        set=np.str_(set_name), clip=np.str_(clip))
    os.replace(tmp, path)
    return path


def save_rollout(path: str | pathlib.Path, result: dict[str, Any], clip: Any, method: str,
                 set_name: str) -> pathlib.Path:
    """Save an `eval.rollout.Runner.run` result (recorded with `RolloutConfig(record=True)`) of `clip`."""
    from eval.observe import FRAME

    ref = FRAME.unpack(np.asarray(clip.frames))["qpos"]
    completed = np.asarray(result["errors"])[:, 4] > 0.5
    return save(path, result["qpos"], ref, completed, clip.fps, method, set_name, clip.name)


def load(path: str | pathlib.Path) -> dict[str, Any]:
    """One recording as a dict of arrays; ValueError (naming the file) when it is not one."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: recording not found")
    try:
        with np.load(path, allow_pickle=False) as z:
            out = {k: z[k] for k in ("qpos", "ref_qpos", "completed", "fps")}
    except (OSError, ValueError, KeyError) as e:
        raise ValueError(f"{path}: not a recorded trajectory ({e})") from None
    q, r = out["qpos"], out["ref_qpos"]
    if q.ndim != 2 or r.ndim != 2 or q.shape[1] != r.shape[1] or len(q) == 0 or len(r) == 0:
        raise ValueError(f"{path}: qpos {q.shape} and ref_qpos {r.shape} are not two (T, nq) arrays of one nq")
    if not (np.all(np.isfinite(q)) and np.all(np.isfinite(r))):
        raise ValueError(f"{path}: non-finite qpos")
    out["fps"] = float(out["fps"])
    return out


def index_entry(result: dict[str, Any], ref_frames: int, fps: float) -> dict[str, Any]:
    """The index row of one evaluated job that was recorded (`result['trajectory']` is its file)."""
    return dict(method=result["method"], set=result["set"], clip=result["clip"], category=result.get("category"),
                file=pathlib.Path(result["trajectory"]).name, frames=int(result["simulated"]),
                ref_frames=int(ref_frames), fps=float(fps), cr=float(result["cr"]),
                stopped=bool(result["stopped"]))


def write_index(folder: str | pathlib.Path, entries: Iterable[dict[str, Any]]) -> pathlib.Path:
    folder = pathlib.Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / INDEX
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps({"format": FORMAT, "recordings": list(entries)}, indent=1))
    os.replace(tmp, path)
    return path


def read_index(results: str | pathlib.Path) -> tuple[pathlib.Path, list[dict[str, Any]]]:
    """(trajectories folder, index entries) of an evaluation output folder; errors name the file."""
    results = pathlib.Path(results)
    if not results.is_dir():
        raise FileNotFoundError(f"{results}: results folder not found")
    path = results / DIRNAME / INDEX
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: no recorded rollouts in {results} (record them with "
                                f"python -m eval.sim2sim --record N --out {results})")
    try:
        doc = json.loads(path.read_text())
        entries = doc["recordings"]
        if doc.get("format") != FORMAT or not isinstance(entries, list):
            raise ValueError(f"format {doc.get('format')!r}, expected {FORMAT}")
        for e in entries:
            e["method"], e["set"], e["clip"], e["file"]  # noqa: B018 - the keys every entry needs
    except (ValueError, KeyError, TypeError) as e:
        raise ValueError(f"{path}: not a trajectory index ({type(e).__name__}: {e})") from None
    return path.parent, entries


def select(entries: Sequence[dict[str, Any]], clip: str, method: str | None = None, set_name: str | None = None,
           where: str = "the index") -> list[dict[str, Any]]:
    """The entries of `clip` (optionally of one method / set); ValueError naming `where` (the index file) and
    listing what exists otherwise."""
    of_clip = [e for e in entries if e["clip"] == clip]
    if not of_clip:
        names = sorted({e["clip"] for e in entries})
        shown = ", ".join(names[:12]) + (f", ... ({len(names)} clips)" if len(names) > 12 else "")
        raise ValueError(f"{where}: no recording of clip {clip!r} (recorded: {shown or 'none'}; see --list)")
    out = [e for e in of_clip if (method is None or e["method"] == method)
           and (set_name is None or e["set"] == set_name)]
    if not out:
        want = " and ".join(f"{k} {v!r}" for k, v in (("method", method), ("set", set_name)) if v is not None)
        have = ", ".join(f"{e['method']} / {e['set']}" for e in of_clip)
        raise ValueError(f"{where}: clip {clip!r} has no recording with {want} (recorded method / set: {have})")
    return out


def listing(entries: Sequence[dict[str, Any]]) -> str:
    """A plain-text table of the recordings (`eval.replay --list`)."""
    rows = [("clip", "method", "set", "seconds", "CR %", "fell")]
    for e in entries:
        fps = float(e.get("fps", 50.0))
        rows.append((e["clip"], e["method"], e["set"], f"{e.get('ref_frames', 0) / fps:.1f}",
                     f"{100 * float(e.get('cr', float('nan'))):.1f}", "yes" if e.get("stopped") else "no"))
    w = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    return "\n".join("  ".join(c.ljust(w[i]) for i, c in enumerate(r)).rstrip() for r in rows)
