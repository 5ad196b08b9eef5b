"""PPO's phase programs (make bench's split of one iteration) and make bench's training line: the phases
compose to the fused iteration, XLA's FLOP count of one SGD step, the update's profile and --ppo-schedule.
On the toy point-mass env of train/toy_env.py, compile-light."""

from __future__ import annotations

import argparse
import dataclasses
import json

import jax
import numpy as np
import pytest

from heracles_jax import sampler as sampler_lib
from train import bench, ppo
from train.toy_env import PointMassConfig, PointMassEnv, ToyActor, ToyCritic

CFG = dataclasses.replace(ppo.PPOConfig.smoke(), num_envs=64)
SAMPLER = sampler_lib.SamplerConfig.smoke()

@pytest.fixture(scope="module")
def phase_fns():
    env = PointMassEnv(PointMassConfig(num_envs=CFG.num_envs))
    return ppo.make_train_fns(env, ToyActor(), ToyCritic(), CFG, sampler_cfg=SAMPLER, phases=True)


def test_sgd_cost_counts_forward_and_backward_of_both_nets(phase_fns):
    # make bench's roofline: XLA's FLOPs of one SGD step against the dense layers' analytic count. A
    # forward pass is 2·in·out per layer and sample, forward + backward about 3× that (the first layer
    # computes no input gradient); a step without the backward pass would come out near 1/3.
    init_fn, _, phases = phase_fns
    ts = init_fn(jax.random.PRNGKey(0))
    cost = phases["sgd_cost"](ts)
    macs = sum(k.shape[0] * k.shape[1] for params in (ts.actor_params, ts.critic_params)
               for k in jax.tree.leaves(params) if k.ndim == 2)
    assert cost["samples"] == CFG.num_envs * CFG.rollout_len // CFG.num_minibatches
    assert cost["steps_per_iteration"] == CFG.num_epochs * CFG.num_minibatches
    ratio = cost["flops"] / cost["samples"] / (6 * macs)
    assert 0.85 < ratio < 1.3, (ratio, cost, macs)
    assert cost["flops_source"] == "lowered"


def test_sgd_cost_counts_every_micro_batch(phase_fns):
    # --grad-chunks K runs one minibatch's gradient as a K-trip loop, whose body XLA counts once: the step's
    # FLOPs and bytes per sample stay those of K = 1 (a count of the body alone would be 1/K of them)
    init_fn, _, phases = phase_fns
    ts = init_fn(jax.random.PRNGKey(0))
    one = phases["sgd_cost"](ts)
    env = PointMassEnv(PointMassConfig(num_envs=CFG.num_envs))
    _, _, chunked = ppo.make_train_fns(env, ToyActor(), ToyCritic(), dataclasses.replace(CFG, grad_chunks=4),
                                       sampler_cfg=SAMPLER, phases=True)
    four = chunked["sgd_cost"](ts)
    assert four["samples"] == one["samples"]
    assert four["flops"] == pytest.approx(one["flops"], rel=0.05)
    assert four["bytes_accessed"] == pytest.approx(one["bytes_accessed"], rel=0.5)


def test_sgd_cost_falls_back_to_the_compiled_count(phase_fns, monkeypatch):
    # jax on a GPU (H100, 2026-12-21) gives no cost analysis of the lowered program: the compiled program's
    # count is used and flagged (it equals the lowered one on the CPU; on the GPU it misses cuBLAS GEMMs)
    init_fn, _, phases = phase_fns
    ts = init_fn(jax.random.PRNGKey(0))
    want = phases["sgd_cost"](ts)["flops"]
    monkeypatch.setattr(jax.stages.Lowered, "cost_analysis", lambda self: None)
    cost = phases["sgd_cost"](ts)
    assert cost["flops_source"] == "compiled"
    assert cost["flops"] == pytest.approx(want, rel=0.05)
    assert bench._sgd_roofline(cost, 0.1)["sgd_flops_source"] == "compiled"


def test_phases_compose_to_one_iteration(phase_fns):
    # make bench times the iteration as two programs (rollout, update): they must compute the same thing
    init_fn, it_fn, phases = phase_fns
    ts = init_fn(jax.random.PRNGKey(3))
    ts_b, traj, boot = phases["rollout"](ts)
    split, m_split = phases["update"](ts_b, traj, boot)
    fused, m_fused = it_fn(ts)  # donates ts: used last
    for (path, a), b in zip(jax.tree_util.tree_flatten_with_path(jax.device_get(fused))[0],
                            jax.tree.leaves(jax.device_get(split))):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6, err_msg=jax.tree_util.keystr(path))
    np.testing.assert_allclose(m_fused["loss/value"], m_split["loss/value"], rtol=1e-5)
    assert traj["obs"]["state"].shape[:2] == (CFG.rollout_len, CFG.num_envs)


