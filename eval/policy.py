"""Loading what the evaluator runs: tracker artifacts (`policy.msgpack`), generator artifacts
(`generator.msgpack`), and method specs naming them.

A method is a tracker, optionally driven by a generator (Heracles mode). On the command line:

    NAME=TRACKER[+GENERATOR][@key=value,...]

e.g. `iFSQ=checkpoints/tracker/policy.msgpack`, `Heracles=ckpt/tracker/policy.msgpack+ckpt/generator`,
`w/o warm start=ckpt/tracker/policy.msgpack+ckpt/generator@warm_start=0`. Options override the generator's
sampler (warm_start, inpaint, noise_scale, steps, t_start, fixed_noise) or the closed loop (replan_every,
lookahead; gate_height / gate_tilt: eval.heracles.GatedPlanner (MethodSpec.gate), generator only off the
reference) or the physics, for any method (solver_iterations, ls_iterations: the Newton budget of the
evaluating simulator, both together; the evaluators' `--solver I,LS` sets them for every method).

Either part may be an exported ONNX graph (`python -m eval.export`, run by onnxruntime; `eval.onnx_policy`):
`iFSQ-onnx=onnx:policy.onnx`, `Heracles-onnx=onnx:policy.onnx+onnx:generator.onnx` (a path ending in
`.onnx` needs no prefix). An exported generator has its sampler baked in: sampler options are refused.
"""

from __future__ import annotations

import copy
import dataclasses
import pathlib
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from heracles_jax import checkpoint

SAMPLER_KEYS = ("warm_start", "inpaint", "noise_scale", "steps", "t_start", "fixed_noise")
LOOP_KEYS = ("replan_every", "lookahead", "gate_height", "gate_tilt")  # gate_*: eval.heracles.GatedPlanner
PHYSICS_KEYS = ("solver_iterations", "ls_iterations")  # robot.load_mj_model(solver=...), trackers too
ONNX_PREFIX = "onnx:"


@dataclasses.dataclass(frozen=True)
class MethodSpec:
    """A named tracker (+ generator) with overrides; picklable (paths only)."""

    name: str
    tracker: str
    generator: str | None = None
    options: tuple[tuple[str, Any], ...] = ()

    @property
    def heracles(self) -> bool:
        return self.generator is not None

    def option(self, key: str, default: Any = None) -> Any:
        return dict(self.options).get(key, default)

    def sampler_overrides(self) -> dict[str, Any]:
        return {k: v for k, v in self.options if k in SAMPLER_KEYS}

    def gate(self) -> tuple[float, float] | None:
        """(height m, tilt rad) of eval.heracles.GatedPlanner when either option is given (the other is then
        inf: never trips), else None (the generator replans always)."""
        h, a = self.option("gate_height"), self.option("gate_tilt")
        if h is None and a is None:
            return None
        return (float("inf") if h is None else float(h), float("inf") if a is None else float(a))

    def solver(self) -> tuple[int, ...]:
        """(iterations, ls_iterations) of the evaluating simulator's Newton solver; () = the model's."""
        it, ls = self.option("solver_iterations"), self.option("ls_iterations")
        return () if it is None else (int(it), int(ls))

    def with_solver(self, solver) -> MethodSpec:
        """This method evaluated with another solver budget ((iterations, ls_iterations); () = the model's)."""
        kept = tuple((k, v) for k, v in self.options if k not in PHYSICS_KEYS)
        return dataclasses.replace(self, options=kept + (tuple(zip(PHYSICS_KEYS, solver)) if solver else ()))


def _value(text: str) -> Any:
    low = text.strip().lower()
    if low in ("true", "yes", "on"):
        return True
    if low in ("false", "no", "off"):
        return False
    try:
        return int(text)
    except ValueError:
        pass
    try:
        return float(text)
    except ValueError:
        return text


