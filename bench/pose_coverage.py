"""Benchmark: where the pose prior loses held-out coverage (issue 24's coverage target).

    .venv/bin/python bench/pose_coverage.py [--bundle checkpoints/default] [--poses data/poses]
        [--scales 0.85,1,1.2,1.4] [--bandwidths 0.1,0.2,0.3] [--refit 256x64,512x256]
        [--everyday]

Coverage and recall (k = 5, joint positions on the mean body, as `python -m model.evaluate
--pose-categories` scores them) of 8,000 held-out poses, by 10,000 poses of each row: as many
training poses (the ceiling, measured in the same run), the same training poses through the pose
auto-encoder (what the latent space keeps of them), the generator's first draws at several
noise scales (categories drawn in proportion to the training frames, as the evaluation does),
and the served draws (plausibility-checked, noise scale 1). Needs the pose data set
(`python -m model.data poses`). `--everyday`: only the pose set's everyday categories (held-out
poses, training poses and draws), as issue 24's target reads.

Two kinds of rows say what a better prior in the same latent space could reach:
- `--bandwidths`: the training poses' codes, each moved by Gaussian noise of h times the codes'
  spread (per dimension) and decoded: a kernel density estimate, no network, whose coverage
  shows how close to the real codes samples must land (h = 0 is the auto-encoder row).
- `--refit WIDTHxBATCH,...`: a fresh pose GAN of that width trained at that batch size on the
  bundle's frozen codes (`model.train.fit_prior`, training's prior stage; the bundle's settings
  otherwise, `--refit-steps` steps, 16,000 by default: 205 s for 256x64 here, 1,299 s for
  512x256 beside another job), its first draws at noise x1. Needs the bundle's own pose set.
"""

import argparse
import sys
import time
from dataclasses import replace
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
from model.train import TrainConfig, fit_prior, pose_codes

SAMPLES = 10_000


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--bundle", type=Path, default=Path("checkpoints/default"))
    parser.add_argument("--poses", type=Path, default=Path("data/poses"))
    parser.add_argument("--scales", default="0.85,1,1.2,1.4",
                        help="noise scales of the generator's first draws")
    parser.add_argument("--bandwidths", default="0.1,0.2,0.3",
                        help="noise on the training codes, in their spread (empty: no rows)")
    parser.add_argument("--refit", default="", help="pose GANs to train on the frozen codes, "
                                                     "WIDTHxBATCH, comma-separated")
    parser.add_argument("--refit-steps", type=int, default=16_000)
    parser.add_argument("--everyday", action="store_true",
                        help="only the pose set's everyday categories: held out, training "
                             "poses and draws")
    args = parser.parse_args()
    bundle, poses = load_bundle(args.bundle), PoseData(args.poses)
    space = PoseSpace(bundle)
    net, names = space.humans.net, space.humans.categories.names
    rng = np.random.default_rng(0)
    train, test = poses.split("train"), poses.split("test")
    if args.everyday:
        everyday = np.isin(poses.category, [poses.category_names.index(name)
                                            for name in poses.everyday])
        train, test = train[everyday[train]], test[everyday[test]]
    rotations = quat_to_matrix(torch.from_numpy(poses.quats))
    # a bundle's categories that the pose set lacks (an older bundle's) are not drawn, nor, with
    # --everyday, the others
    drawn = [name for name in names if name in poses.category_names
             and (not args.everyday or name in poses.everyday)]
    frames = np.array([(poses.category[train] == poses.category_names.index(name)).sum()
                       if name in drawn else 0 for name in names], dtype=float)
    labels = torch.from_numpy(rng.choice(len(names), SAMPLES, p=frames / frames.sum()))
    held = np.sort(rng.choice(test, min(len(test), HELD_OUT_CAP * 4), replace=False))
    held_features = space.features(space.posed_heads(rotations[held]))
    ceiling = rotations[train][rng.choice(len(train), min(len(train), SAMPLES), replace=False)]

    def scored(name: str, drawn: torch.Tensor) -> None:
        coverage, recall = coverage_recall(held_features,
                                           space.features(space.posed_heads(drawn)), 5)
        print(f"| {name} | {coverage:.3f} | {recall:.3f} |", flush=True)

    print(f"bundle {bundle.bundle_id}; {len(held):,} held-out poses of {args.poses}"
          f"{' (everyday: ' + ', '.join(poses.everyday) + ')' if args.everyday else ''}; "
          f"{SAMPLES:,} poses a row; drawn: {', '.join(drawn)}")
    print("| poses | coverage | recall |\n| --- | ---: | ---: |")
    with torch.no_grad():
        scored("training poses (ceiling)", ceiling)
        ceiling_codes = torch.cat([net.pose_ae.encode(batch) for batch in ceiling.split(2048)])
        scored("training poses through the auto-encoder", net.pose_ae.decode(ceiling_codes))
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
        bandwidths = [float(value) for value in args.bandwidths.split(",") if value]
        refits = [tuple(map(int, spec.split("x"))) for spec in args.refit.split(",") if spec]
        config = TrainConfig(**bundle.manifest["training"]["config"]["train"])
        # every training pose's code, encoded once for both kinds of rows
        reals = pose_codes(net, poses, "train", config.pose_balance) if bandwidths or refits \
            else None
        noise = torch.Generator().manual_seed(1)
        for h in bandwidths:
            spread = reals.codes.std(0)
            moved = ceiling_codes + h * spread * torch.randn(ceiling_codes.shape, generator=noise)
            scored(f"training codes + noise x{h:g} of their spread", net.pose_ae.decode(moved))
    for width, batch in refits:
        if list(poses.category_names) != list(names):
            raise SystemExit("--refit needs the bundle's own pose set: its categories differ")
        scored(f"a pose GAN of width {width} refitted at batch {batch}, noise x1",
               refitted_draws(net, reals, replace(config, batch_size=batch), width,
                              args.refit_steps, labels))
    return 0


def refitted_draws(net, reals, config: TrainConfig, width: int, steps: int,
                   labels: torch.Tensor) -> torch.Tensor:
    """The first draws (noise seed 0, as the rows above) of a pose GAN of `width` trained on
    the bundle's frozen codes `reals` (of its own pose set, whose labels its categories are)."""
    batch = config.batch_size
    torch.set_num_threads(1)  # small MLPs, as training runs them
    started = time.time()
    gen = fit_prior(reals, replace(net.config, pose_gan_hidden=width), config, "pose", steps)[0]
    print(f"  (width {width}, batch {batch}: {steps:,} steps in {time.time() - started:.0f} s)",
          flush=True)
    with torch.no_grad():
        z = torch.randn(len(labels), net.config.pose_noise,
                        generator=torch.Generator().manual_seed(0))
        return net.pose_ae.decode(gen(z, labels))


if __name__ == "__main__":
    sys.exit(main())
