"""Make a run folder's curves agree with its portable learner state.

A GPU call cut off while the run writes its final state returns the previous learner state beside metrics
rows logged after it (2026-12-22: rows to iteration 643, learner state at 625). This drops the rows past the
learner state's iteration (as `train.tracker --continue` does when it starts from it), draws curves.png again
from the rows kept, and prints that iteration, so `scripts/take_baselines.sh` exports a deploy file only for a
run whose learner state, not only its log, reached the target:

    python -m train.learner_sync checkpoints/tracker_transformer     # prints e.g. 625
"""

from __future__ import annotations

import argparse
import pathlib
import sys

from heracles_jax import cli, runlog
from train.tracker import CURVES, learner_iteration


def sync(folder: str | pathlib.Path, curves: tuple[str, ...] = (), title: str = "") -> tuple[int, int]:
    """Drop metrics.csv's rows past the learner state's iteration; returns (iteration, rows dropped).
    curves.png is drawn again (panels `curves`) only when rows went."""
    folder = pathlib.Path(folder)
    it = learner_iteration(folder)
    csv_path = folder / "metrics.csv"
    if not csv_path.is_file():
        raise FileNotFoundError(f"{csv_path} does not exist (a learner state without its curves)")
    log = runlog.CsvLog(csv_path, resume=True, tensorboard=False)
    dropped = int((log.read()["iteration"] > it).sum())
    if dropped:  # rewritten only when rows go
        log.truncate("iteration", it)
        if curves:
            runlog.plot_curves(csv_path, folder / "curves.png", "env_steps", curves, title)
    return it, dropped


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("folder", type=pathlib.Path, help="a run folder with learner.json and metrics.csv")
    args = p.parse_args(argv)
    it, dropped = sync(args.folder, CURVES, f"tracker {args.folder.name} (to its learner state)")
    if dropped:
        print(f"{args.folder}: dropped {dropped} metrics rows logged after the learner state's iteration {it} "
              "(the call ended before that state was written)", file=sys.stderr)
    print(it)
    return 0


if __name__ == "__main__":
    sys.exit(cli.run(main))
