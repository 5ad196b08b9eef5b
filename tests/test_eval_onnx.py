"""eval.onnx_policy: `onnx:` methods of eval.sim2sim give the JAX path's clip outcomes; bad files are one line.

An untrained (smoke) tracker and generator are exported with `python -m eval.export` and evaluated next to
their JAX originals on two short synthetic windows (stand, 4 s: the untrained tracker falls and the early
stop comes at frame 170; weight_shift@0, 167 frames, run to its end): the completion rate and the simulated
frames (where the stop comes) must agree to the frame (per-frame errors differ by <= 5e-7).
"""

import json
import pathlib
import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("onnxruntime")
pytest.importorskip("jax2onnx")

from eval import export, onnx_policy, policy, sim2sim  # noqa: E402
from eval.onnx_policy import OnnxGenerator, OnnxTracker  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
FLAGS = ["--sets", "full", "--max-clips", "2", "--max-seconds", "4", "--push-sweep", "--workers", "1", "--quiet"]


@pytest.fixture(scope="module")
def artifacts(tmp_path_factory):
    root = tmp_path_factory.mktemp("onnx_eval")
    trk = policy.export_untrained_tracker(root / "trk").parent
    gen = policy.export_untrained_generator(root / "gen" / "generator.msgpack").parent
    assert export.main(["--tracker", str(trk), "--out", str(root / "policy.onnx")]) == 0
    assert export.main(["--generator", str(gen), "--out", str(root / "generator.onnx")]) == 0
    return root, trk, gen


def _main(*argv: str) -> str:
    with pytest.raises(SystemExit) as e:
        sim2sim.main(list(argv))
    return str(e.value.code)


def test_loaded_graphs_match_the_jax_artifacts(artifacts):
    root, trk_dir, gen_dir = artifacts
    trk, otrk = policy.load_tracker(trk_dir), policy.load_tracker(f"onnx:{root / 'policy.onnx'}")
    assert isinstance(otrk, OnnxTracker) and otrk.cfg.policy == trk.cfg.policy == "ifsq"
    assert otrk.cfg.net.policy == trk.cfg.net.policy
    old = onnx_policy.env_config({}, otrk.obs_shapes, "old.onnx")  # a file written without env_config
    for k in export.ENV_KEYS:
        assert getattr(otrk.env_cfg, k) == getattr(trk.env_cfg, k) == getattr(old, k), k
    shapes = export.actor_obs_shapes(trk)
    assert otrk.obs_shapes == shapes
    rng = np.random.default_rng(0)
    obs = {k: rng.normal(size=s).astype(np.float32) for k, s in shapes.items()}
    want = np.asarray(trk.policy_fn(trk.params, trk.normalizer, obs))
    np.testing.assert_allclose(np.asarray(otrk.policy_fn(None, None, obs)), want, atol=1e-5, rtol=0)
    gen, ogen = policy.load_generator(gen_dir), policy.load_generator(root / "generator.onnx")
    assert isinstance(ogen, OnnxGenerator)
    for k in ("state_dim", "horizon_frames", "num_keyframes", "fps", "sampler"):
        assert getattr(ogen.cfg, k) == getattr(gen.cfg, k), k


def test_sim2sim_onnx_methods_give_the_jax_outcomes(artifacts, tmp_path):
    root, trk, gen = artifacts
    pol, gon = f"onnx:{root / 'policy.onnx'}", f"onnx:{root / 'generator.onnx'}"
    methods = {"J": str(trk), "O": pol, "JH": f"{trk}+{gen}", "OH": f"{pol}+{gon}", "OJH": f"{pol}+{gen}"}
    out = tmp_path / "eval"
    assert sim2sim.main([a for n, m in methods.items() for a in ("--method", f"{n}={m}")] + FLAGS +
                        ["--out", str(out)]) == 0
    res = json.loads((out / "results.json").read_text())
    by = {(c["method"], c["clip"]): c for c in res["clips"]}
    clips = sorted({c for _, c in by})
    assert len(clips) == 2
    for a, b in (("J", "O"), ("JH", "OH"), ("JH", "OJH")):
        for c in clips:
            ra, rb = by[a, c], by[b, c]
            assert (rb["simulated"], rb["stopped"]) == (ra["simulated"], ra["stopped"]), (a, b, c)
            assert rb["cr"] == pytest.approx(ra["cr"], abs=1e-12), (a, b, c)
            assert rb["replans"] == ra["replans"], (a, b, c)
    assert any(by["J", c]["stopped"] for c in clips)  # the early stop's frame is part of what is compared
    cr = {a["method"]: a["cr"] for a in res["aggregates"]}
    assert cr["O"] == cr["J"] and cr["OH"] == cr["JH"] == cr["OJH"], cr


def test_missing_and_corrupt_onnx_files(artifacts, tmp_path):
    root, trk, _ = artifacts
    out = ["--out", str(tmp_path / "out"), "--quiet"]
    missing = tmp_path / "none" / "policy.onnx"
    assert _main("--method", f"X=onnx:{missing}", *out) == f"error: method 'X': tracker {missing} not found"
    assert _main("--method", f"X={trk}+onnx:{missing}", *out) == f"error: method 'X': generator {missing} not found"
    bad = tmp_path / "policy.onnx"
    bad.write_bytes(b"\x08\x07garbage" * 9)
    assert _main("--method", f"X=onnx:{bad}", *out).startswith(f"error: method 'X': {bad}: not a readable ONNX model")
    wrong = f"error: method 'X': {root / 'generator.onnx'}: not an exported tracker graph"
    assert _main("--method", f"X=onnx:{root / 'generator.onnx'}", *out).startswith(wrong)
    msg = _main("--method", f"X={trk}+onnx:{root / 'generator.onnx'}@warm_start=0", *out)
    assert msg.startswith("error: method 'X': sampler options ['warm_start'] cannot change an exported")


def test_subprocess_corrupt_onnx_is_one_line(tmp_path):
    bad = tmp_path / "policy.onnx"
    bad.write_bytes(b"not onnx")
    proc = subprocess.run([sys.executable, "-m", "eval.sim2sim", "--method", f"X=onnx:{bad}", "--quiet"],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode != 0 and len(lines) == 1, proc.stderr
    assert lines[0].startswith(f"error: method 'X': {bad}: not a readable ONNX model"), lines[0]
