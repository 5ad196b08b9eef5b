"""Exported (ONNX) trackers and generators as evaluator methods: `NAME=onnx:policy.onnx[+onnx:generator.onnx]`.

The files are the graphs `python -m eval.export` writes (`eval.export`, `eval.export_generator`), run by
onnxruntime (one thread per session, as one evaluator worker per core). The wrappers have the interface of
`eval.policy.Tracker` / `Generator`, so `eval.rollout.Runner` and `eval.heracles.Planner` run them with
their own observation, buffer and metric code:
- `OnnxTracker.host_actions(flat_obs)`: the Runner's jitted step builds the observation as for a JAX tracker
  and returns it flattened (`OnnxTracker.flatten`: the actor's keys in the graph's `observation_names`
  order, each row-major, = `eval.export.flatten_obs`); onnxruntime then computes `actions` on the host (the
  normalizer is inside the graph: `params` and `normalizer` are None). `time_step` is fed 0: `actions` does
  not read it (it only indexes the graph's reference outputs, which the evaluator does not use).
  `policy_fn(params, normalizer, obs)` gives the same inside jit (a host callback; ~0.3 ms more per step).
- `OnnxGenerator.plan_rows(robot_state, target_row, seed, t, lookahead)`: the Planner's replan, with the
  sampler's noise drawn from the episode key exactly as the JAX planner draws it
  (`eval.export_generator.noise_for`) and fed to the graph.
The tracker's env config (observation layout, substeps) comes from the graph's metadata (`env_config`,
written by `eval.export`; older files: rebuilt from `observation_shapes` with the default env config); the
generator's sizes and sampler from its metadata (the sampler is inside the graph: no overrides).
"""

from __future__ import annotations

import ast
import dataclasses
import json
import pathlib
import re
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from envs.config import EnvConfig
from eval.export import ENV_KEYS
from eval.export_generator import INPUTS as GENERATOR_INPUTS
from eval.observe import WIN
from heracles_jax import networks, robot
from heracles_jax.generator import flow

TRACKER_INPUTS = ("obs", "time_step")
PLAN_FIELDS = ("root_pos", "root_quat", "joint_pos", "joint_vel", "root_linvel_b", "root_angvel_b")  # outputs


def session(path: str | pathlib.Path, kind: str, inputs: Sequence[str]) -> tuple[Any, dict[str, str]]:
    """(onnxruntime session, metadata_props) of `path`; ValueError naming the file for a missing
    onnxruntime, an unreadable file or a graph with other inputs than `inputs`."""
    p = pathlib.Path(path)
    try:
        import onnxruntime as ort
    except ImportError as e:
        raise ValueError(f"{p}: ONNX methods need onnxruntime ({e}): make install (README, Deploy)") from e
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no such file")
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = opts.inter_op_num_threads = 1  # one core per evaluator worker
    opts.log_severity_level = 3
    try:
        sess = ort.InferenceSession(str(p), opts, providers=["CPUExecutionProvider"])
    except Exception as e:  # noqa: BLE001 - onnxruntime raises its own types (InvalidProtobuf, Fail, ...)
        raise ValueError(f"{p}: not a readable ONNX model ({type(e).__name__}: {e})") from e
    got = tuple(i.name for i in sess.get_inputs())
    if got != tuple(inputs):
        raise ValueError(f"{p}: not an exported {kind} graph (inputs {list(got)}, expected {list(inputs)}; "
                         f"write it with python -m eval.export --{kind})")
    return sess, dict(sess.get_modelmeta().custom_metadata_map)


def _meta(meta: dict[str, str], key: str, path: str) -> str:
    if key not in meta:
        raise ValueError(f"{path}: metadata_props has no {key!r} (not written by python -m eval.export?)")
    return meta[key]


# ---------------------------------------------------------------------------------------------------------
# tracker


@dataclasses.dataclass(frozen=True)
class _Net:
    policy: str  # a networks.POLICY_OBS_KEYS kind with the graph's observation keys


@dataclasses.dataclass(frozen=True)
class OnnxTrackerConfig:
    """What the Runner reads of a tracker config (`TrackerConfig.policy`, `.env`, `.net.policy`)."""

    policy: str
    env: EnvConfig
    net: _Net


