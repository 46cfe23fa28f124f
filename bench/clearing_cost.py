"""Benchmark: what clearing a human's limbs of its own body costs (issue 24, item 3).

    .venv/bin/python bench/clearing_cost.py [--bundle checkpoints/default] [--repeats 31]
        [--baseline OTHER_BUNDLE]

The draw of `count` humans (`service.generate.draw`: shapes, poses, and for humans the clearing)
at batch 1 and 64, with `HumanModel.limb_clearing` off (the baseline: the poses as drawn) and on
(as served), taking turns within each round; one torch thread, as the service runs. Prints the
median wall milliseconds of each and their ratio, and the pose draw alone (`what=pose`, which
is not cleared) for scale. With `--baseline`, that bundle's pose draw and served human draw take
their turns in the same rounds, and the table gains them and the ratios of `--bundle`'s to them
(an earlier bundle: `git archive COMMIT checkpoints/default | tar -x -C /tmp/old`).
"""

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path.cwd()))

from model.bundle import load_bundle
from model.humans import HumanModel
from service.generate import SampleJob, draw


def timed(humans: HumanModel, job: SampleJob) -> float:
    start = time.perf_counter()
    draw(humans, [job])
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bundle", default="checkpoints/default")
    parser.add_argument("--baseline", help="another bundle, timed in the same rounds")
    parser.add_argument("--repeats", type=int, default=31)
    args = parser.parse_args()
    torch.set_num_threads(1)
    models = {"": HumanModel(load_bundle(args.bundle, "cpu"))}
    if args.baseline:
        models["baseline "] = HumanModel(load_bundle(args.baseline, "cpu"))
    print(f"median of {args.repeats} draws, seeds varying; wall ms")
    columns = ["pose draw (not cleared)", "human draw, as drawn (baseline)",
               "human draw, served (cleared)", "served / baseline"]
    if args.baseline:
        columns += ["baseline bundle: pose draw", "served", "pose / baseline bundle's",
                    "served / baseline bundle's"]
    print("| batch | " + " | ".join(columns) + " |")
    print("| ---: |" + " ---: |" * len(columns))
    for count in (1, 64):
        # (bundle, what, clearing) in turns within each round
        turns = [("", "pose", False), ("", "human", False), ("", "human", True)]
        if args.baseline:
            turns += [("baseline ", "pose", False), ("baseline ", "human", True)]
        times = {turn: [] for turn in turns}
        for i in range(args.repeats + 1):
            seed = 100_000 + 1000 * i
            for turn in turns:
                name, what, clearing = turn
                models[name].limb_clearing = clearing
                elapsed = timed(models[name], SampleJob(what=what, count=count, seed=seed))
                if i:  # the first round warms up
                    times[turn].append(elapsed)
        ms = [statistics.median(t) * 1e3 for t in times.values()]
        cells = [f"{ms[0]:.1f}", f"{ms[1]:.1f}", f"{ms[2]:.1f}", f"{ms[2] / ms[1]:.2f}x"]
        if args.baseline:
            cells += [f"{ms[3]:.1f}", f"{ms[4]:.1f}", f"{ms[0] / ms[3]:.2f}x",
                      f"{ms[2] / ms[4]:.2f}x"]
        print(f"| {count} | " + " | ".join(cells) + " |")

if __name__ == "__main__":
    main()
