"""The deploy file (policy.msgpack) of a tracker run from its portable learner state.

A run returned from a GPU machine may bring only its learner state (`learner.json` + parts, the actor,
normalizer, critic, optimizers and sampler); this writes the actor + normalizer + resolved config that the
evaluators read, on any machine:

    python -m train.export_policy runs/tracker_ft                 # -> runs/tracker_ft/policy.msgpack
    python -m train.export_policy runs/tracker_ft --out ckpt/policy.msgpack

The learner's shapes do not depend on the env count, the physics backend or the generator in the loop, so
the template is built with two envs, impl=jax and no generator; the written config is the run's own.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
from typing import Any

import jax

from envs.generated import GeneratorMixConfig
from heracles_jax import checkpoint, cli, tree_file
from train import tracker


def template_config(cfg: tracker.TrackerConfig, num_envs: int = 2) -> tracker.TrackerConfig:
    """`cfg` reduced to what shapes the learner: `num_envs` envs, impl=jax, no generator in the loop."""
    return dataclasses.replace(cfg, ppo=dataclasses.replace(cfg.ppo, num_envs=num_envs),
                               env=dataclasses.replace(cfg.env, impl="jax"), generator=GeneratorMixConfig())


def load_run_learner(run: pathlib.Path) -> tuple[tracker.TrackerConfig, Any, Any, Any]:
    """(the run's config, env params, train state, library meta) of run/learner.* in a template of
    `template_config` (the corpus in the learner's clip order: params.lib's bins are its sampler's)."""
    run = pathlib.Path(run)
    conf_path = run / "config.json"
    if not conf_path.is_file():
        raise SystemExit(f"{run}: no config.json there (not a tracker run folder)")
    if not (run / f"{tracker.LEARNER}.json").is_file():
        raise SystemExit(f"{run}: no {tracker.LEARNER}.json there (no learner state)")
    cfg = tracker.config_from_dict(json.loads(conf_path.read_text()))
    small = template_config(cfg)
    _, params, init_fn, _, _, meta = tracker.build(small, clip_order=tracker.recorded_clip_order(run))
    ts = tracker.load_learner(run, init_fn(jax.random.PRNGKey(small.seed)), checkpoint.config_to_dict(small))
    return cfg, params, ts, meta


def export_from_learner(run: pathlib.Path, out: pathlib.Path | None = None) -> pathlib.Path:
    """Write run/policy.msgpack (or `out`) from run/learner.*; returns its path."""
    cfg, _, ts, meta = load_run_learner(run)
    return tracker.export(pathlib.Path(run), ts, cfg, meta, out)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run", help="a tracker run folder with config.json and learner.json + parts")
    p.add_argument("--out", default=None, help="the deploy file to write (default RUN/policy.msgpack)")
    a = p.parse_args(argv)
    with cli.bad_input((tree_file.TreeFileError, checkpoint.CheckpointMismatchError)):
        path = export_from_learner(pathlib.Path(a.run), pathlib.Path(a.out) if a.out else None)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