def obs_layout(meta: dict[str, str], path: str) -> dict[str, tuple[int, ...]]:
    """The graph's observation keys and their shapes (one sample), in the flat `obs` order."""
    names = _meta(meta, "observation_names", path).split(",")
    shapes = _meta(meta, "observation_shapes", path).split(",")
    try:
        out = {n: tuple(int(x) for x in s.split("x")) for n, s in zip(names, shapes, strict=True)}
    except ValueError as e:
        raise ValueError(f"{path}: observation_names / observation_shapes do not parse ({e})") from e
    return out


def env_config(meta: dict[str, str], shapes: dict[str, tuple[int, ...]], path: str) -> EnvConfig:
    """The observation-relevant env config: metadata `env_config` (JSON), else from the obs shapes."""
    if "env_config" in meta:
        try:
            kw = {k: v for k, v in json.loads(meta["env_config"]).items() if k in ENV_KEYS}
            return EnvConfig(**kw)
        except (ValueError, TypeError) as e:
            raise ValueError(f"{path}: metadata env_config is not an env config ({e})") from e
    kw: dict[str, Any] = dict(bm_obs="bm" in shapes)
    if "proprio_hist" in shapes:
        kw["history"] = shapes["proprio_hist"][0]
    if "ref_window" in shapes:
        kw["window"], kw["height_obs"] = shapes["ref_window"][0], shapes["ref_window"][1] > 41
    return EnvConfig(**kw)


def _net_kind(names: Sequence[str], path: str) -> str:
    for kind, keys in networks.POLICY_OBS_KEYS.items():
        if tuple(keys) == tuple(names):
            return kind
    raise ValueError(f"{path}: observation_names {list(names)} match no tracker kind "
                     f"({ {k: list(v) for k, v in networks.POLICY_OBS_KEYS.items()} })")


class OnnxTracker:
    """An exported tracker graph behind the `eval.policy.Tracker` interface (module docstring)."""

    params = None
    normalizer = None

    def __init__(self, path: str | pathlib.Path):
        self.path = str(path)
        self.session, self.meta = session(path, "tracker", TRACKER_INPUTS)
        outs = [o.name for o in self.session.get_outputs()]
        if not outs or outs[0] != "actions":
            raise ValueError(f"{path}: first output is {outs[:1]}, expected 'actions'")
        self.obs_shapes = obs_layout(self.meta, self.path)
        self.obs_dim = int(self.session.get_inputs()[0].shape[-1])
        want = sum(int(np.prod(s)) for s in self.obs_shapes.values())
        if want != self.obs_dim:
            raise ValueError(f"{path}: observation_shapes give {want} values, the obs input has {self.obs_dim}")
        self.num_actions = int(self.session.get_outputs()[0].shape[-1])
        if self.num_actions != robot.NUM_JOINTS:
            raise ValueError(f"{path}: {self.num_actions} actions, the G1 has {robot.NUM_JOINTS} joints")
        env = env_config(self.meta, self.obs_shapes, self.path)
        self.cfg = OnnxTrackerConfig(policy=_meta(self.meta, "policy", self.path), env=env,
                                     net=_Net(_net_kind(list(self.obs_shapes), self.path)))
        self._time_step = np.zeros((1, 1), np.float32)

    @property
    def env_cfg(self) -> EnvConfig:
        return self.cfg.env

    def host_actions(self, flat_obs: np.ndarray) -> np.ndarray:
        """onnxruntime: flat obs (OBS_DIM,) -> actions (29,) float32."""
        feed = {"obs": np.asarray(flat_obs, np.float32).reshape(1, self.obs_dim), "time_step": self._time_step}
        return self.session.run(["actions"], feed)[0].reshape(self.num_actions).astype(np.float32)

    def flatten(self, obs: dict[str, jax.Array]) -> jax.Array:
        """The observation dict -> the graph's flat obs (traceable); ValueError on a layout mismatch."""
        bad = {k: (tuple(np.shape(obs[k])) if k in obs else None, s) for k, s in self.obs_shapes.items()
               if k not in obs or tuple(np.shape(obs[k])) != s}
        if bad:
            raise ValueError(f"{self.path}: the evaluator's observation does not match the graph's layout "
                             f"(key: (evaluator shape, graph shape) {bad})")
        return jnp.concatenate([jnp.reshape(obs[k], (-1,)) for k in self.obs_shapes]).astype(jnp.float32)

    def policy_fn(self, params: Any, normalizer: Any, obs: dict[str, jax.Array]) -> jax.Array:
        """(params, normalizer, obs) -> action mean, like the JAX tracker's (both arguments unused)."""
        out = jax.ShapeDtypeStruct((self.num_actions,), jnp.float32)
        return jax.pure_callback(self.host_actions, out, self.flatten(obs), vmap_method="sequential")


