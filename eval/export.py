"""ONNX export of a tracker (and a generator's replan step): `python -m eval.export`.

    python -m eval.export --tracker checkpoints/tracker --out policy.onnx \\
        [--motion data_cache/test_real.npz --clip NAME]           # default: synthetic corpus, first clip
    python -m eval.export --generator checkpoints/generator --out generator.onnx

Tracker graph, laid out like BeyondMimic's / mjlab's motion-tracking exporters (jax2onnx, fixed shapes, the
observation normalizer inside the graph):
  inputs   obs (1, OBS_DIM) float32: the actor's observation keys (`ACTOR_OBS`, in that order), each
           flattened row-major: ifsq = proprio_hist (10 x 93, oldest step first) then ref_window (10 x 41,
           the current reference frame first); mlp = bm (160);
           time_step (1, 1) float32: the reference frame index (floored, clamped to [0, T - 1]).
  outputs  actions (1, 29) (joint targets are default_joint_pos + action_scale * actions), then the exported
           clip's reference frame at time_step: joint_pos, joint_vel (1, 29), body_pos_w, body_lin_vel_w,
           body_ang_vel_w (1, 14, 3), body_quat_w (1, 14, 4) wxyz, world frame, bodies in body_names order.
  metadata_props (strings, lists comma-separated): see `tracker_metadata`.
Generator graph (`eval.export_generator`): one replan step, robot state + reference frame + noise ->
dense frames.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from eval.observe import obs_keys_needed
from eval.policy import Tracker, load_tracker
from heracles_jax import cli, observations, robot

OPSET = 17
# The env config fields the evaluator's observation and control step read (metadata `env_config`, JSON).
ENV_KEYS = ("substeps", "history", "window", "height_obs", "bm_obs", "anchor_frame", "contact_margin")
REF_OUTPUTS = ("joint_pos", "joint_vel", "body_pos_w", "body_quat_w", "body_lin_vel_w", "body_ang_vel_w")
_LIB_FIELDS = dict(joint_pos="joint_pos", joint_vel="joint_vel", body_pos_w="body_pos", body_quat_w="body_quat",
                   body_lin_vel_w="body_linvel", body_ang_vel_w="body_angvel")
# What one row of each actor observation key holds (observations.py), for the metadata and the README.
OBS_TERMS = {
    "proprio_hist": "projected_gravity:3 root_ang_vel_b:3 joint_pos_rel:29 joint_vel:29 last_action:29",
    "ref_window": "ref_root_lin_vel_b:3 ref_root_ang_vel_b:3 root_rot_error_rot6d:6 ref_joint_pos:29",
    "bm": "ref_joint_pos:29 ref_joint_vel:29 anchor_pos_b:3 anchor_rot6d:6 root_lin_vel_b:3 "
          "root_ang_vel_b:3 joint_pos_rel:29 joint_vel:29 last_action:29",
}


def require_deploy() -> None:
    """One clear error when the [deploy] packages are missing."""
    missing = []
    for mod in ("jax2onnx", "onnx", "onnxruntime"):
        try:
            __import__(mod)
        except ImportError:
            missing.append(mod)
    if missing:
        raise cli.BadInputError(f"ONNX export needs {', '.join(missing)}: make install (or see README, Deploy)")


def actor_obs_shapes(trk: Tracker) -> dict[str, tuple[int, ...]]:
    """Shapes (one sample) of the actor's observation keys, in the flat `obs` order."""
    e = trk.env_cfg
    shapes = dict(proprio_hist=(e.history, observations.PROPRIO_DIM),
                  ref_window=(e.window, observations.REF_DIM + int(e.height_obs)), bm=(160,))
    return {k: shapes[k] for k in obs_keys_needed(trk.cfg.policy)}


def flatten_obs(obs: dict[str, Any], shapes: dict[str, tuple[int, ...]]) -> np.ndarray:
    """Observation dict (one sample) -> the graph's flat `obs` row (1, OBS_DIM) float32."""
    return np.concatenate([np.asarray(obs[k], np.float32).reshape(-1) for k in shapes])[None]


def _unflatten(flat: jax.Array, shapes: dict[str, tuple[int, ...]]) -> dict[str, jax.Array]:
    out, o = {}, 0
    for k, s in shapes.items():
        n = int(np.prod(s))
        out[k] = flat[:, o:o + n].reshape((flat.shape[0],) + s)
        o += n
    return out


def reference_arrays(motion: Sequence[str] | None, clip: str | None) -> tuple[str, dict[str, np.ndarray]]:
    """(clip name, {output name: (T, ...) float32}) of one clip of a motion library."""
    from heracles_jax.motion import load_motions

    lib, meta = load_motions(list(motion) if motion else None)
    name = clip or meta.clip_names[0]
    if name not in meta.clip_names:
        shown = ", ".join(meta.clip_names[:8]) + (" ..." if meta.num_clips > 8 else "")
        raise cli.BadInputError(f"clip {name!r} is not in the motion library (clips: {shown})")
    c = meta.clip_id(name)
    s, n = int(lib.clip_start[c]), int(lib.clip_length[c])
    return name, {out: np.asarray(getattr(lib, f)[s:s + n], np.float32) for out, f in _LIB_FIELDS.items()}


