"""Benchmark: where the pose prior loses held-out coverage (issue 24's coverage target).

    .venv/bin/python bench/pose_coverage.py [--bundle checkpoints/default] [--poses data/poses]
        [--scales 0.85,1,1.2,1.4]

Coverage and recall (k = 5, joint positions on the mean body, as `python -m model.evaluate
--pose-categories` scores them) of 8,000 held-out poses, by 10,000 poses of each row: as many
training poses (the ceiling, measured in the same run), the same training poses through the pose
auto-encoder (what the latent space keeps of them), the generator's first draws at several
noise scales (categories drawn in proportion to the training frames, as the evaluation does),
and the served draws (plausibility-checked, noise scale 1). Needs the pose data set
(`python -m model.data poses`).
"""

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path.cwd()))  # the checkout this is run from, not the installed one

from model.baselines import GanPrior
from model.bundle import load_bundle
from model.data.poses import PoseData
from model.plausibility import bundle_check
from model.rotations import quat_to_matrix
from model.scores import HELD_OUT_CAP, PoseSpace, coverage_recall

SAMPLES = 10_000


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--bundle", type=Path, default=Path("checkpoints/default"))
    parser.add_argument("--poses", type=Path, default=Path("data/poses"))
    parser.add_argument("--scales", default="0.85,1,1.2,1.4",
                        help="noise scales of the generator's first draws")
    args = parser.parse_args()
    bundle, poses = load_bundle(args.bundle), PoseData(args.poses)
    space = PoseSpace(bundle)
    net, names = space.humans.net, space.humans.categories.names
    rng = np.random.default_rng(0)
    train, test = poses.split("train"), poses.split("test")
    rotations = quat_to_matrix(torch.from_numpy(poses.quats))
    # a bundle's categories that the pose set lacks (an older bundle's) are not drawn
    frames = np.array([(poses.category[train] == poses.category_names.index(name)).sum()
                       if name in poses.category_names else 0 for name in names], dtype=float)
    labels = torch.from_numpy(rng.choice(len(names), SAMPLES, p=frames / frames.sum()))
    held = np.sort(rng.choice(test, min(len(test), HELD_OUT_CAP * 4), replace=False))
    held_features = space.features(space.posed_heads(rotations[held]))
    ceiling = rotations[train][rng.choice(len(train), min(len(train), SAMPLES), replace=False)]

    def scored(name: str, drawn: torch.Tensor) -> None:
        coverage, recall = coverage_recall(held_features,
                                           space.features(space.posed_heads(drawn)), 5)
        print(f"| {name} | {coverage:.3f} | {recall:.3f} |", flush=True)

    print(f"bundle {bundle.bundle_id}; {len(held):,} held-out poses of {args.poses}; "
          f"{SAMPLES:,} poses a row")
    print("| poses | coverage | recall |\n| --- | ---: | ---: |")
    with torch.no_grad():
        scored("training poses (ceiling)", ceiling)
        scored("training poses through the auto-encoder", torch.cat(
            [net.pose_ae.decode(net.pose_ae.encode(batch)) for batch in ceiling.split(2048)]))
        check = bundle_check(bundle)
        for scale in [float(value) for value in args.scales.split(",")]:
            net.pose_gen.noise_scale = scale
            codes = GanPrior("dspp", net).pose_codes(SAMPLES, torch.Generator().manual_seed(0),
                                                     labels)
            scored(f"first draws, noise x{scale:g}", net.pose_ae.decode(codes))
        net.pose_gen.noise_scale = 1.0
        codes = GanPrior("dspp", net, check).pose_codes(SAMPLES, torch.Generator().manual_seed(0),
                                                        labels)
        scored("served (checked), noise x1", net.pose_ae.decode(codes))
    return 0


if __name__ == "__main__":
    sys.exit(main())