def parse_method(spec: str) -> MethodSpec:
    """`NAME=TRACKER[+GENERATOR][@k=v,...]` -> MethodSpec (see the module docstring)."""
    if "=" not in spec:
        raise ValueError(f"method {spec!r}: expected NAME=TRACKER[+GENERATOR][@key=value,...]")
    name, rest = spec.split("=", 1)
    name = name.strip()
    opts: list[tuple[str, Any]] = []
    if "@" in rest:
        rest, o = rest.rsplit("@", 1)
        for kv in filter(None, o.split(",")):
            if "=" not in kv:
                raise ValueError(f"method {name!r}: option {kv!r} is not key=value")
            k, v = kv.split("=", 1)
            k = k.strip()
            if k not in SAMPLER_KEYS + LOOP_KEYS + PHYSICS_KEYS:
                raise ValueError(f"method {name!r}: unknown option {k!r} "
                                 f"(known: {SAMPLER_KEYS + LOOP_KEYS + PHYSICS_KEYS})")
            val = _value(v)
            if k in ("warm_start", "inpaint", "fixed_noise"):
                val = bool(val)
            elif k in PHYSICS_KEYS and (isinstance(val, bool) or not isinstance(val, int) or val < 1):
                raise ValueError(f"method {name!r}: option {k}={v.strip()!r} is not an integer >= 1")
            elif k in LOOP_KEYS and (isinstance(val, (bool, str))
                                     or (k in ("replan_every", "lookahead") and not isinstance(val, int))):
                kind = "an integer" if k in ("replan_every", "lookahead") else "a number"
                raise ValueError(f"method {name!r}: option {k}={v.strip()!r} is not {kind}")
            opts.append((k, val))
    tracker, _, gen = rest.partition("+")
    if not name or not tracker:
        raise ValueError(f"method {spec!r}: empty name or tracker path")
    if [k for k, _ in opts if k not in PHYSICS_KEYS] and not gen:
        raise ValueError(f"method {name!r}: generator options given without a generator")
    if len({k for k, _ in opts if k in PHYSICS_KEYS}) == 1:
        raise ValueError(f"method {name!r}: give solver_iterations and ls_iterations together")
    baked = [k for k, _ in opts if k in SAMPLER_KEYS]
    if baked and is_onnx(gen.strip()):
        raise ValueError(f"method {name!r}: sampler options {baked} cannot change an exported generator "
                         "(its sampler is inside the ONNX graph; export another one)")
    return MethodSpec(name=name, tracker=tracker.strip(), generator=gen.strip() or None, options=tuple(opts))


def is_onnx(path: str | pathlib.Path | None) -> bool:
    """Whether a method part names an exported ONNX graph (`onnx:` prefix or a `.onnx` file)."""
    return path is not None and (str(path).startswith(ONNX_PREFIX) or str(path).endswith(".onnx"))


def _artifact(path: str | pathlib.Path, name: str) -> pathlib.Path:
    text = str(path)
    onnx = is_onnx(text)
    p = pathlib.Path(text.removeprefix(ONNX_PREFIX))
    return p / (pathlib.Path(name).stem + ".onnx" if onnx else name) if p.is_dir() else p


def tracker_file(path: str | pathlib.Path) -> pathlib.Path:
    """A policy.msgpack path from a file or a run folder (`onnx:FILE`: the .onnx file; `onnx:DIR`:
    DIR/policy.onnx)."""
    return _artifact(path, "policy.msgpack")


def generator_file(path: str | pathlib.Path) -> pathlib.Path:
    """A generator.msgpack path from a file or a run folder (a `--link` variant folder: its source;
    `onnx:`: as `tracker_file`)."""
    if not is_onnx(path):
        from heracles_jax.generator import io

        link = io.linked_source(path)
        if link is not None:
            return link[0]
    return _artifact(path, "generator.msgpack")


@dataclasses.dataclass(frozen=True)
class Tracker:
    """A loaded tracker: config (train.tracker.TrackerConfig), params, normalizer, policy function."""

    path: str
    cfg: Any
    params: Any
    normalizer: Any
    policy_fn: Callable[..., jax.Array]  # (params, normalizer, obs) -> action mean

    @property
    def env_cfg(self) -> Any:
        return self.cfg.env


def load_tracker(path: str | pathlib.Path, solver=()) -> Tracker:
    """Load a tracker artifact written by train.tracker (`<run>/policy.msgpack`) and rebuild its actor;
    an `onnx:` path gives an `eval.onnx_policy.OnnxTracker` (same interface). `solver` ((iterations,
    ls_iterations), MethodSpec.solver) sets the Newton budget of the env config it is evaluated in."""
    if solver:
        return with_env_solver(load_tracker(path), solver)
    if is_onnx(path):
        from eval.onnx_policy import OnnxTracker

        return OnnxTracker(tracker_file(path))  # type: ignore[return-value]
    from train.tracker_config import load_policy_file

    p = tracker_file(path)
    cfg, params, normalizer, policy = load_policy_file(p)
    return Tracker(path=str(p), cfg=cfg, params=params, normalizer=normalizer, policy_fn=policy)


def with_env_solver(tracker: Any, solver) -> Any:
    """A shallow copy of `tracker` whose env config runs the Newton solver with `solver` = (iterations,
    ls_iterations) (the simulators of both evaluators read it: robot.load_mj_model(solver=...))."""
    from heracles_jax import robot

    cfg = tracker.cfg
    new_cfg = dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, solver=robot.check_solver(solver)))
    out = copy.copy(tracker)
    object.__setattr__(out, "cfg", new_cfg)  # Tracker is frozen; the copy is new, nothing else sees it
    return out


def tracker_key(spec: MethodSpec) -> str:
    """What identifies a loaded tracker of `spec`: its file and the solver budget it is evaluated with."""
    solver = spec.solver()
    return str(tracker_file(spec.tracker).resolve()) + (f"@solver={solver[0]},{solver[1]}" if solver else "")


