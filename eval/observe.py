"""Flat host<->jit layouts and the tracker observation of a CPU MuJoCo state, mirroring the MJX env.

Every control step the evaluator hands the jitted policy a few flat float32 vectors instead of dozens of
arrays (one host->device transfer each):
  sim row   (SIM)   qpos, qvel, xpos, xquat, cvel, subtree_com (all bodies), geom_xpos / geom_xmat of the
                    19 floor-contact geoms (the arrays `TrackingEnv._robot` / `_contacts` read)
  frame row (FRAME) one motion-library frame (every `MotionFrame` field but `clip`)
  window    (WIN)   (W, 71) reference frames the encoder reads: root_pos, root_quat, joint_pos, joint_vel,
                    root_linvel_b, root_angvel_b (the `RefFrames` fields; library frames or a generator plan)
`Observer.observe` unpacks them inside jit and calls `heracles_jax.observations.tracker_obs` exactly as
`TrackingEnv._observe` does at evaluation settings (nominal DR parameters, no noise, no reference
perturbation); at a reset it follows `TrackingEnv._reset_one` (robot state = the reference frame, zero
contacts, history filled with the first proprio vector).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from envs import randomize
from envs.config import EnvConfig
from heracles_jax import bodystate, observations, robot
from heracles_jax.generator.densify import RefFrames
from heracles_jax.motion import process

NB = len(robot.TRACKED_BODIES)


@dataclasses.dataclass(frozen=True)
class Layout:
    """Named fields packed into the last axis of one float32 array."""

    fields: tuple[tuple[str, tuple[int, ...]], ...]

    @property
    def size(self) -> int:
        return sum(math.prod(s) for _, s in self.fields)

    def slices(self) -> dict[str, tuple[slice, tuple[int, ...]]]:
        out, o = {}, 0
        for name, shape in self.fields:
            n = math.prod(shape)
            out[name] = (slice(o, o + n), shape)
            o += n
        return out

    def pack(self, arrays: Mapping[str, np.ndarray], lead: tuple[int, ...] = ()) -> np.ndarray:
        """numpy fields (each `lead + shape`) -> (*lead, size) float32."""
        parts = [np.asarray(arrays[n], np.float32).reshape(lead + (math.prod(s),)) for n, s in self.fields]
        return np.concatenate(parts, axis=-1)

    def pack_jnp(self, obj, lead: tuple[int, ...]) -> jax.Array:
        """Attribute fields of `obj` (each `lead + shape`) -> (*lead, size) (inside jit)."""
        return jnp.concatenate([jnp.reshape(getattr(obj, n), lead + (math.prod(s),)) for n, s in self.fields],
                               axis=-1).astype(jnp.float32)

    def unpack(self, x: jax.Array) -> dict[str, jax.Array]:
        """(*lead, size) -> dict of (*lead, *shape) (works in jit and on numpy)."""
        lead = x.shape[:-1]
        return {n: x[..., sl].reshape(lead + s) for n, (sl, s) in self.slices().items()}


WIN = Layout((("root_pos", (3,)), ("root_quat", (4,)), ("joint_pos", (robot.NUM_JOINTS,)),
              ("joint_vel", (robot.NUM_JOINTS,)), ("root_linvel_b", (3,)), ("root_angvel_b", (3,))))
_FRAME_SHAPES = {
    "qpos": (robot.QPOS_SIZE,), "qvel": (robot.QVEL_SIZE,), "joint_pos": (robot.NUM_JOINTS,),
    "joint_vel": (robot.NUM_JOINTS,), "root_pos": (3,), "root_quat": (4,), "root_linvel_w": (3,),
    "root_angvel_w": (3,), "root_linvel_b": (3,), "root_angvel_b": (3,), "body_pos": (NB, 3),
    "body_quat": (NB, 4), "body_linvel": (NB, 3), "body_angvel": (NB, 3),
}
FRAME = Layout(tuple((k, _FRAME_SHAPES[k]) for k in process.FRAME_FIELDS))


def frames_to_rows(fields: Mapping[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Library frame fields (T, ...) -> (FRAME rows (T, F), WIN rows (T, 71))."""
    t = np.asarray(fields["qpos"]).shape[0]
    return FRAME.pack(fields, (t,)), WIN.pack(fields, (t,))


def win_frames(rows: jax.Array) -> RefFrames:
    """WIN rows (..., 71) -> RefFrames."""
    return RefFrames(**WIN.unpack(rows))