def test_bench_profiles_the_update_phase(phase_fns, tmp_path):
    # make bench --profile: the update phase traced and its kernels summed (train/profile_summary.py)
    init_fn, _, phases = phase_fns
    s = bench._profile_update(phases, init_fn(jax.random.PRNGKey(1)), tmp_path, calls=2)
    assert s["kernels_per_call"] > 10 and 0 < s["busy_s"] and s["span_s"] > 0
    assert sum(r["share"] for r in s["categories"]) == pytest.approx(1.0)
    assert json.loads((tmp_path / "profile_summary.json").read_text())["calls"] == 2


def test_bench_ppo_schedule_flag():
    # make bench --ppo-schedule: the training line's schedule replaced, the preset's kept for 'preset'
    assert bench.parse_schedule("preset") is None
    assert bench.parse_schedule("2,4") == (2, 4)
    for bad in ("2", "0,4", "a,b", "2,4,1"):
        with pytest.raises(argparse.ArgumentTypeError, match="EPOCHS,MINIBATCHES|at least 1"):
            bench.parse_schedule(bad)
    base = bench.train_config(64, "jax", "gpu", "float32")
    fast = bench.train_config(64, "jax", "gpu", "float32", schedule=(2, 8))
    assert (fast.ppo.num_epochs, fast.ppo.num_minibatches) == (2, 8)
    assert (base.ppo.num_epochs, base.ppo.num_minibatches) == (5, 4)  # the paper's schedule stays the preset
    assert dataclasses.replace(fast, ppo=base.ppo) == base
    # --dtype preset (the default): the preset's own, bf16 heads for the gpu iFSQ tracker only
    assert bench.train_config(64, "jax", "gpu", "preset").net.dtype == "bfloat16" == \
        bench.train_config(64, "jax", "paper", "preset").net.dtype
    assert base.net.dtype == "float32" and bench.train_config(64, "jax", "smoke", "preset").net.dtype == "float32"
    assert {p: bench.train_config(64, "jax", "gpu", "preset", policy=p).net.dtype
            for p in ("mlp", "transformer", "vqvae", "ifsq_bm", "ifsq_h")} == dict.fromkeys(
        ("mlp", "transformer", "vqvae", "ifsq_bm", "ifsq_h"), "float32")
    assert bench.profile_name(fast, "bfloat16", "default") == "bfloat16_default_e2m8"
    tf = bench.train_config(64, "jax", "gpu", "float32", policy="transformer", grad_chunks=4)
    assert tf.ppo.grad_chunks == 4 and bench.profile_name(tf, "float32", "default") == \
        "transformer_float32_default_e5m4k4"


def test_bench_policy_flag_times_the_named_tracker_policy(capsys):
    # make bench --policy: a training line of each Tab. 4 policy, with its own observations and actor
    mlp = bench.train_config(64, "jax", "gpu", "float32", policy="mlp")
    assert (mlp.policy, mlp.env.bm_obs, mlp.env.height_obs, mlp.net.policy) == ("mlp", True, False, "mlp")
    ifsq_h = bench.train_config(64, "jax", "gpu", "float32", policy="ifsq_h")
    assert (ifsq_h.env.bm_obs, ifsq_h.env.height_obs, ifsq_h.net.policy) == (False, True, "ifsq")
    assert bench.profile_name(mlp, "float32", "default") == "mlp_float32_default_e5m4"
    assert bench.profile_name(bench.train_config(64, "jax", "gpu", "float32"), "float32", "default") == \
        "float32_default_e5m4"
    with pytest.raises(SystemExit) as e:
        bench.main(["--what", "train", "--policy", "lstm"])
    assert e.value.code == 2 and "invalid choice: 'lstm'" in capsys.readouterr().err


def test_update_memory_shrinks_with_grad_chunks():
    # train.update_memory: XLA's analysis of one minibatch's gradient program; micro-batches divide the
    # backward pass's live activations (not exactly by K: the params' gradients stay), and a K that does not
    # divide the minibatch is named
    from train import update_memory as um

    one, four = um.update_memory("mlp", (1, 4), 64, "smoke")
    assert one["minibatch"] == four["minibatch"] == 64 * 24 // 4
    assert one["args_gib"] == four["args_gib"] and 0 < four["temp_gib"] < one["temp_gib"] / 2
    # the same update in K pieces: the same arithmetic per sample (up to the K-way gradient sum)
    assert four["mflop_per_sample"] == pytest.approx(one["mflop_per_sample"], rel=0.02)
    assert one["kb_accessed_per_sample"] > 0 and one["dtype"] == "float32"
    with pytest.raises(ValueError, match="minibatch size 384 must be divisible by grad_chunks = 5"):
        um.update_memory("mlp", (5,), 64, "smoke")
