"""End to end: `python -m eval.sim2sim` on tiny untrained checkpoints (same export functions as training)
writes the tables, JSON, CSV and the robustness plot; results do not depend on the number of workers;
method specs and checkpoint discovery."""

import csv
import json
import os

import pytest

from eval import parallel, policy, sim2sim
from eval.policy import MethodSpec, parse_method


@pytest.fixture(scope="module")
def ckpts(tmp_path_factory):
    root = tmp_path_factory.mktemp("ckpts")
    policy.export_untrained_tracker(root / "tracker")
    (root / "generator").mkdir()
    policy.export_untrained_generator(root / "generator" / "generator.msgpack")
    return root


def test_parse_method():
    m = parse_method("w/o warm start=a/policy.msgpack+b/gen@warm_start=0,noise_scale=0.5,replan_every=4")
    assert m == MethodSpec("w/o warm start", "a/policy.msgpack", "b/gen",
                           (("warm_start", False), ("noise_scale", 0.5), ("replan_every", 4)))
    assert m.sampler_overrides() == {"warm_start": False, "noise_scale": 0.5}
    assert m.option("replan_every") == 4
    assert parse_method("MLP=x") == MethodSpec("MLP", "x")
    with pytest.raises(ValueError, match="NAME=TRACKER"):
        parse_method("no_equals_sign")
    with pytest.raises(ValueError, match="unknown option"):
        parse_method("A=x+y@warm=1")
    with pytest.raises(ValueError, match="without a generator"):
        parse_method("A=x@warm_start=0")
    with pytest.raises(ValueError, match="gate_height='abc' is not a number"):
        parse_method("A=x+y@gate_height=abc")
    with pytest.raises(ValueError, match="lookahead='1.5' is not an integer"):
        parse_method("A=x+y@lookahead=1.5")
    assert parse_method("A=x+y@gate_tilt=1").gate() == (float("inf"), 1.0)


def test_default_methods(ckpts, tmp_path):
    ms = sim2sim.default_methods(ckpts)
    assert [m.name for m in ms] == ["iFSQ", "Heracles", "Heracles gated"]
    assert ms[1].generator.endswith("generator/generator.msgpack") and ms[0].tracker == ms[1].tracker
    assert ms[2].generator == ms[1].generator and ms[2].option("gate_height") == 0.1 and ms[1].options == ()
    assert sim2sim.default_methods(tmp_path) == []


def test_linked_variant_rows(ckpts, tmp_path):
    """`train.generator_variant --link`: a generator_<tag>/ folder holding only variant.json is a row of its
    source with the sampler settings (no second copy of the weights); a broken link is an error naming it."""
    from train import generator_variant

    d = tmp_path / "ck"
    d.mkdir()
    for name in ("tracker", "generator"):
        (d / name).symlink_to(ckpts / name, target_is_directory=True)
    vj = generator_variant.write_variant(d / "generator", {"warm_start": False}, d / "generator_nowarm", link=True)
    assert sorted(p.name for p in vj.parent.iterdir()) == ["variant.json"]
    ms = sim2sim.default_methods(d)
    assert [m.name for m in ms] == ["iFSQ", "Heracles", "Heracles gated", "Heracles nowarm"]
    assert ms[3].generator == ms[1].generator and ms[3].sampler_overrides() == {"warm_start": False}
    g = policy.load_generator(vj.parent, {"t_start": 0.5})  # the folder itself loads too (fidelity rows)
    assert g.cfg.sampler.warm_start is False and g.cfg.sampler.t_start == 0.5
    assert str(policy.generator_file(vj.parent)) == ms[1].generator  # --method X=TRACKER+generator_nowarm
    chain = generator_variant.write_variant(vj.parent, {"t_start": 0.5}, d / "chain", link=True)
    assert json.loads(chain.read_text())["source"] == "../generator/generator.msgpack"
    assert policy.load_generator(chain.parent).cfg.sampler == g.cfg.sampler  # both settings, one hop
    (d / "generator_bad").mkdir()
    (d / "generator_bad" / "variant.json").write_text('{"source": "../nowhere/generator.msgpack", '
                                                      '"sampler": {}, "link": true}')
    with pytest.raises(SystemExit, match="generator_bad/variant.json: its source .*nowhere"):
        sim2sim.default_methods(d)
    (d / "generator_bad" / "variant.json").write_text('{"source": "../generator", "sampler": {}}')
    with pytest.raises(SystemExit, match="no generator.msgpack beside it"):
        sim2sim.default_methods(d)