class Observer:
    """Builds the tracker's observation from packed CPU MuJoCo arrays (static config only)."""

    def __init__(self, env_cfg: EnvConfig, mj_model: mujoco.MjModel | None = None):
        self.env_cfg = env_cfg
        self.mj_model = robot.load_mj_model(solver=env_cfg.solver) if mj_model is None else mj_model
        m = self.mj_model
        self.spec = robot.robot_spec(m)
        s = self.spec
        self.contact_geoms = np.concatenate([s.foot_geom_ids, s.body_contact_geom_ids]).astype(np.int64)
        g = self.contact_geoms
        self.geom_radius = m.geom_size[g, 0].astype(np.float32)
        self.geom_halflen = np.where(m.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE, m.geom_size[g, 1],
                                     0.0).astype(np.float32)
        nb, ng = m.nbody, len(g)
        self.sim_layout = Layout((
            ("qpos", (m.nq,)), ("qvel", (m.nv,)), ("xpos", (nb, 3)), ("xquat", (nb, 4)), ("cvel", (nb, 6)),
            ("subtree_com", (nb, 3)), ("geom_xpos", (ng, 3)), ("geom_xmat", (ng, 3, 3)),
        ))
        self.body_rootid = np.asarray(m.body_rootid)
        self.dr_flat = np.asarray(randomize.nominal().flat(), np.float32)
        self._buf = np.empty(self.sim_layout.size, np.float32)
        self._sl = [(sl, n) for n, (sl, _) in self.sim_layout.slices().items()]

    # ---------------------------------------------------------------- host side
    def sim_row(self, d: mujoco.MjData, out: np.ndarray | None = None) -> np.ndarray:
        """Pack the MjData arrays the observation reads (float32, SIM layout)."""
        buf = np.empty(self.sim_layout.size, np.float32) if out is None else out
        g = self.contact_geoms
        src = {"qpos": d.qpos, "qvel": d.qvel, "xpos": d.xpos, "xquat": d.xquat, "cvel": d.cvel,
               "subtree_com": d.subtree_com, "geom_xpos": d.geom_xpos[g], "geom_xmat": d.geom_xmat[g]}
        for sl, n in self._sl:
            buf[sl] = src[n].ravel()
        return buf

    # ---------------------------------------------------------------- jit side
    def robot_state(self, sim: jax.Array) -> bodystate.BodyState:
        f = self.sim_layout.unpack(sim)
        s = self.spec
        return bodystate.from_sim(f["qpos"], f["qvel"], f["xpos"], f["xquat"], f["cvel"], f["subtree_com"],
                                  jnp.asarray(self.body_rootid), s.qpos_adr, s.dof_adr, s.tracked_body_ids)

    def contacts(self, sim: jax.Array) -> jax.Array:
        f = self.sim_layout.unpack(sim)
        return observations.floor_contacts(f["geom_xpos"], f["geom_xmat"], jnp.asarray(self.geom_radius),
                                           jnp.asarray(self.geom_halflen), self.env_cfg.contact_margin)

    def observe(self, sim: jax.Array, now_row: jax.Array, win_rows: jax.Array, last_action: jax.Array,
                hist: jax.Array, reset: bool = False) -> tuple[dict[str, jax.Array], jax.Array]:
        """(obs dict, new proprio history). `reset` (static) builds the first observation of an episode."""
        cfg = self.env_cfg
        ref_now = bodystate.from_frame(frame_view(now_row))
        window = win_frames(win_rows)
        if reset:
            rs = ref_now
            contacts = jnp.zeros(len(self.contact_geoms))
            last_action = jnp.zeros(robot.NUM_JOINTS)
            hist = jnp.zeros((cfg.history, observations.PROPRIO_DIM))
        else:
            rs = self.robot_state(sim)
            contacts = self.contacts(sim)
        obs, new_hist = observations.tracker_obs(
            rs, ref_now, window, last_action, hist, jnp.asarray(self.spec.default_joint_pos, jnp.float32),
            contacts, jnp.asarray(self.dr_flat), height=cfg.height_obs, anchor_frame=cfg.anchor_frame,
            bm=cfg.bm_obs, proprio_noise=None,
        )
        if reset:
            new_hist = jnp.broadcast_to(new_hist[-1], new_hist.shape)
            obs["proprio_hist"] = new_hist
        return obs, new_hist


class _Frame:
    def __init__(self, fields: Mapping[str, jax.Array]):
        self.__dict__.update(fields)


def frame_view(row: jax.Array) -> _Frame:
    """Attribute view of a FRAME row (what `bodystate.from_frame` reads)."""
    return _Frame(FRAME.unpack(row))


def window_indices(t: int, length: int, window: int) -> np.ndarray:
    """Frames t .. t+W−1 of a clip of `length` frames, clamped at its end (`future_window_indices`)."""
    return np.minimum(t + np.arange(window), length - 1)


def obs_keys_needed(policy: str) -> Sequence[str]:
    """The observation keys the actor of network kind `policy` (TrackerNetConfig.policy) reads."""
    from heracles_jax.networks import actor_obs_keys

    return actor_obs_keys(policy)
