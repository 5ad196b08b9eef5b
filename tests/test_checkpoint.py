"""heracles_jax/checkpoint.py: round trip, keep-last-N, mismatch errors, crash safety, policy export."""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import struct

from heracles_jax import checkpoint as ck
from heracles_jax import normalizer as N

ROOT = pathlib.Path(__file__).resolve().parents[1]


@struct.dataclass
class FakeTrainState:
    params: dict
    opt_state: object
    key: jax.Array
    iteration: jax.Array
    tag: int = struct.field(pytree_node=False, default=0)


@dataclasses.dataclass(frozen=True)
class FakeConfig:
    num_envs: int = 64
    lr: float = 1e-3
    keys: tuple[str, ...] = ("a", "b")


def make_state(scale: float = 1.0, width: int = 3) -> FakeTrainState:
    w = jnp.arange(width * 2, dtype=jnp.float32).reshape(width, 2)
    params = {"w": w * scale, "b": jnp.ones(2) * scale}
    tx = optax.chain(optax.clip_by_global_norm(1.0), optax.inject_hyperparams(optax.adam)(learning_rate=1e-3))
    return FakeTrainState(params, tx.init(params), jax.random.PRNGKey(3), jnp.asarray(7, jnp.int32), tag=5)


def assert_trees_equal(a, b):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    assert len(la) == len(lb)
    for x, y in zip(la, lb):
        assert np.asarray(x).dtype == np.asarray(y).dtype
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_round_trip_keep_last_and_latest(tmp_path):
    assert ck.latest_step(tmp_path / "nothing") is None
    cfg = {"ppo": FakeConfig(), "seed": 1}
    for step in range(1, 6):
        ck.save(tmp_path, step, make_state(float(step)), cfg, keep=2)
    assert ck.all_steps(tmp_path) == [4, 5] and ck.latest_step(tmp_path) == 5
    target = make_state(0.0)
    out = ck.restore(tmp_path, target, config=cfg)
    assert_trees_equal(out, make_state(5.0))
    assert out.tag == 5 and isinstance(out, FakeTrainState)
    assert_trees_equal(ck.restore(tmp_path, target, step=4), make_state(4.0))
    assert ck.load_config(tmp_path) == {"ppo": {"num_envs": 64, "lr": 1e-3, "keys": ["a", "b"]}, "seed": 1}
    with pytest.raises(ValueError, match="already exists"):
        ck.save(tmp_path, 5, make_state(), cfg)
    with pytest.raises(FileNotFoundError, match="step 2 not in"):
        ck.restore(tmp_path, target, step=2)


def test_config_mismatch_message(tmp_path):
    ck.save(tmp_path, 1, make_state(), {"ppo": FakeConfig(), "seed": 1})
    other = {"ppo": FakeConfig(num_envs=128), "seed": 1, "extra": True}
    with pytest.raises(ck.CheckpointMismatchError) as err:
        ck.restore(tmp_path, make_state(), config=other)
    msg = str(err.value)
    assert "config of checkpoint" in msg and str(tmp_path / "1") in msg
    assert "ppo.num_envs: checkpoint 64 != current 128" in msg
    assert "extra: absent in checkpoint" in msg
    assert "lr" not in msg  # equal entries are not listed
    # differences in explicitly ignored top-level keys are accepted
    out = ck.restore(tmp_path, make_state(), config=other, ignore_config_keys=("ppo", "extra"))
    assert_trees_equal(out, make_state())


def test_comparable_fills_a_field_the_checkpoint_predates(tmp_path):
    # a checkpoint written before `lr` existed: with a `comparable` that fills its default it restores;
    # the current run's non-default value is still refused by name; without `comparable` it is refused
    ck.save(tmp_path, 1, make_state(2.0), {"ppo": {"num_envs": 64, "keys": ["a", "b"]}, "seed": 1})

    def fill(c):
        return {**c, "ppo": {"lr": 1e-3, **c["ppo"]}}

    out = ck.restore(tmp_path, make_state(), config={"ppo": FakeConfig(), "seed": 1}, comparable=fill)
    assert_trees_equal(out, make_state(2.0))
    with pytest.raises(ck.CheckpointMismatchError, match="ppo.lr: checkpoint 0.001 != current 0.01"):
        ck.restore(tmp_path, make_state(), config={"ppo": FakeConfig(lr=1e-2), "seed": 1}, comparable=fill)
    with pytest.raises(ck.CheckpointMismatchError, match="ppo.lr: absent in checkpoint"):
        ck.restore(tmp_path, make_state(), config={"ppo": FakeConfig(), "seed": 1})


def test_tree_mismatch_message(tmp_path):
    ck.save(tmp_path, 1, make_state(), {"x": 1})
    expected = r"params\.w checkpoint \(3, 2\) float32 vs current \(4, 2\)"
    with pytest.raises(ck.CheckpointMismatchError, match=expected):
        ck.restore(tmp_path, make_state(width=4))
    renamed = make_state()
    renamed = renamed.replace(params={"w2": renamed.params["w"], "b": renamed.params["b"]})
    with pytest.raises(ck.CheckpointMismatchError) as err:
        ck.restore(tmp_path, renamed)
    assert "missing in checkpoint: params.w2" in str(err.value)
    assert "params.w" in str(err.value).split("in checkpoint but not in the current state:")[1]


