"""G1 motion tracking in MJX: a pure-functional, vmapped environment with reference-state initialization.

    env = TrackingEnv(EnvConfig.smoke(), num_envs=8)
    params = env.make_params(library)            # device arrays passed to every call (not baked into jit)
    state = env.reset(key, bin_probs, params)
    state = env.step(state, action, bin_probs, params)   # auto-resets finished envs at bins ~ bin_probs

Every leaf of `State` has leading dim num_envs. `info` carries what the adaptive sampler reads:
'start_bin' (the running episode's bin), 'step_bin' (the bin of the frame each env reached this step, before
any auto-reset: where a failure happened) and, valid where `done`, 'episode_bin', 'episode_score' (mean per-
step tracking score s_t ∈ [0, 1]) and 'episode_length'. A non-finite or exploding physics state ends that
env's episode as a failure, resets it and is counted in metrics['nonfinite'].

Reference source: the motion library (default) or an external per-env buffer of 50 Hz frames
(`EnvConfig(reference="buffer")`; fill it with `set_reference_buffer`), so a generator can drive the env.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from mujoco import mjx

from envs import randomize
from envs.config import EnvConfig
from heracles_jax import bodystate, metrics, observations, rewards, robot, sim
from heracles_jax import rotations as rot
from heracles_jax.motion import library as mlib


@struct.dataclass
class State:
    data: mjx.Data
    obs: dict[str, jax.Array]
    reward: jax.Array
    done: jax.Array
    truncation: jax.Array
    metrics: dict[str, jax.Array]
    info: dict[str, Any]


@struct.dataclass
class EnvParams:
    """Arrays every env call reads; replicated across devices, passed as jit arguments."""

    lib: mlib.MotionLibrary


@struct.dataclass
class RefBuffer:
    """External dense reference (per env): L frames at 50 Hz and a read pointer."""

    root_pos: jax.Array  # (L, 3)
    root_quat: jax.Array  # (L, 4)
    joint_pos: jax.Array  # (L, 29)
    joint_vel: jax.Array  # (L, 29)
    root_linvel_b: jax.Array  # (L, 3)
    root_angvel_b: jax.Array  # (L, 3)
    ptr: jax.Array  # () index of the current frame


class TrackingEnv:
    """Batched G1 tracking env. Static configuration only; all state is in `State`."""

    def __init__(self, cfg: EnvConfig, num_envs: int, reference: str = "library", buffer_len: int = 20):
        if reference not in ("library", "buffer"):
            raise ValueError(f"reference must be 'library' or 'buffer', got {reference!r}")
        self.cfg = cfg
        self.num_envs = num_envs
        self.reference = reference
        self.buffer_len = buffer_len
        self.mj_model = robot.load_mj_model(solver=cfg.solver)
        self.spec = robot.robot_spec(self.mj_model)
        self.mx = sim.put_model(self.mj_model, impl=cfg.impl)
        self._blank = sim.blank_data(self.mj_model, cfg.impl, num_envs, cfg.warp_contacts_per_env,
                                     cfg.warp_constraints_per_env)
        self.action_size = robot.NUM_JOINTS
        self.control_dt = cfg.substeps * float(self.mj_model.opt.timestep)
        s, m = self.spec, self.mj_model
        self._colliding = np.concatenate([s.foot_geom_ids, s.body_contact_geom_ids, [s.floor_geom_id]])
        self._contact_geoms = np.concatenate([s.foot_geom_ids, s.body_contact_geom_ids])
        self._geom_radius = m.geom_size[self._contact_geoms, 0]
        self._geom_halflen = np.where(
            m.geom_type[self._contact_geoms] == 3, m.geom_size[self._contact_geoms, 1], 0.0
        )  # capsules
        self._com_body_id = int(self.mj_model.body(cfg.randomization.com_body).id)
        self._ee = np.array([robot.TRACKED_BODIES.index(b) for b in robot.END_EFFECTOR_BODIES])
        self.num_bins = 0  # set by make_params
        self.bin_clip = None

    # ------------------------------------------------------------------ setup
    def make_params(self, lib: mlib.MotionLibrary) -> EnvParams:
        self.num_bins = int(lib.bin_start.shape[0])
        self.bin_clip = lib.bin_clip
        return EnvParams(lib=lib)

    # ------------------------------------------------------------------ pieces
    def _robot(self, d: mjx.Data) -> bodystate.BodyState:
        s = self.spec
        return bodystate.from_sim(
            d.qpos, d.qvel, d.xpos, d.xquat, d.cvel, d.subtree_com, jnp.asarray(self.mj_model.body_rootid),
            s.qpos_adr, s.dof_adr, s.tracked_body_ids,
        )

    def _contacts(self, d: mjx.Data) -> jax.Array:
        """Floor-contact flags of the 19 collision geoms."""
        g = self._contact_geoms
        return observations.floor_contacts(d.geom_xpos[g], d.geom_xmat[g], self._geom_radius, self._geom_halflen,
                                           self.cfg.contact_margin)

    def _ref_window(self, info: dict, lib: mlib.MotionLibrary) -> Any:
        if self.reference == "buffer":
            b: RefBuffer = info["ref_buf"]
            return self._buffer_window(b, b.ptr)
        return mlib.get_frame(lib, mlib.future_window_indices(lib, info["frame"], self.cfg.window))

    def _buffer_window(self, b: RefBuffer, start: jax.Array) -> RefBuffer:
        """Frames start..start+W−1 of one env's buffer (clamped at its end)."""
        idx = jnp.clip(start + jnp.arange(self.cfg.window), 0, self.buffer_len - 1)
        fields = ("root_pos", "root_quat", "joint_pos", "joint_vel", "root_linvel_b", "root_angvel_b")
        return b.replace(**{f: getattr(b, f)[idx] for f in fields})

    def _observe(self, key, robot_state, ref_now, info, contacts, lib) -> tuple[dict[str, jax.Array], jax.Array]:
        """Observation with proprio noise and command-level reference perturbations (training DR)."""
        cfg, rc, n = self.cfg, self.cfg.randomization, self.cfg.noise
        dr: randomize.DRParams = info["dr"]
        k_noise, k_ref = jax.random.split(key)
        hw = n.scale * jnp.concatenate([
            jnp.full(3, n.gravity), jnp.full(3, n.angvel), jnp.full(29, n.joint_pos), jnp.full(29, n.joint_vel),
            jnp.zeros(29),
        ])
        noise = jax.random.uniform(k_noise, hw.shape, minval=-1.0, maxval=1.0) * hw
        win = self._ref_window(info, lib)
        dq, dw, drot = randomize.reference_noise(k_ref, rc, cfg.window)
        win = dataclasses.replace(
            win, joint_pos=win.joint_pos + dq, root_angvel_b=win.root_angvel_b + dw,
            root_quat=rot.quat_mul(win.root_quat, rot.rotvec_to_quat(drot)),
        )
        return observations.tracker_obs(
            robot_state, ref_now, win, info["last_action"], info["proprio_hist"],
            jnp.asarray(self.spec.default_joint_pos) + dr.joint_offset, contacts, dr.flat(),
            height=cfg.height_obs, anchor_frame=cfg.anchor_frame, bm=cfg.bm_obs, proprio_noise=noise,
        )

    # ------------------------------------------------------------------ single-env reset / step
    def _reset_one(self, key, data, bin_probs, lib):
        k_bin, *keys = jax.random.split(key, 5)
        b, idx = mlib.sample_start(lib, k_bin, bin_probs)
        return self._start_at(keys, data, b, idx, lib)

    def _start_at(self, keys, data, b, idx, lib):
        """Reference-state initialization at library frame `idx` (start bin `b`)."""
        cfg = self.cfg
        k_dr, k_push, k_obs, k_next = keys
        frame = mlib.get_frame(lib, idx)
        data = data.replace(qpos=frame.qpos, qvel=frame.qvel, ctrl=frame.joint_pos)
        dr = randomize.sample(k_dr, cfg.randomization)
        rs = bodystate.from_frame(frame)
        info = dict(
            rng=k_next, frame=idx, start_bin=b.astype(jnp.int32), steps=jnp.zeros((), jnp.int32),
            score_sum=jnp.zeros(()), last_action=jnp.zeros(robot.NUM_JOINTS), dr=dr,
            next_push=randomize.push_interval(k_push, cfg.randomization, self.control_dt),
            proprio_hist=jnp.zeros((cfg.history, observations.PROPRIO_DIM)),
        )
        if self.reference == "buffer":
            info["ref_buf"] = self._static_buffer(frame)
        contacts = jnp.zeros(len(self._contact_geoms))  # no contact is known at a reference-state reset
        obs, hist = self._observe(k_obs, rs, rs, info, contacts, lib)
        info["proprio_hist"] = jnp.broadcast_to(hist[-1], hist.shape)
        obs["proprio_hist"] = info["proprio_hist"]
        return data, obs, info

    def _static_buffer(self, frame) -> RefBuffer:
        """A buffer holding one frame (the robot's start pose) until the generator fills it."""
        L = self.buffer_len
        rep = lambda x: jnp.broadcast_to(x, (L, *x.shape))  # noqa: E731
        return RefBuffer(
            root_pos=rep(frame.root_pos), root_quat=rep(frame.root_quat), joint_pos=rep(frame.joint_pos),
            joint_vel=jnp.zeros((L, robot.NUM_JOINTS)), root_linvel_b=jnp.zeros((L, 3)),
            root_angvel_b=jnp.zeros((L, 3)), ptr=jnp.zeros((), jnp.int32),
        )

    def _step_one(self, data, info, action, lib, ext_kick):
        key, k_push, k_int, k_obs = jax.random.split(info["rng"], 4)
        data, steps, push, kick, next_push = self._act_and_push(data, info, action, ext_kick, k_push, k_int)
        # Reference frame for this step.
        clip = lib.frame_clip[info["frame"]]
        last = lib.clip_start[clip] + lib.clip_length[clip] - 1
        frame_idx = jnp.minimum(info["frame"] + 1, last)
        ref = bodystate.from_frame(mlib.get_frame(lib, frame_idx))
        rs = self._robot(data)
        finite = sim.is_finite(data)
        contacts = self._contacts(data)
        reward, score, met = self._reward(rs, ref, action, info["last_action"], contacts, finite)
        fail = self._failed(rs, ref, steps) | ~finite
        trunc = ((frame_idx >= last) | (steps >= self.cfg.max_episode_steps)) & ~fail
        done = fail | trunc
        score_sum = info["score_sum"] + score
        ev = metrics.frame_errors(rs.root_pos, rs.root_quat, rs.root_linvel_b, rs.joint_pos,
                                  ref.root_pos, ref.root_quat, ref.root_linvel_b, ref.joint_pos)
        met.update({
            "score": score, "terminated": fail.astype(jnp.float32),
            "truncated": trunc.astype(jnp.float32), "nonfinite": (~finite).astype(jnp.float32),
            "pushes": push.astype(jnp.float32),
            **{f"track/{k}": jnp.where(finite, ev[k], 0.0) for k in metrics.ERROR_KEYS},
        })
        info = dict(
            info, rng=key, frame=frame_idx, steps=steps, score_sum=score_sum, last_action=action,
            next_push=next_push, push_kick=kick,
        )
        if self.reference == "buffer":
            info["ref_buf"] = dataclasses.replace(info["ref_buf"], ptr=info["ref_buf"].ptr + 1)
        obs, hist = self._observe(k_obs, rs, ref, info, contacts, lib)
        info["proprio_hist"] = hist
        obs = jax.tree.map(lambda x: jnp.where(finite, x, 0.0), obs)
        return data, obs, reward, done.astype(jnp.float32), trunc.astype(jnp.float32), met, info

    def _act_and_push(self, data, info, action, ext_kick, k_push, k_int):
        """PD targets (with the env's DR offsets) for `substeps` physics steps on its DR model, then a root
        velocity kick when the push timer (every 1–3 s) is due, plus any external kick."""
        cfg, s, rc = self.cfg, self.spec, self.cfg.randomization
        dr: randomize.DRParams = info["dr"]
        m = randomize.model_for(self.mx, dr, jnp.asarray(self._colliding), self._com_body_id) \
            if rc.enabled else self.mx
        target = jnp.asarray(s.default_joint_pos) + dr.joint_offset + jnp.asarray(s.action_scale) * action
        data = sim.control_step(m, data, target, cfg.substeps)
        steps = info["steps"] + 1
        push = (steps >= info["next_push"]) & rc.push & rc.enabled
        kick = jnp.where(push, randomize.push_kick(k_push, rc), 0.0) + ext_kick
        data = data.replace(qvel=data.qvel.at[:6].add(kick))
        next_push = jnp.where(push, steps + randomize.push_interval(k_int, rc, self.control_dt), info["next_push"])
        return data, steps, push, kick, next_push

    def _reward(self, rs, ref, action, last_action, contacts, finite):
        """-> (reward, tracking score, reward metrics): the tracking terms, the regularizers (action rate,
        joint limits, undesired contacts while the reference is up) and the optional joint-position term;
        zero where the state is not finite."""
        cfg, s, rcfg = self.cfg, self.spec, self.cfg.reward
        terms = rewards.tracking_terms(rs, ref, rcfg)
        n_body_contacts = jnp.sum(contacts[len(s.foot_geom_ids):])
        undesired = jnp.where(ref.root_pos[2] > cfg.undesired_contact_height, n_body_contacts, 0.0)
        reg = jnp.stack([
            rcfg.action_rate * rewards.action_rate(action, last_action),
            rcfg.joint_limit * rewards.joint_limit_violation(rs.joint_pos, s.joint_lower, s.joint_upper),
            rcfg.undesired_contact * undesired,
        ])
        score = jnp.where(finite, rewards.tracking_score(terms, rcfg), 0.0)
        joint = rewards.joint_pos_term(rs.joint_pos, ref.joint_pos, rcfg) if rcfg.joint_pos else 0.0
        reward = jnp.where(finite, jnp.sum(terms) + jnp.sum(reg) + joint, 0.0)
        met = {f"reward/{n}": jnp.where(finite, t, 0.0) for n, t in zip(rewards.TERMS, terms)}
        met.update({"reward/action_rate": reg[0], "reward/joint_limit": reg[1], "reward/undesired_contact": reg[2],
                    "body_contacts": n_body_contacts})
        if rcfg.joint_pos:  # the optional term (rewards module docstring); logged only when on
            met["reward/joint_pos"] = jnp.where(finite, joint, 0.0)
        return reward, score, met

    def _failed(self, rs, ref, steps):
        """Failure termination (after `min_steps`): root height, tilt (projected gravity z, or with
        tilt_test="gravity_angle" the evaluator's angle between the body-frame gravity directions) or an end
        effector's height too far from the reference (both height thresholds × low_ref_scale while the
        reference pelvis is below low_ref_z)."""
        tc = self.cfg.termination
        if tc.tilt_test == "gravity_angle":
            tilted = rot.tilt_angle_error(rs.root_quat, ref.root_quat) > tc.tilt_angle
        else:
            gz = rot.projected_gravity(rs.root_quat)[2]
            gz_ref = rot.projected_gravity(ref.root_quat)[2]
            tilted = jnp.abs(gz - gz_ref) > tc.root_tilt
        relax = jnp.where(ref.root_pos[2] < tc.low_ref_z, tc.low_ref_scale, 1.0)  # TerminationConfig.low_ref_*
        return (
            (jnp.abs(rs.root_pos[2] - ref.root_pos[2]) > tc.root_height * relax)
            | tilted
            | jnp.any(jnp.abs(rs.body_pos[self._ee, 2] - ref.body_pos[self._ee, 2]) > tc.end_effector_height * relax)
        ) & (steps >= tc.min_steps)

    # ------------------------------------------------------------------ batched API
    def _blank_batch(self, forward: bool = True) -> mjx.Data:
        """Data of every env at the default pose; `forward=False` skips the kinematics (the next physics
        step computes them before integrating)."""
        q0 = jnp.asarray(self.spec.default_qpos, jnp.float32)
        if forward:
            make = lambda _: sim.make_data(self.mx, q0, impl=self.cfg.impl, blank=self._blank)  # noqa: E731
        else:
            make = lambda _: self._blank.replace(qpos=q0, qvel=jnp.zeros(self.mx.nv), ctrl=q0[7:])  # noqa: E731
        return jax.vmap(make)(jnp.arange(self.num_envs))

    def reset(self, key: jax.Array, bin_probs: jax.Array, params: EnvParams) -> State:
        keys = jax.random.split(key, self.num_envs)
        data, obs, info = jax.vmap(self._reset_one, in_axes=(0, 0, None, None))(
            keys, self._blank_batch(), bin_probs, params.lib)
        return self._initial_state(data, obs, info)

    def reset_at(self, key: jax.Array, frame_idx: jax.Array, params: EnvParams) -> State:
        """Every env starts at a given library frame (`frame_idx` (num_envs,) flat indices) instead of a
        sampled bin: deterministic starts for evaluation. Auto-resets in `step` still sample bins. Only
        qpos/qvel/ctrl of the returned Data are set (no forward pass: a light program to compile); the first
        `step` computes the kinematics, as every physics step does before integrating."""
        lib = params.lib
        idx = jnp.asarray(frame_idx, jnp.int32)
        b = mlib.bin_of_frame(lib, idx)
        keys = jax.vmap(lambda k: list(jax.random.split(k, 5))[1:])(jax.random.split(key, self.num_envs))
        data, obs, info = jax.vmap(self._start_at, in_axes=(0, 0, 0, 0, None))(
            keys, self._blank_batch(forward=False), b, idx, lib)
        return self._initial_state(data, obs, info)

    def _initial_state(self, data, obs, info) -> State:
        n = self.num_envs
        zeros = jnp.zeros(n)
        info.update(episode_bin=info["start_bin"], episode_score=zeros, episode_length=jnp.zeros(n, jnp.int32),
                    push_kick=jnp.zeros((n, 6)), step_bin=info["start_bin"])
        met = self._empty_metrics(n)
        return State(data=data, obs=obs, reward=zeros, done=zeros, truncation=zeros, metrics=met, info=info)

    def shared_leaves(self, state: State) -> State:
        """Bools like `state`: True where a leaf is shared by the whole batch instead of per env (MJX-warp's
        pooled contact buffer; see sim.shared_leaves). The trainer shards every other leaf by env."""
        return jax.tree.map(lambda _: False, state).replace(data=sim.shared_leaves(state.data))

    def _empty_metrics(self, n: int) -> dict[str, jax.Array]:
        names = [f"reward/{t}" for t in rewards.TERMS] + [
            "reward/action_rate", "reward/joint_limit", "reward/undesired_contact", "score", "terminated",
            "truncated", "nonfinite", "pushes", "body_contacts", "contact_pool_use",
        ] + [f"track/{k}" for k in metrics.ERROR_KEYS] + (["reward/joint_pos"] if self.cfg.reward.joint_pos else [])
        return {k: jnp.zeros(n) for k in names}

    def step(self, state: State, action: jax.Array, bin_probs: jax.Array, params: EnvParams,
             kick: jax.Array | None = None) -> State:
        """One control step of every env. `kick` (num_envs, 6): an extra root-velocity kick (world linear,
        body angular), added right after this step's physics with the training pushes (evaluation push
        protocols)."""
        lib = params.lib
        n = action.shape[0]
        kick = jnp.zeros((n, 6)) if kick is None else jnp.asarray(kick, jnp.float32)
        info = {k: v for k, v in state.info.items() if k not in ("episode_bin", "episode_score", "episode_length",
                                                                "push_kick", "step_bin")}
        data, obs, reward, done, trunc, met, info = jax.vmap(self._step_one, in_axes=(0, 0, 0, None, 0))(
            state.data, info, action, lib, kick
        )
        # warp: share of the batch's contact pool used (1: full, contacts dropped; raise warp_contacts_per_env)
        met["contact_pool_use"] = jnp.broadcast_to(sim.contact_pool_use(data), (n,))
        # Episode summaries for the sampler, then auto-reset finished envs.
        ep_len = info["steps"]
        ep_bin = info["start_bin"]
        ep_score = info["score_sum"] / jnp.maximum(ep_len, 1)
        step_bin = mlib.bin_of_frame(lib, info["frame"])
        kick = info.pop("push_kick")
        keys = jax.vmap(lambda k: jax.random.split(k)[1])(info["rng"])
        r_data, r_obs, r_info = jax.vmap(self._reset_one, in_axes=(0, 0, None, None))(keys, data, bin_probs, lib)
        d = done.astype(bool)
        sel = lambda a, b: jnp.where(d.reshape((n,) + (1,) * (a.ndim - 1)), a, b)  # noqa: E731
        data = data.replace(qpos=sel(r_data.qpos, data.qpos), qvel=sel(r_data.qvel, data.qvel),
                            ctrl=sel(r_data.ctrl, data.ctrl))
        obs = jax.tree.map(sel, r_obs, obs)
        info = jax.tree.map(sel, r_info, info)
        info.update(episode_bin=ep_bin, episode_score=ep_score, episode_length=ep_len, push_kick=kick,
                    step_bin=step_bin)
        return State(data=data, obs=obs, reward=reward, done=done, truncation=trunc, metrics=met, info=info)

    def set_reference_buffer(self, state: State, frames: dict[str, jax.Array]) -> State:
        """Write an external dense reference (fields (num_envs, L, ...)) into the env; the window then reads
        frames ptr..ptr+W−1 from it, ptr reset to 0 and advancing one frame per step."""
        if self.reference != "buffer":
            raise ValueError("set_reference_buffer needs TrackingEnv(reference='buffer')")
        buf = RefBuffer(ptr=jnp.zeros(self.num_envs, jnp.int32), **{k: frames[k] for k in (
            "root_pos", "root_quat", "joint_pos", "joint_vel", "root_linvel_b", "root_angvel_b")})
        if buf.root_pos.shape[1] != self.buffer_len:
            raise ValueError(f"reference buffer length {buf.root_pos.shape[1]} != buffer_len {self.buffer_len}")
        info = {**state.info, "ref_buf": buf}

        def window(qpos, b):  # qpos only: MJX-warp's Data has leaves without a per-env axis
            w = self._buffer_window(b, jnp.zeros((), jnp.int32))
            return observations.reference_window(w, qpos[3:7], self.cfg.height_obs, self.cfg.anchor_frame)

        obs = {**state.obs, "ref_window": jax.vmap(window)(state.data.qpos, buf)}
        return state.replace(info=info, obs=obs)
