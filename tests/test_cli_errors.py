"""Bad input on the command line: one `error: ...` line, non-zero status; no warp noise unless asked for."""

import os
import pathlib
import subprocess
import sys

import jax
import jax.numpy as jnp
import pytest

from heracles_jax import cli, mjx_warp

ROOT = pathlib.Path(__file__).resolve().parents[1]
TRACKER = ROOT / "checkpoints" / "tracker" / "policy.msgpack"
GENERATOR = ROOT / "checkpoints" / "generator" / "generator.msgpack"


def _py(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    return subprocess.run([sys.executable, *args], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=timeout)


def _one_error_line(proc: subprocess.CompletedProcess, *words: str) -> str:
    assert proc.returncode != 0, proc.stdout + proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), proc.stderr
    assert "Traceback" not in proc.stderr and "Failed to import" not in proc.stdout  # (only in the error line)
    for w in words:
        assert w in lines[0], lines[0]
    return lines[0]


def test_no_warp_messages_on_import():
    proc = _py("-c", "import envs.randomize, envs.tracking, heracles_jax.sim, heracles_jax.generator.weights")
    assert proc.returncode == 0, proc.stderr
    assert "Failed to import" not in proc.stdout + proc.stderr


@pytest.mark.skipif(mjx_warp.warp_available(), reason="warp-lang is installed here")
def test_warp_request_without_warp_is_one_clear_error():
    from heracles_jax import sim

    with pytest.raises(mjx_warp.WarpUnavailableError) as e:
        sim.put_model(impl="warp")
    msg = str(e.value)
    assert "\n" not in msg and "warp-lang" in msg and ".[warp]" in msg and "No module named" in msg
    with pytest.raises(SystemExit) as e:
        cli.run(lambda argv: sim.put_model(impl="warp"))
    assert str(e.value.code).startswith("error: impl='warp' needs warp-lang")


def test_cli_helpers():
    def missing(argv):
        raise FileNotFoundError("x.npz: no such file")

    with pytest.raises(SystemExit) as e:
        cli.run(missing)
    assert e.value.code == "error: x.npz: no such file"
    assert cli.run(lambda argv: None) == 0 and cli.run(lambda argv: 3) == 3
    with pytest.raises(SystemExit) as e, cli.bad_input(prefix="--motions: "):
        raise KeyError("joint_pos")
    assert e.value.code == "error: --motions: joint_pos"
    with pytest.raises(ZeroDivisionError):  # a bug keeps its traceback
        cli.run(lambda argv: 1 / 0)


def test_sim2sim_missing_motions(capsys):
    from eval import sim2sim

    with pytest.raises(SystemExit) as e:
        sim2sim.main(["--method", f"X={TRACKER}", "--motions", "/nonexistent/motions.npz", "--quiet"])
    assert e.value.code == "error: --motions: /nonexistent/motions.npz: no such file or folder"


@pytest.mark.parametrize("content", [b"", b"\x93not msgpack at all" * 7, "truncated"])
def test_sim2sim_corrupt_policy(tmp_path, content):
    from eval import sim2sim

    bad = tmp_path / "policy.msgpack"
    bad.write_bytes(TRACKER.read_bytes()[:5000] if content == "truncated" else content)
    with pytest.raises(SystemExit) as e:
        sim2sim.main(["--method", f"X={bad}", "--quiet", "--out", str(tmp_path / "out")])
    assert str(e.value.code).startswith(f"error: method 'X': {bad}"), e.value.code


def test_sim2sim_corrupt_generator(tmp_path):
    from eval import sim2sim

    bad = tmp_path / "generator.msgpack"
    bad.write_bytes(GENERATOR.read_bytes()[:3000])
    with pytest.raises(SystemExit) as e:
        sim2sim.main(["--method", f"H={TRACKER}+{bad}", "--quiet", "--out", str(tmp_path / "out")])
    assert str(e.value.code).startswith(f"error: method 'H': {bad}"), e.value.code


def test_sim2sim_subprocess_corrupt_policy(tmp_path):
    bad = tmp_path / "policy.msgpack"
    bad.write_bytes(b"garbage")
    proc = _py("-m", "eval.sim2sim", "--method", f"X={bad}", "--quiet", "--out", str(tmp_path / "out"))
    _one_error_line(proc, "method 'X'", str(bad), "not a policy file")


def test_generator_cli_missing_motions(tmp_path):
    proc = _py("-m", "train.generator", "--motions", "/nonexistent/m.npz", "--out", str(tmp_path / "g"))
    _one_error_line(proc, "/nonexistent/m.npz")


@pytest.mark.skipif(mjx_warp.warp_available(), reason="warp-lang is installed here")
def test_bench_cli_warp_without_warp():
    proc = _py("-m", "heracles_jax.bench", "--impl", "warp", "--envs", "1", "--steps", "1")
    _one_error_line(proc, "impl='warp' needs warp-lang")