def test_rows(ckpts):
    """--rows picks default rows by name, in the given order; an unknown row or --rows with --method is an
    error naming the problem."""
    args = sim2sim.build_parser().parse_args(["--checkpoints", str(ckpts), "--rows", "Heracles gated", "iFSQ"])
    ms, source = sim2sim.given_methods(args)
    assert [m.name for m in ms] == ["Heracles gated", "iFSQ"] and str(ckpts) in source
    with pytest.raises(SystemExit, match="'Heracles nokin': not a row of .*rows: 'iFSQ', 'Heracles'"):
        sim2sim.given_methods(sim2sim.build_parser().parse_args(
            ["--checkpoints", str(ckpts), "--rows", "iFSQ", "Heracles nokin"]))
    with pytest.raises(SystemExit, match="does not combine with --method"):
        sim2sim.given_methods(sim2sim.build_parser().parse_args(["--method", "A=x", "--rows", "iFSQ"]))


def test_sim2sim_writes_tables(ckpts, tmp_path):
    out = tmp_path / "eval"
    trk, gen = ckpts / "tracker", ckpts / "generator" / "generator.msgpack"
    argv = ["--method", f"iFSQ={trk}", "--method", f"Heracles={trk}+{gen}",
            "--method", f"Heracles w/o warm start={trk}+{gen}@warm_start=0", "--baseline", "iFSQ",
            "--sets", "full", "discretized", "--max-clips", "2", "--max-seconds", "1.5",
            "--push-sweep", "0.5", "--push-interval", "0.5", "--workers", "1", "--out", str(out), "--quiet"]
    assert sim2sim.main(argv) == 0
    md = (out / "results.md").read_text()
    assert "Full test set" in md and "Discretized" in md and "Robustness" in md and "× real time" in md
    assert "| iFSQ (baseline) |" in md and "| Heracles w/o warm start |" in md and "%)" in md
    fid = md.split("### Plan fidelity")[1]  # the open-loop section, one row per generator method
    assert "| Heracles |" in fid and "| Heracles w/o warm start |" in fid and "| iFSQ |" not in fid
    data = json.loads((out / "results.json").read_text())
    assert len(data["clips"]) == 3 * (2 + 2 + 2)  # methods × (full + discretized + pushed full)
    assert {(a["set"], a["push"]) for a in data["aggregates"]} == {("full", 0.0), ("discretized", 0.0),
                                                                    ("full", 0.5)}
    for c in data["clips"]:
        assert 0.0 <= c["cr"] <= 1.0 and c["frames"] <= 75 and c["simulated"] >= 1
    rows = list(csv.DictReader(open(out / "results.csv")))
    assert len(rows) == 18 + 9 and sum(r["clip"] == "ALL" for r in rows) == 9
    assert (out / "robustness.png").stat().st_size > 5000
    assert all(c["replans"] > 0 for c in data["clips"] if c["method"] != "iFSQ")

    # the same jobs in two spawned workers: identical results (seeds travel with the jobs)
    methods = [parse_method(f"iFSQ={trk}"), parse_method(f"Heracles={trk}+{gen}")]
    from eval.sets import build_sets
    from heracles_jax.motion import library, synthetic

    cl = synthetic.synthetic_clips()
    lib, meta = library.library_from_clips([cl[0], cl[4]], fk="host")
    sets = build_sets(lib, meta, ["full"], max_seconds=1.0, max_clips=2)
    jobs = sim2sim.make_jobs(methods, sets, sim2sim.RolloutConfig(), [1.0], "full", 0.4, seed=5)
    one = parallel.run_jobs(jobs, workers=1)
    two = parallel.run_jobs(jobs, workers=2, cache_dir=parallel.default_cache_dir())
    assert os.getpid() not in {r["pid"] for r in two}
    keys = ("cr", "joint_err", "height_err", "ori_err", "linvel_err", "simulated", "pushes")
    assert [[r[k] for k in keys] for r in one] == [[r[k] for k in keys] for r in two]


def test_default_rows_leave_out_a_baseline_still_in_training_with_a_note(ckpts, tmp_path):
    d = tmp_path / "ck"
    d.mkdir()
    (d / "tracker").symlink_to(ckpts / "tracker", target_is_directory=True)
    (d / "tracker_transformer").mkdir()
    (d / "tracker_transformer" / "learner.json").write_text("{}")
    (d / "tracker_mlp").mkdir()  # an empty folder is no row and no note
    notes = []
    ms = sim2sim.default_methods(d, log=notes.append)
    assert [m.name for m in ms] == ["iFSQ"]
    assert len(notes) == 1 and "'Transformer' left out" in notes[0] and "train.export_policy" in notes[0]