_CRASH_SCRIPT = r"""
import os, sys
import jax.numpy as jnp
import orbax.checkpoint as ocp
from heracles_jax import checkpoint as ck
d, point = sys.argv[1], sys.argv[2]
state = {"a": jnp.arange(1000.0), "b": jnp.ones((50, 50))}
ck.save(d, 1, state, {"run": 1})
async def crash(*args, **kwargs):
    os._exit(17)  # hard kill (no cleanup, like SIGKILL)
if point == "write":  # while the items of checkpoint 2 are being written
    ocp.JsonCheckpointHandler.async_save = crash
    ocp.JsonCheckpointHandler.save = crash
else:  # every item written and committed, just before the step folder is renamed (orbax internals)
    try:
        from orbax.checkpoint._src.path import atomicity
        original = atomicity.AtomicRenameTemporaryPath.finalize
    except (ImportError, AttributeError):
        print("NO_HOOK")
        sys.exit(0)
    async def finalize(self, *args, **kwargs):
        if self.get().name.startswith("2."):
            os._exit(17)
        return await original(self, *args, **kwargs)
    atomicity.AtomicRenameTemporaryPath.finalize = finalize
ck.save(d, 2, {"a": jnp.arange(1000.0) * 2, "b": jnp.zeros((50, 50))}, {"run": 1})
print("NOT REACHED")
"""


@pytest.mark.parametrize("point", ["write", "finalize"])
def test_crash_mid_save_keeps_previous_checkpoint(tmp_path, point):
    proc = subprocess.run(
        [sys.executable, "-c", _CRASH_SCRIPT, str(tmp_path), point], cwd=ROOT, capture_output=True, text=True,
        timeout=120, env=dict(os.environ, JAX_PLATFORMS="cpu"),
    )
    if "NO_HOOK" in proc.stdout:
        pytest.skip("this orbax version has no AtomicRenameTemporaryPath.finalize to interrupt")
    assert proc.returncode == 17, proc.stderr[-3000:]
    assert "NOT REACHED" not in proc.stdout
    leftovers = [p.name for p in tmp_path.iterdir() if p.name != "1"]
    assert leftovers and all("tmp" in name for name in leftovers), leftovers  # unfinished step 2
    assert ck.latest_step(tmp_path) == 1
    target = {"a": jnp.zeros(1000), "b": jnp.zeros((50, 50))}
    out = ck.restore(tmp_path, target, config={"run": 1})
    np.testing.assert_array_equal(out["a"], np.arange(1000.0))
    # the next save of the same step succeeds over the leftovers
    ck.save(tmp_path, 2, {"a": jnp.arange(1000.0) * 2, "b": jnp.zeros((50, 50))}, {"run": 1})
    assert ck.latest_step(tmp_path) == 2
    np.testing.assert_array_equal(ck.restore(tmp_path, target)["a"], np.arange(1000.0) * 2)


def test_export_and_load_policy(tmp_path):
    dense = {"kernel": jnp.ones((3, 2)), "bias": jnp.arange(2.0)}
    params = {"params": {"dense": dense, "log_std": jnp.zeros(2)}}
    ncfg = N.NormalizerConfig(skip_keys=("flag",))
    norm = N.init({"obs": jnp.zeros(3), "flag": jnp.zeros(1)}, ncfg)
    norm = N.update(norm, {"obs": jnp.asarray(np.random.default_rng(0).normal(size=(10, 3)), jnp.float32),
                           "flag": jnp.ones((10, 1))})
    config = {"normalizer": ncfg, "actor": {"hidden": (32, 32)}}
    path = ck.export_policy(tmp_path / "deploy" / "policy.msgpack", params, norm, config)
    p2, n2, c2 = ck.load_policy(path)
    assert_trees_equal(p2, params)
    assert isinstance(n2, N.NormalizerState)
    assert_trees_equal(n2, norm)
    ncfg_json = {"clip": 5.0, "std_min": 0.01, "skip_keys": ["flag"]}
    assert c2 == {"normalizer": ncfg_json, "actor": {"hidden": [32, 32]}}
    assert json.loads((tmp_path / "deploy" / "policy.msgpack.json").read_text()) == c2
    # the loaded artifact normalizes exactly like the training-time state
    x = {"obs": jnp.ones((2, 3)), "flag": jnp.ones((2, 1))}
    np.testing.assert_allclose(N.normalize(n2, x, ncfg)["obs"], N.normalize(norm, x, ncfg)["obs"], rtol=1e-6)
    _, none_norm, _ = ck.load_policy(ck.export_policy(tmp_path / "p2.msgpack", params, None, {}))
    assert none_norm is None
    bad = tmp_path / "bad.msgpack"
    bad.write_bytes(b"\x00not a policy")
    with pytest.raises(ValueError, match="bad.msgpack"):
        ck.load_policy(bad)
    with pytest.raises(FileNotFoundError, match="missing.msgpack"):
        ck.load_policy(tmp_path / "missing.msgpack")