def test_graph_mode_needs_warp_and_a_known_name(capsys):
    # make bench --graph-modes (issue #13: is the warp step's CUDA graph captured once?) is for impl='warp' only
    from heracles_jax import sim
    from train import bench

    for impl, mode in (("jax", "WARP_STAGED"), ("warp", "STAGED")):
        with pytest.raises(ValueError, match="needs impl='warp'.*one of"):
            sim.put_model(impl=impl, graph_mode=mode)
    with pytest.raises(SystemExit) as e:
        bench.main(["--graph-modes", "WARP_STAGED"])  # --impl jax (the default)
    assert e.value.code == 2 and "--graph-modes needs --impl warp" in capsys.readouterr().err


def test_warp_options_set_known_fields_of_their_kind_and_refuse_the_rest(capsys):
    # make bench --warp-options (issue #13: mujoco-mjx 4.1's run_qacc_smooth=False, one measured try). The
    # setter works on MJX-warp's private options, a dataclass pytree; here a stand-in with its field kinds.
    import flax.struct

    from heracles_jax import sim
    from train import bench

    @flax.struct.dataclass
    class Opt:
        run_qacc_smooth: bool = flax.struct.field(pytree_node=False, default=True)
        iterations: int = flax.struct.field(pytree_node=False, default=3)
        tolerance: jax.Array = flax.struct.field(default_factory=lambda: jnp.full((), 1e-8, jnp.float32))

    o = sim.set_warp_options(Opt(), {"run_qacc_smooth": False, "iterations": 5, "tolerance": 1e-6})
    assert o.run_qacc_smooth is False and o.iterations == 5
    assert o.tolerance.dtype == jnp.float32 and o.tolerance.shape == () and float(o.tolerance) == pytest.approx(1e-6)
    names = r"\['iterations', 'run_qacc_smooth', 'tolerance'\]"
    with pytest.raises(ValueError, match=r"no warp option 'run_qacc'.*" + names):
        sim.set_warp_options(Opt(), {"run_qacc": False})
    for name, bad in (("run_qacc_smooth", 0), ("iterations", 2.5), ("iterations", True), ("tolerance", False)):
        with pytest.raises(ValueError, match=f"warp option {name}="):
            sim.set_warp_options(Opt(), {name: bad})
    with pytest.raises(ValueError, match="need impl='warp'"):
        sim.put_model(impl="jax", warp_options={"run_qacc_smooth": False})
    assert bench.parse_warp_option("run_qacc_smooth=False") == ("run_qacc_smooth", False)
    for argv, msg in ((["--warp-options", "run_qacc_smooth=False"], "--warp-options needs --impl warp"),
                      (["--impl", "warp", "--warp-options", "run_qacc_smooth=maybe"], "expected NAME=VALUE")):
        with pytest.raises(SystemExit) as e:
            bench.main(argv)
        assert e.value.code == 2 and msg in capsys.readouterr().err


def test_sim2sim_skips_missing_checkpoint_folders(tmp_path):
    """Issue #14: the README's table command names every baseline folder; one not trained yet is skipped
    with a note, a missing file stays an error, and nothing left is an error."""
    from eval import sim2sim
    from eval.policy import parse_method

    notes = []
    gone = tmp_path / "tracker_transformer"
    methods = [parse_method(f"Transformer={gone}"), parse_method(f"X={TRACKER}"),
               parse_method(f"H={TRACKER}+{tmp_path / 'generator_nokin'}")]
    kept = sim2sim.skip_missing_folders(methods, notes.append)
    assert [m.name for m in kept] == ["X"]
    assert notes == [f"note: method 'Transformer' skipped: checkpoint folder {gone} does not exist",
                     f"note: method 'H' skipped: checkpoint folder {tmp_path / 'generator_nokin'} does not exist"]
    with pytest.raises(SystemExit, match="none of the --method checkpoint folders exists"):
        sim2sim.skip_missing_folders(methods[:1], notes.append)
    training = tmp_path / "tracker_ifsq_bm"  # a learner state only: still in training, skipped too
    training.mkdir()
    (training / "learner.json").write_text("{}")
    notes.clear()
    assert sim2sim.skip_missing_folders([parse_method(f"iFSQ BM={training}"), methods[1]], notes.append) == \
        [methods[1]]
    assert notes == [f"note: method 'iFSQ BM' skipped: checkpoint folder {training} holds a learner state but no "
                     f"deploy file (still in training; `python -m train.export_policy {training}` writes one)"]
    missing_file = parse_method(f"Y={tmp_path / 'policy.msgpack'}")
    assert sim2sim.skip_missing_folders([missing_file], notes.append) == [missing_file]
    with pytest.raises(SystemExit, match="not found"):
        sim2sim.check_methods([missing_file], load=False)
