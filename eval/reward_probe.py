"""Where a tracker's training reward goes (issue #13 item 4): the per-term tracking reward, the tracking score
and the joint error of a tracker in its own training env (MJX, impl jax on the CPU), with its sampled
(exploration) actions and with its mean actions, with the training domain randomization, pushes and
observation noise and without them; then the joints with the largest mean offset to the reference.

    python -m eval.reward_probe --tracker checkpoints/tracker --motions data_cache/train_real.npz \
        --envs 64 --steps 200 --out runs/reward_probe

Every env starts at a bin drawn uniformly (reference-state initialization) and auto-resets as in training;
the first quarter of the steps is dropped (the starts are on the reference). Each term is reported as the
share of its weight it earns (1 = on the reference). Setting pairs tell the causes apart: exploration noise
(sampled vs mean), randomization (train vs clean), and what is left: the policy's own error.
Writes results.md and results.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys

import jax
import jax.numpy as jnp
import numpy as np

from envs.tracking import TrackingEnv
from eval import policy
from heracles_jax import cli, rewards, robot
from heracles_jax.motion import load_motions, uniform_bin_probs

SETTINGS = ("train", "clean")  # the training env as configured / DR, pushes and observation noise off


def probe_env(env_cfg, setting: str, num_envs: int, impl: str = "jax") -> TrackingEnv:
    if setting not in SETTINGS:
        raise ValueError(f"setting {setting!r}: expected one of {SETTINGS}")
    cfg = env_cfg.clean() if setting == "clean" else env_cfg
    return TrackingEnv(dataclasses.replace(cfg, impl=impl), num_envs)


def make_rollout(env: TrackingEnv, tracker, env_params, steps: int, sampled: bool):
    """jitted key -> (metrics per step (T, n) dict, joint error (T, n, 29) robot - library, done (T, n))."""
    probs = uniform_bin_probs(env_params.lib)
    adr = jnp.asarray(np.asarray(env.spec.qpos_adr))

    def step(carry, key):  # the policy's own sample (as PPO's rollout draws it) or its mean
        a = tracker.policy_fn(tracker.params, tracker.normalizer, carry.obs, key if sampled else None)
        st = env.step(carry, a, probs, env_params)
        err = st.data.qpos[:, adr] - env_params.lib.joint_pos[st.info["frame"]]
        return st, (st.metrics, err, st.done)

    def run(key):
        st = env.reset(key, probs, env_params)
        return jax.lax.scan(step, st, jax.random.split(key, steps))[1]

    return jax.jit(run)


def summarize(metrics: dict, err: np.ndarray, done: np.ndarray, reward_cfg: rewards.RewardConfig) -> dict:
    """Means over the kept steps: each term's share of its weight, score, E_joint and per-joint offsets."""
    keep = slice(err.shape[0] // 4, None)
    live = done[keep] < 0.5  # an auto-reset step's qpos is the next episode's start
    m = {k: float(np.mean(v[keep])) for k, v in metrics.items()}
    out = {"score": m["score"], "terminated": m["terminated"], "E_joint": m["track/joint_err"]}
    for t, w in zip(rewards.TERMS, reward_cfg.weights):
        out[t] = m[f"reward/{t}"] / w
    e = err[keep][live]
    out["offset_share"] = float(np.sum(e.mean(0) ** 2) / np.sum((e**2).mean(0)))  # steady part of the mean square
    out["joint_mean"] = dict(zip(robot.JOINT_NAMES, e.mean(0).round(4).tolist()))
    out["joint_rms"] = dict(zip(robot.JOINT_NAMES, np.sqrt((e**2).mean(0)).round(4).tolist()))
    return out


def table(rows: dict[str, dict], top: int = 8) -> str:
    cols = ["score", "E_joint", *rewards.TERMS, "offset_share"]
    lines = ["| setting | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
    lines += [f"| {name} | " + " | ".join(f"{r[c]:.3f}" for c in cols) + " |" for name, r in rows.items()]
    last = rows[list(rows)[-1]]
    worst = sorted(last["joint_mean"], key=lambda j: -abs(last["joint_mean"][j]))[:top]
    lines += ["", f"Largest mean joint offsets, robot − reference ({list(rows)[-1]}):", "",
              "| joint | mean (rad) | rms (rad) |", "|---|---|---|"]
    lines += [f"| {j} | {last['joint_mean'][j]:+.3f} | {last['joint_rms'][j]:.3f} |" for j in worst]
    return "\n".join(lines)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tracker", default="checkpoints/tracker", help="tracker folder or policy.msgpack")
    p.add_argument("--motions", nargs="+", required=True, help="motion files/folders or a library cache")
    p.add_argument("--envs", type=int, default=64)
    p.add_argument("--steps", type=int, default=200, help="control steps per setting (first quarter dropped)")
    p.add_argument("--settings", nargs="+", default=list(SETTINGS), choices=SETTINGS)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--impl", choices=["jax", "warp"], default="jax")
    p.add_argument("--out", default="runs/reward_probe")
    a = p.parse_args(argv)
    if a.envs < 1 or a.steps < 4:
        p.error("--envs must be >= 1 and --steps >= 4")
    with cli.bad_input():
        tracker = policy.load_tracker(a.tracker)
        lib, _ = load_motions(a.motions)
    rows: dict[str, dict] = {}
    for setting in a.settings:
        env = probe_env(tracker.cfg.env, setting, a.envs, a.impl)
        env_params = env.make_params(lib)
        for sampled in (True, False):
            name = f"{setting}, {'sampled' if sampled else 'mean'} actions"
            met, err, done = jax.device_get(make_rollout(env, tracker, env_params, a.steps, sampled)(
                jax.random.PRNGKey(a.seed)))
            rows[name] = summarize(met, np.asarray(err), np.asarray(done), tracker.cfg.env.reward)
            print(f"{name}: score {rows[name]['score']:.3f} E_joint {rows[name]['E_joint']:.3f}", flush=True)
    from eval import report

    text = table(rows)
    head = (f"Tracker `{tracker.path}`, motions {' '.join(a.motions)}, {a.envs} envs × {a.steps} steps, "
            f"seed {a.seed}, impl {a.impl}. Terms: share of their weight earned.\n\n")
    report.write_md_json(a.out, dict(vars(a), rows=rows), head + text)
    print(text)


if __name__ == "__main__":
    sys.exit(cli.run(main))