# ---------------------------------------------------------------------------------------------------------
# generator


def _sampler(text: str, path: str):
    """`SamplerConfig(...)` repr (metadata `sampler`) -> SamplerConfig."""
    from heracles_jax.generator.config import SamplerConfig

    try:
        return SamplerConfig(**{k: ast.literal_eval(v) for k, v in re.findall(r"(\w+)=([^,)]+)", text)})
    except (TypeError, ValueError, SyntaxError) as e:
        raise ValueError(f"{path}: metadata sampler {text!r} is not a sampler config ({e})") from e


def generator_config(meta: dict[str, str], path: str):
    """A GeneratorConfig with the exported graph's sizes and sampler (what the closed loop reads)."""
    from heracles_jax.generator.config import GeneratorConfig, ModelConfig

    try:
        ints = {k: int(_meta(meta, k, path)) for k in ("state_dim", "horizon_frames", "num_keyframes")}
        fps = float(_meta(meta, "fps", path))
        model = dataclasses.replace(ModelConfig(), cond_time=_meta(meta, "cond_time", path) == "True")
        return GeneratorConfig(name="onnx", fps=fps, model=model, sampler=_sampler(meta.get("sampler", ""), path),
                               **ints)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{path}: generator metadata does not parse ({e})") from e


class OnnxGenerator:
    """An exported replan graph behind the `eval.policy.Generator` interface, plus `plan_rows`."""

    params = None
    stats = None

    def __init__(self, path: str | pathlib.Path):
        self.path = str(path)
        self.session, self.meta = session(path, "generator", GENERATOR_INPUTS)
        self.cfg = generator_config(self.meta, self.path)
        self.output_names = [o.name for o in self.session.get_outputs()]
        if len(self.output_names) != len(PLAN_FIELDS):
            raise ValueError(f"{path}: {len(self.output_names)} outputs, expected {len(PLAN_FIELDS)} plan fields")
        c = self.cfg
        # the sampler's draw, as the JAX planner's (= eval.export_generator.noise_for)
        self._noise = jax.jit(lambda seed, t: jax.random.normal(flow.episode_key(seed, t, c.sampler),
                                                                (1, c.num_keyframes, c.state_dim)))

    def run(self, *inputs: np.ndarray) -> tuple[np.ndarray, ...]:
        """onnxruntime: the graph's inputs (GENERATOR_INPUTS order) -> the plan fields (PLAN_FIELDS order)."""
        feed = {k: np.asarray(v, np.float32) for k, v in zip(GENERATOR_INPUTS, inputs)}
        return tuple(o.astype(np.float32) for o in self.session.run(self.output_names, feed))

    def plan_rows(self, robot_state: Any, target_row: np.ndarray, seed: int, t: int,
                  lookahead: float | None = None) -> np.ndarray:
        """The replan at step t of an episode with `seed` (eval.heracles.Planner's jitted plan, through the
        graph): robot state (numpy RobotState), target WIN row -> dense WIN rows (H + 1, 71)."""
        c = self.cfg
        ref = WIN.unpack(np.asarray(target_row, np.float32))
        ell = np.full((1,), c.horizon_frames if lookahead is None else lookahead, np.float32)
        noise = np.asarray(self._noise(np.int32(seed), np.int32(t)))
        outs = self.run(robot_state.root_pos, robot_state.root_quat, robot_state.joint_pos, ref["root_pos"],
                        ref["root_quat"], ref["joint_pos"], ref["root_linvel_b"], ell, noise)
        return WIN.pack(dict(zip(PLAN_FIELDS, outs)), (c.horizon_frames + 1,))
