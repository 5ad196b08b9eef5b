"""train.tracker: presets, the config round trip that --resume relies on, and argument handling."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from heracles_jax import checkpoint, runlog
from train import tracker


@pytest.mark.parametrize("preset", ["smoke", "gpu", "paper"])
@pytest.mark.parametrize("policy", list(tracker.POLICIES))
def test_config_round_trip(preset, policy):
    cfg = tracker.TrackerConfig.preset_config(preset, policy)
    d = json.loads(json.dumps(checkpoint.config_to_dict(cfg)))
    assert tracker.config_from_dict(d) == cfg
    assert cfg.env.bm_obs == (policy in ("mlp", "transformer", "vqvae", "ifsq_bm"))
    assert cfg.env.height_obs == (policy in ("ifsq_bm", "ifsq_h"))
    assert cfg.net.policy == tracker.POLICIES[policy].net


def test_presets_scale_up():
    s, g, p = (tracker.TrackerConfig.preset_config(n) for n in ("smoke", "gpu", "paper"))
    assert s.ppo.num_envs < g.ppo.num_envs <= p.ppo.num_envs == 16384
    assert s.env.impl == "jax" and g.env.impl == "warp"
    with pytest.raises(ValueError, match="unknown preset"):
        tracker.TrackerConfig.preset_config("huge")


def test_unknown_config_key_is_an_error():
    d = checkpoint.config_to_dict(tracker.TrackerConfig.preset_config("smoke"))
    d["env"]["not_a_field"] = 1
    with pytest.raises(ValueError, match="not_a_field"):
        tracker.config_from_dict(d)


def test_parse_flags(tmp_path, capsys):
    cfg, out, resume, overwrite, time_limit, _, grow = tracker.parse(
        ["--preset", "smoke", "--envs", "32", "--steps", "1000", "--impl", "jax", "--out", str(tmp_path / "r"),
         "--time-limit", "90"]
    )
    assert cfg.ppo.num_envs == 32 and cfg.iterations == -(-1000 // (32 * 24)) and not resume and not overwrite
    assert not grow
    assert time_limit == 90.0 and tracker.parse([])[4] is None
    with pytest.raises(SystemExit):
        tracker.parse(["--time-limit", "-1"])
    assert dataclasses.replace(cfg, iterations=1).iterations == 1
    with pytest.raises(SystemExit):
        tracker.parse(["--resume", str(tmp_path / "missing")])
    assert tracker.parse(["--grad-chunks", "4"]).cfg.ppo.grad_chunks == 4 and cfg.ppo.grad_chunks == 1
    for bad in ("0", "7"):  # the smoke minibatch is 64 · 24 / 4 = 384 samples
        with pytest.raises(SystemExit):
            tracker.parse(["--grad-chunks", bad])
        assert f"--grad-chunks {bad}: must be at least 1 and divide the minibatch of 384" in capsys.readouterr().err


def _toy_build(cfg, devices=None, clip_order=None, grow=False, clips=("toy",), bins=(8,)):
    # train.tracker's loop on the toy env (the TrackingEnv iteration takes a minute to compile on this CPU);
    # its clips are `clips` with `bins` sampler bins each, and like the real build it refuses a learner state
    # of other clips, except (grow) one whose clips come first
    import types

    if clip_order is not None and (list(clip_order) != list(clips)[:len(clip_order)] if grow
                                   else list(clip_order) != list(clips)):
        raise SystemExit(f"other clips than expected: {clip_order}")

    from train import ppo
    from train.toy_env import PointMassConfig, PointMassEnv, ToyActor, ToyCritic

    env = PointMassEnv(PointMassConfig(num_envs=cfg.ppo.num_envs, num_bins=sum(bins)))
    bin_clip = np.repeat(np.arange(len(bins)), bins)
    init_fn, iteration_fn = ppo.make_train_fns(env, ToyActor(), ToyCritic(), cfg.ppo, sampler_cfg=cfg.sampler,
                                               bin_clip=bin_clip)
    return env, None, init_fn, iteration_fn, ToyActor(), types.SimpleNamespace(clip_names=tuple(clips))


def test_continue_from_learner_state_keeps_training_continuous(tmp_path, monkeypatch):
    # --continue: the learner state (no env state) of a finished run goes on in a new folder with fresh
    # envs: params, optimizers, normalizer and sampler are exactly the saved ones, the curve and the
    # iteration count go on, and the losses stay in the range of the run they continue.
    from heracles_jax import sampler as sampler_lib
    from heracles_jax import tree_file
    from train import ppo

    monkeypatch.setattr(tracker, "build", _toy_build)
    src = tmp_path / "src"
    a = tracker.parse(["--policy", "mlp", "--envs", "16", "--iterations", "12", "--out", str(src)])
    cfg = dataclasses.replace(a.cfg, log_every=1)
    src_ts = tracker.train(cfg, src, quiet=True)
    manifest = tree_file.read_manifest(src, tracker.LEARNER)
    assert manifest["extra"]["iteration"] == 12 and all(p["bytes"] <= tree_file.MAX_PART_BYTES
                                                        for p in manifest["parts"])
    saved = jax.device_get(ppo.learner_state(src_ts))
    # --grad-chunks (memory only) may change on the way
    b = tracker.parse(["--continue", str(src), "--iterations", "20", "--out", str(tmp_path / "next"),
                       "--grad-chunks", "2"])
    assert b.continue_from == src and b.cfg.iterations == 20 and b.cfg.ppo.grad_chunks == 2
    assert dataclasses.replace(b.cfg.ppo, grad_chunks=1) == cfg.ppo
    seen = {}
    orig_load = tracker.load_learner

    def spy(s, ts, conf, **kw):
        seen["ts"] = jax.device_get(ppo.learner_state(orig_load(s, ts, conf, **kw)))
        return orig_load(s, ts, conf, **kw)

    monkeypatch.setattr(tracker, "load_learner", spy)
    ts = tracker.train(dataclasses.replace(b.cfg, log_every=1), b.out, quiet=True, continue_from=b.continue_from)
    assert int(ts.iteration) == 20
    for (path, x), y in zip(jax.tree_util.tree_flatten_with_path(saved)[0], jax.tree.leaves(seen["ts"])):
        np.testing.assert_array_equal(x, y, err_msg=jax.tree_util.keystr(path))
    p_saved = sampler_lib.probabilities(jax.tree.map(jnp.asarray, saved["sampler"]), cfg.sampler)
    p_loaded = sampler_lib.probabilities(jax.tree.map(jnp.asarray, seen["ts"]["sampler"]), cfg.sampler)
    np.testing.assert_array_equal(p_saved, p_loaded)
    rows = runlog.CsvLog(b.out / "metrics.csv", resume=True).read()
    np.testing.assert_array_equal(rows["iteration"], np.arange(1, 21))
    assert np.all(np.diff(rows["env_steps"]) == 16 * 24) and np.all(np.diff(rows["wall_s"]) >= 0)
    before, after = rows["loss/value"][8:12], rows["loss/value"][12:16]
    assert np.all(np.isfinite(after)) and after.mean() < 5 * before.mean() + 1e-3, (before, after)
    assert (b.out / f"{tracker.LEARNER}.json").is_file() and (b.out / "policy.msgpack").is_file()


def test_continue_refuses_another_config(tmp_path, monkeypatch):
    from heracles_jax import tree_file

    monkeypatch.setattr(tracker, "build", _toy_build)
    src = tmp_path / "src"
    a = tracker.parse(["--policy", "mlp", "--envs", "16", "--iterations", "1", "--out", str(src)])
    tracker.train(a.cfg, src, quiet=True)
    with pytest.raises(SystemExit):  # the preset comes from the folder; changing it is refused at parse time
        tracker.parse(["--continue", str(src), "--preset", "gpu"])
    with pytest.raises(SystemExit):
        tracker.parse(["--continue", str(src), "--resume", str(src)])
    other = dataclasses.replace(a.cfg, ppo=dataclasses.replace(a.cfg.ppo, entropy_coef=0.01), iterations=3)
    with pytest.raises(tree_file.TreeFileError, match="ppo.entropy_coef"):
        tracker.train(other, tmp_path / "next", quiet=True, continue_from=src)


def test_continue_takes_a_learner_written_before_a_config_field_existed(tmp_path, monkeypatch):
    # the baselines' learner states predate net.vq_norm: a field absent in the saved config means its
    # default (as config.json loads), so they continue; a saved run without the field against a current
    # value other than the default is still refused, by name
    from heracles_jax import tree_file
    from train import ppo

    monkeypatch.setattr(tracker, "build", _toy_build)
    src = tmp_path / "src"
    a = tracker.parse(["--policy", "mlp", "--envs", "16", "--iterations", "1", "--out", str(src)])
    cfg = dataclasses.replace(a.cfg, net=dataclasses.replace(a.cfg.net, vq_norm="none"))
    ts = tracker.train(cfg, src, quiet=True)
    path = src / f"{tracker.LEARNER}.json"
    manifest = json.loads(path.read_text())
    assert manifest["config"]["net"].pop("vq_norm") == "none"
    path.write_text(json.dumps(manifest))
    loaded = tracker.load_learner(src, ts, checkpoint.config_to_dict(cfg))
    for x, y in zip(jax.tree.leaves(jax.device_get(ppo.learner_state(ts))),
                    jax.tree.leaves(jax.device_get(ppo.learner_state(loaded))), strict=True):
        np.testing.assert_array_equal(x, y)
    l2 = checkpoint.config_to_dict(dataclasses.replace(cfg, net=dataclasses.replace(cfg.net, vq_norm="l2")))
    with pytest.raises(tree_file.TreeFileError, match="net.vq_norm: checkpoint 'none' != current 'l2'"):
        tracker.load_learner(src, ts, l2)


def test_shipped_learner_state_is_whole_and_matches_the_deploy_file():
    # checkpoints/tracker is continued by `--continue`: its parts must pass the manifest's sha256 check and
    # hold the very actor and normalizer of the shipped policy.msgpack
    import pathlib

    import flax.serialization

    from heracles_jax import tree_file

    d = pathlib.Path(__file__).resolve().parents[1] / "checkpoints" / "tracker"
    manifest = tree_file.read_manifest(d, tracker.LEARNER)
    assert all(p["bytes"] <= tree_file.MAX_PART_BYTES for p in manifest["parts"])
    state = flax.serialization.msgpack_restore(tree_file._read_blob(d, manifest))
    params, normalizer, conf = checkpoint.load_policy(d / "policy.msgpack")
    flat_l = jax.tree_util.tree_leaves_with_path(state["actor_params"])
    flat_p = jax.tree.leaves(params)
    assert len(flat_l) == len(flat_p) > 0
    for (path, a), b in zip(flat_l, flat_p):
        np.testing.assert_array_equal(a, b, err_msg=jax.tree_util.keystr(path))
    np.testing.assert_array_equal(state["normalizer"]["count"], normalizer.count)
    assert int(state["iteration"]) == manifest["extra"]["iteration"]
    assert tracker.config_from_dict(manifest["config"]).net == tracker.config_from_dict(
        json.loads((d / "config.json").read_text())).net


def test_continue_from_a_deploy_only_folder_warm_starts_the_actor(tmp_path, monkeypatch):
    # a folder with policy.msgpack but no learner state: actor and normalizer come from the deploy file,
    # the critic and optimizers restart from init, the iteration count goes on from metrics.csv
    monkeypatch.setattr(tracker, "build", _toy_build)
    src = tmp_path / "src"
    a = tracker.parse(["--policy", "mlp", "--envs", "16", "--iterations", "3", "--out", str(src)])
    src_ts = tracker.train(dataclasses.replace(a.cfg, log_every=1), src, quiet=True)
    for f in src.glob(f"{tracker.LEARNER}.*"):
        f.unlink()
    _, init_fn, *_ = _toy_build(a.cfg)[1:]
    ts, it0 = tracker.warm_start_from_policy(a.cfg, init_fn, src)
    fresh = init_fn(jax.random.fold_in(jax.random.PRNGKey(a.cfg.seed), 3))
    assert it0 == 3 and int(ts.iteration) == 3
    for x, y in zip(jax.tree.leaves(jax.device_get(src_ts.actor_params)),
                    jax.tree.leaves(jax.device_get(ts.actor_params))):
        np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(jax.device_get(src_ts.normalizer.count), jax.device_get(ts.normalizer.count))
    for x, y in zip(jax.tree.leaves(jax.device_get(fresh.critic_params)),
                    jax.tree.leaves(jax.device_get(ts.critic_params))):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(*(np.asarray(jax.tree.leaves(t.actor_params)[0]) for t in (fresh, ts)))
    (src / "policy.msgpack").unlink()
    with pytest.raises(SystemExit, match="neither learner.json nor policy.msgpack"):
        tracker.warm_start_from_policy(a.cfg, init_fn, src)


def test_export_policy_from_learner_state_matches_the_runs_own(tmp_path, monkeypatch):
    # train.export_policy rebuilds the deploy file of a run that brought back only its learner state:
    # the same actor params, normalizer and config as the file the run wrote itself
    from train import export_policy

    monkeypatch.setattr(tracker, "build", _toy_build)
    a = tracker.parse(["--policy", "mlp", "--envs", "16", "--iterations", "3", "--out", str(tmp_path / "r")])
    tracker.train(a.cfg, a.out, quiet=True)
    own = checkpoint.load_policy(a.out / "policy.msgpack")
    path = export_policy.export_from_learner(a.out, tmp_path / "exported.msgpack")
    new = checkpoint.load_policy(path)
    assert new[2] == own[2]
    for x, y in zip(jax.tree.leaves(own[:2]), jax.tree.leaves(new[:2]), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    (a.out / "learner.json").unlink()
    with pytest.raises(SystemExit, match="no learner.json"):
        export_policy.export_from_learner(a.out)


def test_continue_takes_the_same_corpus_at_another_path(tmp_path, monkeypatch):
    # a learner state names its corpus by path; --continue --motions points at the same clips elsewhere (the
    # path is not part of the learner's identity), and a corpus with other clips is refused, naming both
    monkeypatch.setattr(tracker, "build", _toy_build)
    src = tmp_path / "src"
    a = tracker.parse(["--policy", "mlp", "--envs", "16", "--iterations", "2", "--out", str(src)])
    tracker.train(a.cfg, src, quiet=True)
    moved = tmp_path / "elsewhere" / "train.npz"
    b = tracker.parse(["--continue", str(src), "--motions", str(moved), "--iterations", "3", "--out",
                       str(tmp_path / "next")])
    assert b.cfg.motions == (str(moved.absolute()),)
    ts = tracker.train(b.cfg, b.out, quiet=True, continue_from=b.continue_from)
    assert int(ts.iteration) == 3
    assert tracker.recorded_clip_order(src) == ["toy"]  # the learner state records its clip order
    learner = src / "learner.json"
    manifest = json.loads(learner.read_text())
    learner.write_text(json.dumps(dict(manifest, extra=dict(manifest["extra"], clip_names=["other_clip"]))))
    with pytest.raises(SystemExit, match="other clips"):
        tracker.train(b.cfg, tmp_path / "next2", quiet=True, continue_from=b.continue_from)
    learner.unlink()  # a deploy file alone (no learner state): its motion_clips are the record
    assert tracker.recorded_clip_order(src) == ["toy"]
    with pytest.raises(SystemExit):  # --resume is exact: its motions stay
        tracker.parse(["--resume", str(src), "--motions", str(moved)])


def test_build_puts_the_corpus_in_the_learners_clip_order_or_refuses():
    # the real build (synthetic corpus, nothing compiled): the learner's order is taken, other clips refused
    cfg = tracker.parse(["--envs", "2", "--impl", "jax"]).cfg
    order = list(reversed(tracker.load_motions(None)[1].clip_names))
    *_, meta = tracker.build(cfg, clip_order=order)
    assert list(meta.clip_names) == order
    with pytest.raises(SystemExit, match="other clips than expected.*missing \\['nope'\\].*trained on other clips"):
        tracker.build(cfg, clip_order=order[:-1] + ["nope"])


def test_recorded_paths_are_relative_below_the_working_directory(tmp_path, monkeypatch):
    # a run's config names its corpus and generator as paths; below the working directory (the checkout root)
    # they are recorded relative, so a committed learner state continues on another machine, elsewhere absolute
    monkeypatch.chdir(tmp_path)
    (tmp_path / "gen").mkdir()
    a = tracker.parse(["--motions", "data_cache/train.npz", "--generator", "./gen", "--out", "runs/x"])
    assert a.cfg.motions == ("data_cache/train.npz",)
    assert a.cfg.generator.path == "gen"
    outside = tmp_path.parent / "corpus.npz"
    b = tracker.parse(["--motions", "../corpus.npz", "--out", "runs/y"])
    assert b.cfg.motions == (str(outside),)


def test_joint_pos_reward_solver_sampler_and_tilt_flags(tmp_path, monkeypatch):
    # --joint-pos-reward W[,SIGMA] lands in env.reward, --solver I,LS in env.solver, --sampler-difficulty in
    # sampler.difficulty, --tilt-termination and --low-termination in env.termination and --ppo-schedule in
    # ppo, for a new run and for --continue (the learner state depends on none of them; a new difficulty
    # restarts the sampler's statistics), all are refused with --resume, a bad value is one clear error
    monkeypatch.setattr(tracker, "build", _toy_build)
    a = tracker.parse(["--policy", "mlp", "--envs", "16", "--iterations", "1", "--joint-pos-reward", "0.5,0.8",
                       "--out", str(tmp_path / "src")])
    assert (a.cfg.env.reward.joint_pos, a.cfg.env.reward.joint_pos_sigma) == (0.5, 0.8)
    plain = tracker.parse(["--policy", "mlp", "--envs", "16", "--iterations", "1", "--out", str(tmp_path / "p")])
    assert plain.cfg.env.reward.joint_pos == 0.0
    src_ts = tracker.train(plain.cfg, plain.out, quiet=True)
    assert plain.cfg.sampler.difficulty == "score" and int(src_ts.sampler.counts.sum()) > 0
    b = tracker.parse(["--continue", str(plain.out), "--joint-pos-reward", "1", "--solver", "10,20",
                       "--sampler-difficulty", "failure", "--tilt-termination", "gravity_angle,1.0",
                       "--ppo-schedule", "1,2", "--sampler-cap", "20", "--low-termination", "0.65,2",
                       "--iterations", "2", "--out", str(tmp_path / "next")])
    assert (b.cfg.ppo.num_epochs, b.cfg.ppo.num_minibatches) == (1, 2)  # the update's schedule: no shape
    assert (b.cfg.env.termination.tilt_test, b.cfg.env.termination.tilt_angle) == ("gravity_angle", 1.0)
    assert (b.cfg.env.reward.joint_pos, b.cfg.env.reward.joint_pos_sigma) == (1.0, 1.0)
    assert b.cfg.env.solver == (10, 20)  # the training physics' Newton budget: not the learner's shape either
    assert b.cfg.sampler.difficulty == "failure" and b.cfg.sampler.cap == 20.0
    ts = tracker.train(b.cfg, b.out, quiet=True, continue_from=b.continue_from)
    assert int(ts.iteration) == 2
    assert int(ts.sampler.counts.sum()) == 16 * 24  # restarted, then one iteration's env steps as visits
    conf = json.loads((b.out / "config.json").read_text())
    assert conf["env"]["reward"]["joint_pos"] == 1.0 and conf["env"]["solver"] == [10, 20]
    assert conf["sampler"]["difficulty"] == "failure" and conf["sampler"]["cap"] == 20.0
    assert conf["env"]["termination"]["tilt_test"] == "gravity_angle"
    assert (conf["env"]["termination"]["low_ref_z"], conf["env"]["termination"]["low_ref_scale"]) == (0.65, 2.0)
    assert (conf["ppo"]["num_epochs"], conf["ppo"]["num_minibatches"]) == (1, 2)
    # what d measures also changes with the hazard's horizon (a config field, no flag); older runs lack both
    fail25 = dataclasses.replace(b.cfg.sampler, failure_horizon=25.0)
    assert tracker._restart_sampler_if_d_changed(ts, conf["sampler"], b.cfg.sampler) is ts
    again = tracker._restart_sampler_if_d_changed(ts, conf["sampler"], fail25)
    assert int(again.sampler.counts.sum()) == 0 and int(again.sampler.iteration) == int(ts.sampler.iteration)
    assert tracker._restart_sampler_if_d_changed(src_ts, {}, plain.cfg.sampler) is src_ts
    for flag, bad in [("--joint-pos-reward", v) for v in ("x", "1,0", "-1", "1,2,3")] + \
            [("--solver", v) for v in ("10", "10,0", "a,b")] + [("--sampler-difficulty", "fail")] + \
            [("--sampler-cap", v) for v in ("0", "-1", "x")] + \
            [("--tilt-termination", v) for v in ("angle", "gravity_z,1.0", "gravity_angle,x", "gravity_angle,0")] + \
            [("--ppo-schedule", v) for v in ("2", "0,4", "2,x", "2,5")] + \
            [("--low-termination", v) for v in ("0.65", "0.65,0.5", "-1,2", "a,2")]:
        with pytest.raises(SystemExit):
            tracker.parse([flag, bad])
    for flag, val in (("--joint-pos-reward", "1"), ("--solver", "10,20"), ("--sampler-difficulty", "failure"),
                      ("--tilt-termination", "gravity_angle"), ("--ppo-schedule", "2,4"), ("--sampler-cap", "9"),
                      ("--low-termination", "0.65,2")):
        with pytest.raises(SystemExit):
            tracker.parse(["--resume", str(plain.out), flag, val])


def test_progress_line_of_a_long_continued_run_uses_python_integers():
    """A logged row carries the device's int32 'iteration' among its metrics; the step counts of a run past
    2^31 env steps (here 1,808 of 100,000 iterations × 393,216) must not be computed from it (the GPU
    campaign of 2026-12-19 crashed on its first progress line with an int32 overflow)."""
    cfg = dataclasses.replace(tracker.TrackerConfig.preset_config("gpu", "ifsq"), iterations=100_000)
    steps_per_it = cfg.ppo.num_envs * cfg.ppo.rollout_len
    row = {"iteration": np.int32(1808), "steps_per_s": 1.6e5, "episode/score": np.float32(0.45)}
    line = tracker._progress(row, 1808, cfg, 1601, steps_per_it, 30.0)
    assert line.startswith(f"[{207 * steps_per_it}/{(100_000 - 1601) * steps_per_it}]"), line
    assert "score 0.450" in line


def test_continue_grows_the_corpus_with_fresh_sampler_bins(tmp_path, monkeypatch):
    # --grow-corpus: a learner state of one clip (8 bins) continues on a corpus that adds a clip (4 bins, e.g.
    # mirrored): the learner and the old bins' statistics are the saved ones, the new bins start fresh, the
    # update count goes on; the continued run records the grown clip list. Without the flag it is refused.
    import functools

    from heracles_jax import sampler as sampler_lib
    from heracles_jax import tree_file
    from train import ppo

    monkeypatch.setattr(tracker, "build", _toy_build)
    a = tracker.parse(["--policy", "mlp", "--envs", "16", "--iterations", "3", "--out", str(tmp_path / "src")])
    src_ts = tracker.train(a.cfg, a.out, quiet=True)
    saved = jax.device_get(ppo.learner_state(src_ts))
    monkeypatch.setattr(tracker, "build", functools.partial(_toy_build, clips=("toy", "toy_mirror"), bins=(8, 4)))
    argv = ["--continue", str(a.out), "--motions", "grown.npz", "--iterations", "3", "--out", str(tmp_path / "g")]
    with pytest.raises(SystemExit, match="other clips"):
        b = tracker.parse(argv[:-2] + ["--out", str(tmp_path / "refused")])
        tracker.train(b.cfg, b.out, quiet=True, continue_from=b.continue_from)
    with pytest.raises(SystemExit):
        tracker.parse(["--grow-corpus", "--continue", str(a.out)])  # the grown corpus must be named
    b = tracker.parse(argv + ["--grow-corpus"])
    assert b.grow
    ts = tracker.train(b.cfg, b.out, quiet=True, continue_from=b.continue_from, grow=b.grow)  # no new iteration
    s0, s = saved["sampler"], jax.device_get(ts.sampler)
    assert s.difficulty.shape == (12,) and int(s.iteration) == int(s0.iteration) == 3
    np.testing.assert_array_equal(s.difficulty[:8], s0.difficulty)
    np.testing.assert_array_equal(s.counts[:8], s0.counts)
    np.testing.assert_array_equal(s.difficulty[8:], a.cfg.sampler.init_difficulty)
    np.testing.assert_array_equal(s.counts[8:], 0)
    np.testing.assert_array_equal(s.bin_clip, [0] * 8 + [1] * 4)
    for x, y in zip(jax.tree.leaves(saved["actor_params"]), jax.tree.leaves(jax.device_get(ts.actor_params))):
        np.testing.assert_array_equal(x, y)
    b2 = dataclasses.replace(b.cfg, iterations=4)
    ts2 = tracker.train(b2, tmp_path / "g2", quiet=True, continue_from=b.continue_from, grow=True)
    assert int(ts2.iteration) == 4 and float(sampler_lib.probabilities(ts2.sampler, b2.sampler)[8:].sum()) > 0
    assert tree_file.read_manifest(tmp_path / "g2", tracker.LEARNER)["extra"]["clip_names"] == ["toy", "toy_mirror"]
    with pytest.raises(ValueError, match="first 8 bins"):  # the grown corpus must keep the old bins first
        sampler_lib.grow(src_ts.sampler, np.ones(12, np.int32), b2.sampler)