def check_normalizer(tracker: Tracker, obs: dict[str, Any]) -> None:
    """Raise a clear error when the tracker's normalizer does not cover the obs the evaluator builds."""
    if tracker.normalizer is None:
        return
    mean = tracker.normalizer.mean
    missing = [k for k in obs if k not in mean and k not in tracker.cfg.ppo.normalizer_skip_keys]
    bad = [f"{k}: obs {tuple(np.shape(obs[k]))} vs normalizer {tuple(np.shape(mean[k]))}"
           for k in obs if k in mean and tuple(np.shape(obs[k])) != tuple(np.shape(mean[k]))]
    if missing or bad:
        raise ValueError(f"{tracker.path}: normalizer does not match the evaluator's observation "
                         f"(missing keys {missing}; shape mismatches {bad}) - trained with another env "
                         "config?")


@dataclasses.dataclass(frozen=True)
class Generator:
    """A loaded generator: params, normalization stats, config (sampler overrides applied)."""

    path: str
    params: Any
    stats: Any
    cfg: Any  # heracles_jax.generator.config.GeneratorConfig


def load_generator(path: str | pathlib.Path, sampler_overrides: dict[str, Any] | None = None) -> Generator:
    """Load `generator.msgpack` (file, run folder or `train.generator_variant --link` folder) and apply
    sampler overrides (ablations); an `onnx:` path gives an `eval.onnx_policy.OnnxGenerator` (same
    interface, sampler fixed in the graph)."""
    if is_onnx(path):
        from eval.onnx_policy import OnnxGenerator

        if sampler_overrides:
            raise ValueError(f"{path}: sampler options {sorted(sampler_overrides)} cannot change an exported "
                             "generator")
        return OnnxGenerator(generator_file(path))  # type: ignore[return-value]
    from heracles_jax.generator import io, loop

    params, stats, cfg = io.load_generator(path)  # a --link variant folder: its settings already in cfg
    cfg = loop.with_sampler(cfg, sampler_overrides or {})
    return Generator(path=str(path), params=params, stats=stats, cfg=cfg)


def export_untrained_tracker(path: str | pathlib.Path, policy: str = "ifsq", seed: int = 0,
                             clip_names: tuple[str, ...] = (), preset: str = "smoke") -> pathlib.Path:
    """A tracker of a train.tracker preset with freshly initialized parameters and an empty normalizer,
    written by the same export as train.tracker (tests and speed measurements: no training)."""
    from eval.observe import Observer, frames_to_rows, window_indices
    from heracles_jax import networks
    from heracles_jax import normalizer as norm_lib
    from heracles_jax.motion import process
    from train import tracker as tt

    cfg = tt.TrackerConfig.preset_config(preset, policy)
    obsr = Observer(cfg.env)
    nf = {k: np.zeros((1,) + s, np.float32) for k, s in _frame_shapes().items()}
    frames, win = frames_to_rows({k: nf[k] for k in process.FRAME_FIELDS})
    shapes, _ = jax.eval_shape(lambda *a: obsr.observe(*a, reset=True), jnp.zeros(obsr.sim_layout.size),
                               frames[0], win[window_indices(0, 1, cfg.env.window)], jnp.zeros(29),
                               jnp.zeros((cfg.env.history, 93)))
    obs = {k: jnp.zeros(v.shape, v.dtype) for k, v in shapes.items()}
    actor, _ = networks.make_tracker_networks(cfg.net)
    normalizer = norm_lib.init(obs, cfg.ppo.normalizer_config)
    nobs = norm_lib.normalize(normalizer, obs, cfg.ppo.normalizer_config)
    params = actor.init(jax.random.PRNGKey(seed), nobs)
    conf = checkpoint.config_to_dict(cfg)
    conf["motion_clips"] = list(clip_names)
    return checkpoint.export_policy(tracker_file(path) if str(path).endswith(".msgpack") else
                                    pathlib.Path(path) / "policy.msgpack", params, normalizer, conf)


def _frame_shapes() -> dict[str, tuple[int, ...]]:
    from eval.observe import FRAME

    return dict(FRAME.fields)


def export_untrained_generator(path: str | pathlib.Path, preset: str = "smoke", state_dim: int = 38,
                               seed: int = 0) -> pathlib.Path:
    """A generator with freshly initialized parameters (adaLN-Zero: the velocity field is exactly 0) and
    identity normalization, written by the generator's own `save_generator`."""
    from heracles_jax.generator import flow, io
    from heracles_jax.generator.config import GeneratorConfig
    from heracles_jax.generator.dataset import NormStats

    cfg = GeneratorConfig.preset(preset, state_dim)
    opt = flow.make_optimizer(cfg.train, 1)
    state = flow.init_train_state(cfg, opt, seed)
    return io.save_generator(path, state.params, NormStats.identity(cfg), cfg)
