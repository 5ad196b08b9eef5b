"""MJX plumbing shared by the environment, the benchmarks and the tests.

One control step is `substeps` physics steps (spec §3: 4 × 5 ms at 50 Hz) with the position actuators'
targets held, i.e. PD at 200 Hz inside MuJoCo's actuator model.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
from mujoco import mjx

from heracles_jax import robot

IMPLS = ("jax", "warp")


def put_model(mj_model: mujoco.MjModel | None = None, impl: str = "jax") -> mjx.Model:
    """Put the (scene) model on the device for `impl` ('jax' or 'warp')."""
    if impl not in IMPLS:
        raise ValueError(f"unknown MJX impl {impl!r}; choose one of {IMPLS}")
    if mj_model is None:
        mj_model = robot.load_mj_model()
    if impl == "warp":
        try:
            import warp  # noqa: F401
        except ImportError as e:  # pragma: no cover - depends on the optional extra
            raise ImportError("impl='warp' needs warp-lang: pip install -e '.[warp]'") from e
    return mjx.put_model(mj_model, impl=impl)


def blank_data(mj_model: mujoco.MjModel, impl: str = "jax") -> mjx.Data:
    """An empty Data for `impl` (call outside jit/vmap; MJX-warp builds Data from the MjModel only)."""
    return mjx.make_data(mj_model, impl=impl)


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
