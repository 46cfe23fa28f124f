"""Served humans against anny's own self-intersection detector, by BMI tercile (issue 24).

    .venv/bin/python bench/penetration.py [--bodies 300] [--bundle checkpoints/default]

For the same seeds: the rest bodies (no pose: the floor, measured in the same run), each seed's
pose as the prior draws it (the baseline) and as served, cleared of its body
(`HumanModel.clear_of_bodies`), and the same bodies in the poses of the next seeds' humans, as
drawn and cleared (a pose drawn for another body). A body counts when more than 0.5% of its
faces cross a face of another bone group (anny.utils.collision.SelfInterpenetrationModule, the
reference measure; about 0.3 s a body on this machine). It needs the `train` extra (anny).
"""

import argparse
from pathlib import Path

import numpy as np
import torch

from model.bundle import load_bundle
from model.data.preview import contact_sheet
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
    parser.add_argument("--per-category", type=int, default=0, metavar="N",
                        help="then N bodies of the same seeds per pose category of the bundle: "
                             "as drawn and cleared")
    parser.add_argument("--picture", type=Path, help="a PNG: the heaviest bodies whose poses "
                        "were turned, as drawn and cleared")
    args = parser.parse_args()
    from anny.utils.collision import SelfInterpenetrationModule

    humans = HumanModel(load_bundle(args.bundle, "cpu"))
    detector = SelfInterpenetrationModule(load_anny())
    seeds = list(range(args.seed, args.seed + args.bodies))
    with torch.no_grad():
        shapes = humans.decode_shapes(humans.shape_codes_from_seeds(seeds))
        drawn = humans.sample_poses(seeds)
        others = humans.sample_poses([seed + args.bodies for seed in seeds])
        served, turns = humans.clear_of_bodies(shapes, drawn)
        rows = {"rest bodies (floor)": shapes.rest_vertices,
                "the poses as drawn (before clearing)": humans.pose_vertices(shapes, drawn),
                "served humans (cleared of their bodies)": humans.pose_vertices(shapes, served),
                "the same bodies, other seeds' poses as drawn": humans.pose_vertices(shapes,
                                                                                     others),
                "the same bodies, other seeds' poses cleared": humans.pose_vertices(
                    shapes, humans.clear_of_bodies(shapes, others)[0])}
    bmi = (shapes.measurements["mass_kg"] / shapes.measurements["height_m"] ** 2).numpy()
    masks = terciles(bmi)
    moved = turns.abs().sum(1) > 0
    print(f"{args.bodies} bodies, seeds {seeds[0]}-{seeds[-1]}; BMI terciles "
          f"{np.quantile(bmi, 1 / 3):.1f} / {np.quantile(bmi, 2 / 3):.1f}; clearing turned "
          f"{moved.float().mean():.0%} of the poses (median turn of a turned limb "
          f"{turns[turns > 0].median():.0f} degrees, largest {turns.max():.0f}; its cost: "
          "bench/clearing_cost.py)")
    print(f"| bodies with > {THRESHOLD:.1%} of faces crossing | light | middle | heavy | all |")
    print("| --- | ---: | ---: | ---: | ---: |")
    for name, vertices in rows.items():
        hit = crossing_share(detector, vertices) > THRESHOLD
        cells = [f"{hit[m].mean():.1%}" for m in masks] + [f"{hit.mean():.1%}"]
        print(f"| {name} | " + " | ".join(cells) + " |")
    if args.picture:
        picture(humans, shapes, rows, turns, bmi, args.picture)
    if args.per_category:
        category_rows(humans, detector, seeds[:args.per_category])


def picture(humans: HumanModel, shapes, rows: dict, turns: torch.Tensor, bmi: np.ndarray,
            out: Path) -> None:
    """The 8 heaviest bodies with a turned limb, front view: as drawn above, cleared below."""
    turned = np.flatnonzero(turns.abs().sum(1).numpy() > 0)
    picked = turned[np.argsort(-bmi[turned])[:8]]
    drawn = rows["the poses as drawn (before clearing)"][picked]
    served = rows["served humans (cleared of their bodies)"][picked]
    bodies = torch.cat([drawn, served]).numpy()
    bodies[..., 0] -= bodies[..., 0].mean(1, keepdims=True)
    titles = [f"BMI {bmi[i]:.0f}, as drawn" for i in picked] + [
        "cleared: " + ", ".join(f"{t:.0f}" for t in turns[i].tolist()) for i in picked]
    contact_sheet(bodies, humans.faces.numpy(), titles, out,
                  title="Heavy bodies: the poses as drawn (top) and cleared of their bodies "
                        "(bottom; turns in degrees: left arm, left leg, right arm, right leg)")


def category_rows(humans: HumanModel, detector, seeds: list[int]) -> None:
    """Per pose category: the share of bodies crossing, the category's poses as drawn and as
    served (cleared of their bodies), on the same bodies."""
    print(f"\n{len(seeds)} bodies per category, seeds {seeds[0]}-{seeds[-1]}")
    print(f"| category | > {THRESHOLD:.1%} of faces crossing, as drawn | served (cleared) |")
    print("| --- | ---: | ---: |")
    with torch.no_grad():
        shapes = humans.decode_shapes(humans.shape_codes_from_seeds(seeds))
    for name in humans.categories.names:
        with torch.no_grad():
            drawn = humans.sample_poses(seeds, categories=[name])
            served, _ = humans.clear_of_bodies(shapes, drawn)
            shares = [(crossing_share(detector, humans.pose_vertices(shapes, poses))
                       > THRESHOLD).mean() for poses in (drawn, served)]
        print(f"| {name} | {shares[0]:.1%} | {shares[1]:.1%} |", flush=True)


if __name__ == "__main__":
    main()
