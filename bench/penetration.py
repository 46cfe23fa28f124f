"""Served humans against anny's own self-intersection detector, by BMI tercile (issue 24).

    .venv/bin/python bench/penetration.py [--bodies 300] [--bundle checkpoints/default]

For the same seeds: the rest bodies (no pose: the floor, measured in the same run), the served
humans (shape and pose of each seed, as /v1/sample draws them), and the same bodies in the poses
of the next seeds' humans (a pose drawn for another body: what the mean-body check leaves to
chance). A body counts when more than 0.5% of its faces cross a face of another bone group
(anny.utils.collision.SelfInterpenetrationModule, the reference measure; about 0.3 s a body on
this machine). It needs the `train` extra (anny).
"""

import argparse

import numpy as np
import torch

from model.bundle import load_bundle
from model.data.shapes import load_anny
from model.humans import HumanModel

THRESHOLD = 0.005


def crossing_share(detector, vertices: torch.Tensor) -> np.ndarray:
    return np.array([float((detector.detect_self_intersections(v.float()) >= 0).float().mean())
                     for v in vertices])


def terciles(bmi: np.ndarray) -> list[np.ndarray]:
    low, high = np.quantile(bmi, [1 / 3, 2 / 3])
    return [bmi < low, (bmi >= low) & (bmi < high), bmi >= high]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bodies", type=int, default=300)
    parser.add_argument("--bundle", default="checkpoints/default")
    parser.add_argument("--seed", type=int, default=5000)
    args = parser.parse_args()
    from anny.utils.collision import SelfInterpenetrationModule

    humans = HumanModel(load_bundle(args.bundle, "cpu"))
    detector = SelfInterpenetrationModule(load_anny())
    seeds = list(range(args.seed, args.seed + args.bodies))
    with torch.no_grad():
        shapes = humans.decode_shapes(humans.shape_codes_from_seeds(seeds))
        poses = humans.sample_poses(seeds)
        others = humans.sample_poses([seed + args.bodies for seed in seeds])
        rows = {"rest bodies (floor)": shapes.rest_vertices,
                "served humans": humans.pose_vertices(shapes, poses),
                "the same bodies, other seeds' poses": humans.pose_vertices(shapes, others)}
    bmi = (shapes.measurements["mass_kg"] / shapes.measurements["height_m"] ** 2).numpy()
    masks = terciles(bmi)
    print(f"{args.bodies} bodies, seeds {seeds[0]}-{seeds[-1]}; BMI terciles "
          f"{np.quantile(bmi, 1 / 3):.1f} / {np.quantile(bmi, 2 / 3):.1f}")
    print(f"| bodies with > {THRESHOLD:.1%} of faces crossing | light | middle | heavy | all |")
    print("| --- | ---: | ---: | ---: | ---: |")
    for name, vertices in rows.items():
        hit = crossing_share(detector, vertices) > THRESHOLD
        cells = [f"{hit[m].mean():.1%}" for m in masks] + [f"{hit.mean():.1%}"]
        print(f"| {name} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
