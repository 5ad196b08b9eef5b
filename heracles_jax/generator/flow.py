"""Conditional flow matching: loss (Eq. 6-7, weighted by Eq. 21), training step, sampler (Eq. 8-10) and
the closed-loop `replan`.

Convention: x_t = (1 - t) x_0 + t x_1 with x_0 the normalized residual and x_1 ~ N(0, I); the network
regresses v = x_1 - x_0, so sampling integrates dx/dt = v from t = t_start down to 0 with Euler steps
x <- x + (t_next - t) v(x, t, c).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from heracles_jax import rotations as rot
from heracles_jax.generator import state as st
from heracles_jax.generator.config import DataConfig, GeneratorConfig, SamplerConfig, TrainConfig
from heracles_jax.generator.dataset import GeneratorData, NormStats, condition, make_batch
from heracles_jax.generator.densify import Keyframes, RefFrames, densify, sign_continuous
from heracles_jax.generator.transformer import init_params, make_model

VelocityFn = Callable[[jax.Array, jax.Array, jax.Array], jax.Array]  # (x (B,K,D), t (B,), c (B,C))


# ----------------------------------------------------------------------------------------------------------
# loss and training


def flow_matching_loss(v_fn: VelocityFn, x0: jax.Array, cond: jax.Array, w: jax.Array,
                       key: jax.Array) -> jax.Array:
    """Eq. 7 with per-(keyframe, dimension) weights: mean of w * ||v(x_t, t, c) - (x_1 - x_0)||^2."""
    kt, kn = jax.random.split(key)
    b = x0.shape[0]
    t = jax.random.uniform(kt, (b,))
    x1 = jax.random.normal(kn, x0.shape)
    xt = (1 - t[:, None, None]) * x0 + t[:, None, None] * x1
    err = v_fn(xt, t, cond) - (x1 - x0)
    return jnp.mean(w * err * err)


@struct.dataclass
class TrainState:
    """Everything that advances during training (stats live beside it, fixed)."""

    params: Any
    opt_state: Any
    step: jax.Array
    key: jax.Array


def total_steps(tcfg: TrainConfig, num_tuples: int) -> int:
    """`steps` if > 0, else epochs * ceil(N / batch)."""
    if tcfg.steps > 0:
        return int(tcfg.steps)
    return max(1, int(round(tcfg.epochs * max(1, -(-num_tuples // tcfg.batch_size)))))


def lr_schedule(tcfg: TrainConfig, num_steps: int) -> optax.Schedule:
    """Cosine decay of tcfg.lr to 0 over num_steps (after an optional linear warmup from 0)."""
    if tcfg.warmup_steps > 0:
        return optax.warmup_cosine_decay_schedule(0.0, tcfg.lr, tcfg.warmup_steps,
                                                  max(num_steps, tcfg.warmup_steps + 1))
    return optax.cosine_decay_schedule(tcfg.lr, max(num_steps, 1))


@functools.lru_cache(maxsize=32)
def make_optimizer(tcfg: TrainConfig, num_steps: int) -> optax.GradientTransformation:
    """AdamW (b1, b2, weight decay) on `lr_schedule`, after a global grad-norm clip (if grad_clip > 0).

    Memoized on (tcfg, num_steps): equal configs give the same object, so the jitted training functions
    built from it below are reused within a process (runs and resumes do not retrace).
    """
    opt = optax.adamw(lr_schedule(tcfg, num_steps), b1=tcfg.b1, b2=tcfg.b2, weight_decay=tcfg.weight_decay)
    if tcfg.grad_clip > 0:
        opt = optax.chain(optax.clip_by_global_norm(tcfg.grad_clip), opt)
    return opt


@functools.partial(jax.jit, static_argnames=("cfg", "opt"))
def _init_state(key: jax.Array, cfg: GeneratorConfig, opt: optax.GradientTransformation) -> TrainState:
    k_init, k_train = jax.random.split(key)
    params = init_params(cfg, k_init)
    return TrainState(params=params, opt_state=opt.init(params), step=jnp.zeros((), jnp.int32),
                      key=k_train)


def init_train_state(cfg: GeneratorConfig, opt: optax.GradientTransformation, seed: int) -> TrainState:
    """Fresh parameters (adaLN-Zero init), AdamW state, step 0 and the training key, from `seed`."""
    return _init_state(jax.random.PRNGKey(seed), cfg=cfg, opt=opt)


def _velocity(cfg: GeneratorConfig, params: Any) -> VelocityFn:
    model = make_model(cfg)
    return lambda x, t, c: model.apply(params, x, t, c)


TrainChunk = Callable[[TrainState, GeneratorData, NormStats], tuple[TrainState, dict[str, jax.Array]]]


@functools.lru_cache(maxsize=32)
def make_train_chunk(cfg: GeneratorConfig, opt: optax.GradientTransformation, n_steps: int,
                     num_total: int = 0) -> TrainChunk:
    """Jitted `(state, data, stats) -> (state, {"loss": (n_steps,), "lr": ()})`: n_steps AdamW steps in
    one lax.scan ("lr" = the schedule at the new step when num_total > 0, else 0).

    Step i draws its batch (with replacement) and noise from fold_in(state.key, step), so a resumed run
    retraces an uninterrupted one exactly. The state buffer is donated. Memoized (see make_optimizer).
    """
    bsz = cfg.train.batch_size
    sched = lr_schedule(cfg.train, num_total) if num_total > 0 else None

    def loss_fn(params, data, stats, idx, k_batch, k_loss):
        x0, c, w = make_batch(data, idx, k_batch, cfg, stats)
        return flow_matching_loss(_velocity(cfg, params), x0, c, w, k_loss)

    @functools.partial(jax.jit, donate_argnums=0)
    def chunk(s: TrainState, data: GeneratorData, stats: NormStats):
        def one(s: TrainState, _):
            k_idx, k_batch, k_loss = jax.random.split(jax.random.fold_in(s.key, s.step), 3)
            idx = jax.random.randint(k_idx, (bsz,), 0, data.weights.shape[0])
            loss, g = jax.value_and_grad(loss_fn)(s.params, data, stats, idx, k_batch, k_loss)
            upd, opt_state = opt.update(g, s.opt_state, s.params)
            params = optax.apply_updates(s.params, upd)
            return s.replace(params=params, opt_state=opt_state, step=s.step + 1), loss

        s, losses = jax.lax.scan(one, s, None, length=n_steps)
        lr = sched(s.step) if sched is not None else jnp.zeros(())
        return s, {"loss": losses, "lr": lr}

    return chunk


@functools.lru_cache(maxsize=32)
def make_eval_loss(cfg: GeneratorConfig, num_tuples: int, n_batches: int, seed: int = 1234
                   ) -> Callable[[Any, GeneratorData, NormStats], jax.Array]:
    """Jitted `(params, data, stats) -> mean loss` over fixed batches (fixed indices, noise and t, so the
    value is comparable over training). Memoized."""
    bsz = min(cfg.train.batch_size, num_tuples)
    key = jax.random.PRNGKey(seed)
    idx = np.resize(np.random.default_rng(seed).permutation(num_tuples), (n_batches, bsz))

    @jax.jit
    def ev(params: Any, data: GeneratorData, stats: NormStats) -> jax.Array:
        def body(acc, i):
            k_batch, k_loss = jax.random.split(jax.random.fold_in(key, i))
            x0, c, w = make_batch(data, jnp.asarray(idx)[i], k_batch, cfg, stats)
            return acc + flow_matching_loss(_velocity(cfg, params), x0, c, w, k_loss), None

        tot, _ = jax.lax.scan(body, jnp.zeros(()), jnp.arange(n_batches))
        return tot / n_batches

    return ev


# ----------------------------------------------------------------------------------------------------------
# sampling


def time_grid(scfg: SamplerConfig) -> np.ndarray:
    """Euler grid: t_start -> 0 (warm start) or 1 -> 0, `steps` + 1 points."""
    t0 = scfg.t_start if scfg.warm_start else 1.0
    return np.linspace(t0, 0.0, scfg.steps + 1)


def sample(v_fn: VelocityFn, cond: jax.Array, prior: jax.Array, r0: jax.Array, key: jax.Array,
           scfg: SamplerConfig) -> jax.Array:
    """Normalized residual keyframes x_0 (B, K, D).

    cond (B, C) normalized condition; prior (B, K, D) normalized linear prior (Eq. 9; used only with
    warm_start); r0 (D,) the normalized zero residual of keyframe 0.
    Warm start (Eq. 10): x = (1 - t_start) prior + t_start eps at t_start; else x = eps at t = 1.
    Inpainting (Eq. 8): after every step, x[:, 0] = (1 - t_next) r0 + t_next eps[:, 0] (also at the start),
    with the same eps as the initial draw, so the final keyframe 0 equals r0 exactly.
    """
    ts = jnp.asarray(time_grid(scfg), prior.dtype)
    eps = scfg.noise_scale * jax.random.normal(key, prior.shape, prior.dtype)
    x = (1 - ts[0]) * prior + ts[0] * eps if scfg.warm_start else eps

    def pin(x, t):
        if not scfg.inpaint:
            return x
        return x.at[:, 0].set((1 - t) * r0 + t * eps[:, 0])

    b = x.shape[0]

    def step(x, tt):
        t, t_next = tt[0], tt[1]
        v = v_fn(x, jnp.full((b,), t, x.dtype), cond)
        return pin(x + (t_next - t) * v, t_next), None

    x, _ = jax.lax.scan(step, pin(x, ts[0]), jnp.stack([ts[:-1], ts[1:]], axis=-1))
    return x


def keyframe_times(cfg: GeneratorConfig) -> np.ndarray:
    """Keyframe times (s) after the current state: k * horizon / (K - 1)."""
    return np.arange(cfg.num_keyframes) * cfg.horizon_s / (cfg.num_keyframes - 1)


def frame_times(cfg: GeneratorConfig) -> np.ndarray:
    """Dense output times (s): j / fps, j = 0..H (frame 0 = the current state)."""
    return np.arange(cfg.horizon_frames + 1) / cfg.fps


@struct.dataclass
class Plan:
    """Output of `replan`: the dense reference frames and the keyframes they interpolate."""

    frames: RefFrames
    keyframes: Keyframes


def _plan_one(params: Any, stats: NormStats, robot_state: st.RobotState, ref_frame: Any, key: jax.Array,
              cfg: GeneratorConfig, lookahead: Any = None) -> Plan:
    d, k = cfg.state_dim, cfg.num_keyframes
    ell = cfg.horizon_frames if lookahead is None else lookahead
    origin, heading = st.canonical_frame(robot_state.root_pos, robot_state.root_quat)
    p = st.encode(robot_state, origin, heading, d)
    ref = st.RobotState(root_pos=ref_frame.root_pos, root_quat=ref_frame.root_quat,
                        joint_pos=ref_frame.joint_pos)
    m = st.encode(ref, origin, heading, d)
    frac = jnp.arange(k, dtype=p.dtype) / (k - 1)
    prior = stats.norm_res(frac[:, None] * (m - p)[None])  # Eq. 9, normalized
    r0 = stats.norm_res(jnp.zeros((k, d), p.dtype))[0]
    cond = stats.norm_cond(condition(p, m, ell, cfg))
    x0 = sample(_velocity(cfg, params), cond[None], prior[None], r0, key, cfg.sampler)[0]
    s = p[None] + stats.denorm_res(x0)
    kw = st.decode(s, origin, heading, d)
    times = jnp.asarray(keyframe_times(cfg), p.dtype)
    root_pos = kw.root_pos
    if d == 35:  # root translation from the reference: its world velocity, ending at the reference
        v_w = rot.quat_rotate(ref_frame.root_quat, ref_frame.root_linvel_b)
        root_pos = ref_frame.root_pos[None] + (times - cfg.horizon_s)[:, None] * v_w[None]
    kf = Keyframes(times=times, root_pos=root_pos, root_quat=sign_continuous(kw.root_quat),
                   joint_pos=kw.joint_pos)
    return Plan(frames=densify(kf, keyframe_times(cfg), frame_times(cfg)), keyframes=kf)


def _inference_cfg(cfg: GeneratorConfig) -> GeneratorConfig:
    """The config with the training-only parts reset: configs that differ only there share one compiled
    replan."""
    return cfg.replace(name="inference", data=DataConfig(), train=TrainConfig())


@functools.partial(jax.jit, static_argnames=("cfg",))
def _replan_jit(params, stats, robot_state, ref_frame, key, lookahead, cfg):
    return _plan_one(params, stats, robot_state, ref_frame, key, cfg, lookahead)


@functools.partial(jax.jit, static_argnames=("cfg",))
def _replan_batch_jit(params, stats, robot_state, ref_frame, key, lookahead, cfg):
    def fn(p, s, rs, ref, k, ell):
        return _plan_one(p, s, rs, ref, k, cfg, ell)

    return jax.vmap(fn, in_axes=(None, None, 0, 0, 0, 0))(params, stats, robot_state, ref_frame, key,
                                                          lookahead)


def _lookahead(cfg: GeneratorConfig, lookahead: Any, shape: tuple[int, ...] = ()) -> jax.Array:
    ell = cfg.horizon_frames if lookahead is None else lookahead
    return jnp.broadcast_to(jnp.asarray(ell, jnp.float32), shape)


def replan(params: Any, stats: NormStats, cfg: GeneratorConfig, robot_state: st.RobotState,
           ref_frame: Any, key: jax.Array, lookahead: Any = None) -> Plan:
    """One replanning step from the raw robot state to the tracker's dense reference buffer (jitted).

    robot_state: RobotState (root_pos (3,), root_quat (4,) wxyz, joint_pos (29,)), world frame.
    ref_frame: the reference frame the plan heads for, with root_pos, root_quat, joint_pos (RefFrames or
      RobotState fields, unbatched; the 35-D model also reads root_linvel_b). Training pairs the start
      state with the reference l >= H frames later, so pass the reference at t + horizon_s for
      near-identity tracking when the robot is on the reference.
    lookahead: frames from now to ref_frame (default horizon_frames); read only by a model with
      `model.cond_time` (the time-to-target channel of its condition), ignored otherwise.
    Returns Plan(frames=RefFrames with horizon_frames + 1 frames at 1/fps from the current state (frame 0
      = the current state), keyframes=Keyframes (K,)). With the 35-D model, root positions come from the
      reference (its world velocity, reaching ref_frame.root_pos at the end of the horizon).
    Inside your own jit/vmap, call `plan_one(params, stats, robot_state, ref_frame, key, cfg)` instead.
    """
    return _replan_jit(params, stats, robot_state, ref_frame, key, _lookahead(cfg, lookahead),
                       cfg=_inference_cfg(cfg))


def replan_batch(params: Any, stats: NormStats, cfg: GeneratorConfig, robot_state: st.RobotState,
                 ref_frame: Any, key: jax.Array, lookahead: Any = None) -> Plan:
    """`replan` vmapped over a leading batch axis of robot_state, ref_frame, key (B, 2) and lookahead
    (scalar or (B,)) (jitted)."""
    ell = _lookahead(cfg, lookahead, key.shape[:1])
    return _replan_batch_jit(params, stats, robot_state, ref_frame, key, ell, cfg=_inference_cfg(cfg))


def plan_one(params: Any, stats: NormStats, robot_state: st.RobotState, ref_frame: Any, key: jax.Array,
             cfg: GeneratorConfig, lookahead: Any = None) -> Plan:
    """The un-jitted replan (traceable: use inside an MJX env step under jit / vmap). `lookahead`: frames
    to ref_frame (default horizon_frames; read only with `model.cond_time`)."""
    return _plan_one(params, stats, robot_state, ref_frame, key, cfg, lookahead)


def episode_key(seed: Any, t: Any, scfg: SamplerConfig) -> jax.Array:
    """The sampling key of the replan at step t of an episode with `seed`: fold_in(PRNGKey(seed), t), or
    PRNGKey(seed) at every step with `fixed_noise` (one noise sample per episode)."""
    key = jax.random.PRNGKey(seed)
    return key if scfg.fixed_noise else jax.random.fold_in(key, t)