def tracker_graph(trk: Tracker, ref: dict[str, np.ndarray]):
    """The exported function (obs (1, D), time_step (1, 1)) -> (actions, *REF_OUTPUTS) and its input specs."""
    shapes = actor_obs_shapes(trk)
    dim = sum(int(np.prod(s)) for s in shapes.values())
    consts = {k: jnp.asarray(v) for k, v in ref.items()}
    last = next(iter(ref.values())).shape[0] - 1

    def fn(obs, time_step):
        action = trk.policy_fn(trk.params, trk.normalizer, _unflatten(obs, shapes))
        t = jnp.clip(jnp.floor(time_step[:, 0]), 0, last).astype(jnp.int32)
        return (action, *(jnp.take(consts[k], t, axis=0) for k in REF_OUTPUTS))

    specs = [jax.ShapeDtypeStruct((1, dim), jnp.float32), jax.ShapeDtypeStruct((1, 1), jnp.float32)]
    return fn, specs


def _csv(values) -> str:
    return ",".join(v if isinstance(v, str) else f"{float(v):.9g}" for v in values)


def tracker_metadata(trk: Tracker, clip: str, num_frames: int) -> dict[str, str]:
    """metadata_props: BeyondMimic's keys (robot constants from heracles_jax/robot.py) plus our layout."""
    j = robot.joint_arrays()
    shapes = actor_obs_shapes(trk)
    return dict(
        joint_names=_csv(robot.JOINT_NAMES), joint_stiffness=_csv(j["kp"]), joint_damping=_csv(j["kd"]),
        default_joint_pos=_csv(j["default_joint_pos"]), action_scale=_csv(j["action_scale"]),
        anchor_body_name=robot.ROOT_BODY, body_names=_csv(robot.TRACKED_BODIES),
        observation_names=_csv(shapes), observation_history_lengths=_csv(str(s[0]) if len(s) > 1 else "1"
                                                                         for s in shapes.values()),
        observation_shapes=_csv("x".join(map(str, s)) for s in shapes.values()),
        observation_terms=";".join(f"{k}={OBS_TERMS[k]}" for k in shapes),
        command_names="motion", motion_clip=clip, motion_num_frames=str(num_frames),
        control_dt=f"{1.0 / 50:.9g}", policy=trk.cfg.policy, tracker_path=trk.path,
        env_config=json.dumps({k: getattr(trk.env_cfg, k) for k in ENV_KEYS}),
    )


def _subgraphs(graph):
    for n in graph.node:
        for a in n.attribute:
            yield from ([a.g] if a.HasField("g") else []) + list(a.graphs)


def _names_read(graph) -> set[str]:
    """Every value name read by the nodes of `graph` and of its subgraphs (which may read outer names)."""
    used = {i for n in graph.node for i in n.input} | {o.name for o in graph.output}
    for g in _subgraphs(graph):
        used |= _names_read(g)
    return used


def _drop_unused_initializers(graph) -> None:
    """Remove initializers no node reads (jax2onnx leaves some; onnxruntime warns about each)."""
    used = _names_read(graph)
    keep = [t for t in graph.initializer if t.name in used]
    del graph.initializer[:]
    graph.initializer.extend(keep)
    for g in _subgraphs(graph):
        _drop_unused_initializers(g)


def to_onnx(fn, specs, input_names, output_names, metadata: dict[str, str], out: str | pathlib.Path,
            name: str) -> pathlib.Path:
    """jax2onnx conversion with named inputs/outputs and string metadata_props, saved to `out`."""
    import jax2onnx
    import onnx

    model = jax2onnx.to_onnx(fn, specs, model_name=name, opset=OPSET, input_names=list(input_names),
                             output_names=list(output_names))
    _drop_unused_initializers(model.graph)
    for k, v in metadata.items():
        model.metadata_props.add(key=k, value=v)
    out = pathlib.Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    onnx.save(model, str(out))
    return out


def write_tracker(trk: Tracker, clip: str, ref: dict[str, np.ndarray], out: str | pathlib.Path) -> pathlib.Path:
    """Convert and save the tracker graph (module docstring) for the reference arrays of `clip`."""
    require_deploy()
    fn, specs = tracker_graph(trk, ref)
    meta = tracker_metadata(trk, clip, ref["joint_pos"].shape[0])
    return to_onnx(fn, specs, ("obs", "time_step"), ("actions",) + REF_OUTPUTS, meta, out, "heracles_tracker")


def export_tracker(tracker: str | pathlib.Path, out: str | pathlib.Path, motion: Sequence[str] | None = None,
                   clip: str | None = None) -> pathlib.Path:
    """Load a tracker and write its graph for one clip of `motion` (default: the synthetic corpus)."""
    return write_tracker(load_tracker(tracker), *reference_arrays(motion, clip), out)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m eval.export", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--tracker", help="tracker run folder or policy.msgpack")
    g.add_argument("--generator", help="generator run folder or generator.msgpack")
    p.add_argument("--out", required=True, help="output .onnx file")
    p.add_argument("--motion", nargs="*", default=None, help="motion cache/files (default: synthetic corpus)")
    p.add_argument("--clip", default=None, help="clip of --motion to export (default: the first)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    require_deploy()
    if args.tracker:
        with cli.bad_input((ValueError, OSError, KeyError, TypeError), prefix="--tracker: "):
            trk = load_tracker(args.tracker)
        with cli.bad_input(prefix="--motion: "):
            clip, ref = reference_arrays(args.motion, args.clip)
        path = write_tracker(trk, clip, ref, args.out)
    else:
        from eval import export_generator

        with cli.bad_input((ValueError, OSError, KeyError, TypeError), prefix="--generator: "):
            gen = export_generator.load(args.generator)
        path = export_generator.write_generator(gen, args.out)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(cli.run(main))
