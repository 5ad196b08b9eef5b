"""MJX plumbing shared by the environment, the benchmarks and the tests.

One control step is `substeps` physics steps (spec §3: 4 × 5 ms at 50 Hz) with the position actuators'
targets held, i.e. PD at 200 Hz inside MuJoCo's actuator model.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from heracles_jax import mjx_warp, robot

IMPLS = ("jax", "warp")
# warp's JaxCallableGraphMode names (mujoco-mjx's put_model graph_mode): who captures the warp step's CUDA graph.
# WARP (mjx's default on a GPU): warp, one graph per set of buffer addresses; WARP_STAGED: warp, inputs staged
# into fixed buffers so that one capture serves every call; JAX: XLA's own command buffers; NONE: no graph.
GRAPH_MODES = ("WARP", "WARP_STAGED", "WARP_STAGED_EX", "JAX", "NONE")


def put_model(mj_model: mujoco.MjModel | None = None, impl: str = "jax", graph_mode: str | None = None,
              warp_options: Mapping[str, Any] | None = None) -> mjx.Model:
    """Put the (scene) model on the device for `impl` ('jax' or 'warp'); `graph_mode` (warp only, a GRAPH_MODES
    name) overrides mjx's CUDA-graph capture mode; `warp_options` (warp only) sets fields of MJX-warp's private
    options (`mx.opt._impl`), e.g. {"run_qacc_smooth": False} of mujoco-mjx 4.1 (`set_warp_options`)."""
    if impl not in IMPLS:
        raise ValueError(f"unknown MJX impl {impl!r}; choose one of {IMPLS}")
    if graph_mode is not None and (impl != "warp" or graph_mode not in GRAPH_MODES):
        raise ValueError(f"graph_mode={graph_mode!r} needs impl='warp' (got {impl!r}) and one of {GRAPH_MODES}")
    if warp_options and impl != "warp":
        raise ValueError(f"warp_options {dict(warp_options)} need impl='warp' (got {impl!r})")
    if mj_model is None:
        mj_model = robot.load_mj_model()
    kw = {}
    if impl == "warp":
        mjx_warp.require_warp()  # one clear error when warp-lang is absent
        if graph_mode is not None:
            kw["graph_mode"] = mjx_warp.graph_mode(graph_mode)
    mx = mjx.put_model(mj_model, impl=impl, **kw)
    if impl == "warp":
        # The solver runs a deliberately small, measured iteration budget (robot.py options): its
        # "iterations limit reached" printf would fire per world per step. Keep every other overflow warning
        # (contacts, constraints, broadphase) on.
        from mujoco.mjx.third_party.mujoco_warp import OverflowType

        quiet = mx.opt._impl.warn_overflow & ~(OverflowType.ITERATIONS | OverflowType.LS_ITERATIONS)
        mx = mx.replace(opt=mx.opt.replace(_impl=mx.opt._impl.replace(warn_overflow=int(quiet))))
    if warp_options:
        mx = mx.replace(opt=mx.opt.replace(_impl=set_warp_options(mx.opt._impl, warp_options)))
    return mx


def set_warp_options(opt_impl: Any, options: Mapping[str, Any]) -> Any:
    """`opt_impl` (MJX-warp's private options, a dataclass pytree) with `options` set. Each name must be one of
    its fields (this mujoco-mjx's names are listed in the error otherwise), each value a Python scalar of the
    field's kind: a bool for a flag, an int for an integer, a number for a float (an array field keeps its
    dtype and shape)."""
    fields = {f.name: getattr(opt_impl, f.name) for f in dataclasses.fields(opt_impl)}
    changes = {}
    for name, value in options.items():
        if name not in fields:
            raise ValueError(f"this mujoco-mjx ({mujoco.__version__}) has no warp option {name!r}; it has "
                             f"{sorted(fields)}")
        cur = fields[name]
        kind = np.asarray(cur).dtype.kind  # 'b' flag, 'i'/'u' integer, 'f' float
        if kind == "b":
            ok = isinstance(value, bool)
        else:
            ok = not isinstance(value, bool) and isinstance(value, int if kind in "iu" else (int, float))
        if kind not in "biuf" or not ok:
            raise ValueError(f"warp option {name}={value!r}: expected a value of the kind of its current {cur!r}")
        changes[name] = jnp.full(jnp.shape(cur), value, cur.dtype) if hasattr(cur, "dtype") else type(cur)(value)
    return opt_impl.replace(**changes)


# MJX-warp pools the contacts of all worlds (envs) of a batch in one buffer of `naconmax` entries, sized when
# the Data is made. Its default (about 48) is for ONE world: a vmapped batch of thousands of envs would drop
# almost every contact and the robots would fall through the floor. Size it per env instead.
WARP_CONTACTS_PER_ENV = 32  # a lying G1 touches the floor with ~15 of its 19 geoms (capsules: 2 points)
WARP_CONSTRAINTS_PER_ENV = 128  # efc rows per world: 4 per pyramidal contact + active joint limits


def blank_data(mj_model: mujoco.MjModel, impl: str = "jax", num_envs: int = 1,
               contacts_per_env: int = WARP_CONTACTS_PER_ENV,
               constraints_per_env: int = WARP_CONSTRAINTS_PER_ENV) -> mjx.Data:
    """An empty Data for `impl` (call outside jit/vmap; MJX-warp builds Data from the MjModel only).

    For impl='warp', `num_envs` is the batch the Data will be vmapped over: the shared contact pool gets
    num_envs · contacts_per_env entries and each world `constraints_per_env` constraint rows. Watch
    `contact_pool_use` (1 means the pool is full and contacts were dropped)."""
    if impl != "warp":
        return mjx.make_data(mj_model, impl=impl)
    mjx_warp.require_warp()
    if num_envs < 1 or contacts_per_env < 1 or constraints_per_env < 1:
        raise ValueError(f"blank_data: num_envs, contacts_per_env, constraints_per_env must be >= 1; got "
                         f"{num_envs}, {contacts_per_env}, {constraints_per_env}")
    return mjx.make_data(mj_model, impl="warp", naconmax=num_envs * contacts_per_env, njmax=constraints_per_env)


def shared_leaves(data: mjx.Data) -> mjx.Data:
    """Pytree of bools like `data`: True for leaves that MJX-warp shares across the worlds of a vmapped batch
    (the pooled contact buffer and its counters), which have no per-env leading axis. All False for 'jax'."""
    from mujoco.mjx._src import types as mjx_types

    if data.impl.name != "WARP":
        return jax.tree.map(lambda _: False, data)
    batched = mjx_types.mjxw_types._BATCH_DIM["Data"]  # the table mjx.Data.where uses for the same purpose

    def shared(path, _):
        return not batched.get(mjx_types.tree_path_to_attr_str(path), True)

    return jax.tree_util.tree_map_with_path(shared, data)


def contact_pool_use(data: mjx.Data) -> jax.Array:
    """() fraction of the warp contact pool in use after the last collision pass (1: full, contacts dropped);
    0 for impl='jax' (which has a fixed contact set per env and nothing to overflow)."""
    if data.impl.name != "WARP":
        return jnp.zeros(())
    pool = data._impl.contact__dist.shape[0]
    return jnp.sum(data._impl.nacon).astype(jnp.float32) / pool


def make_data(mx: mjx.Model, qpos: jax.Array, qvel: jax.Array | None = None, impl: str = "jax",
              blank: mjx.Data | None = None) -> mjx.Data:
    """Data at a given state with kinematics computed (single env; vmap for batches). `blank` is a
    `blank_data(...)` to start from (required for impl='warp')."""
    if blank is None:
        if impl == "warp":
            raise ValueError("impl='warp' needs blank=sim.blank_data(mj_model, 'warp') (built outside jit)")
        blank = mjx.make_data(mx)
    qvel = jnp.zeros(mx.nv) if qvel is None else qvel
    d = blank.replace(qpos=qpos, qvel=qvel, ctrl=qpos[7:])
    return mjx.forward(mx, d)


def control_step(mx: mjx.Model, d: mjx.Data, ctrl: jax.Array, substeps: int = 4) -> mjx.Data:
    """Hold position targets `ctrl` for `substeps` physics steps."""
    d = d.replace(ctrl=ctrl)

    def body(d, _):
        return mjx.step(mx, d), None

    d, _ = jax.lax.scan(body, d, None, length=substeps)
    return d


def is_finite(d: mjx.Data) -> jax.Array:
    """True where the state (qpos, qvel) is finite and not exploding (|qvel| < 1e3)."""
    ok = jnp.all(jnp.isfinite(d.qpos)) & jnp.all(jnp.isfinite(d.qvel))
    return ok & jnp.all(jnp.abs(d.qvel) < 1e3)
