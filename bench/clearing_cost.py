"""Benchmark: what clearing a human's limbs of its own body costs (issue 24, item 3).

    .venv/bin/python bench/clearing_cost.py [--bundle checkpoints/default] [--repeats 31]

The draw of `count` humans (`service.generate.draw`: shapes, poses, and for humans the clearing)
at batch 1 and 64, with `HumanModel.limb_clearing` off (the baseline: the poses as drawn) and on
(as served), taking turns within each round; one torch thread, as the service runs. Prints the
median wall milliseconds of each and their ratio, and the pose draw alone (`what=pose`, which
is not cleared) for scale.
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
    parser.add_argument("--repeats", type=int, default=31)
    args = parser.parse_args()
    torch.set_num_threads(1)
    humans = HumanModel(load_bundle(args.bundle, "cpu"))
    print(f"median of {args.repeats} draws, seeds varying; wall ms")
    print("| batch | pose draw (not cleared) | human draw, as drawn (baseline) "
          "| human draw, served (cleared) | served / baseline |")
    print("| ---: | ---: | ---: | ---: | ---: |")
    for count in (1, 64):
        times = {"pose": [], False: [], True: []}
        for i in range(args.repeats + 1):
            seed = 100_000 + 1000 * i
            for key in times:
                humans.limb_clearing = key is True
                what = "pose" if key == "pose" else "human"
                elapsed = timed(humans, SampleJob(what=what, count=count, seed=seed))
                if i:  # the first round warms up
                    times[key].append(elapsed)
        pose, off, on = (statistics.median(times[k]) * 1e3 for k in ("pose", False, True))
        print(f"| {count} | {pose:.1f} | {off:.1f} | {on:.1f} | {on / off:.2f}x |")


if __name__ == "__main__":
    main()
