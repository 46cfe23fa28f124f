"""Benchmark: what cures mode dropping in the latent GAN, one change at a time.

    .venv/bin/python bench/latent_gan.py [--bundle checkpoints/default] [--steps 12000]
        [--domain shape|pose]

The bundle's auto-encoder is frozen and encodes the training split; each variant trains a fresh
generator and discriminator on those codes alone (the GAN half of the training cycle, with the
shipped batch size and learning rates), and its samples are compared with the codes of the held-out
test split. Variants add one change at a time, from the paper's networks to the shipped ones.
Baseline in the same run: a full-covariance Gaussian fitted to the training codes, and the
training codes themselves (the real-vs-real ceiling).

Columns: spread (generated over real standard deviation) and shift (mean offset in real standard
deviations) along the training codes' principal directions, worst cases (the ceiling row: the
test codes'); precision, recall, density and coverage (k = 5) against the test codes, in their
whitened space; seconds of training.
"""

import argparse
import time
from dataclasses import replace
from pathlib import Path

import torch
import torch.nn.functional as F

from model import realism
from model.bundle import load_bundle
from model.networks import DSPP
from model.rotations import quat_to_matrix
from model.train import (
    GeneratorAverage,
    TrainConfig,
    TrainingData,
    discriminator_loss,
    learning_rate_factor,
)

# Each row adds its change to the row above: (name, model switches, train settings).
VARIANTS = [
    ("paper: MLPs, constant lr", {"generator_skip": False, "minibatch_std": False},
     {"ema_decay": 0.0, "r1_gamma": 0.0, "lr_final": 1.0}),
    ("+ generator EMA", {"generator_skip": False, "minibatch_std": False},
     {"ema_decay": 0.999, "r1_gamma": 0.0, "lr_final": 1.0}),
    ("+ R1 penalty", {"generator_skip": False, "minibatch_std": False},
     {"ema_decay": 0.999, "r1_gamma": 1.0, "lr_final": 1.0}),
    ("+ minibatch std", {"generator_skip": False, "minibatch_std": True},
     {"ema_decay": 0.999, "r1_gamma": 1.0, "lr_final": 1.0}),
    ("+ generator skip", {"generator_skip": True, "minibatch_std": True},
     {"ema_decay": 0.999, "r1_gamma": 1.0, "lr_final": 1.0}),
    ("+ cosine lr (shipped)", {"generator_skip": True, "minibatch_std": True},
     {"ema_decay": 0.999, "r1_gamma": 1.0, "lr_final": 0.05}),
]


@torch.no_grad()
def codes_of(bundle, data: TrainingData, split: str, domain: str) -> torch.Tensor:
    net = bundle.model
    if domain == "pose":
        quats = torch.from_numpy(data.poses.quats[data.poses.split(split)])
        return net.pose_ae.encode(quat_to_matrix(quats))
    coeffs = data._project(data.shapes.vertices, data.shapes.split(split)) / data.coeff_std
    return net.shape_ae.encoder(coeffs)


def train_gan(codes: torch.Tensor, model_config, config: TrainConfig, domain: str, steps: int):
    """The GAN half of the training cycle on fixed codes; returns the sampling generator."""
    torch.manual_seed(config.seed)
    model = DSPP(model_config)
    gen, disc = (model.shape_gen, model.shape_disc) if domain == "shape" else (
        model.pose_gen, model.pose_disc)
    noise = model_config.shape_noise if domain == "shape" else model_config.pose_noise
    betas = (config.gan_beta1, config.beta2)
    opt_d = torch.optim.Adam(disc.parameters(), lr=config.gan_lr, betas=betas)
    opt_g = torch.optim.Adam(gen.parameters(), lr=config.gan_lr, betas=betas)
    average = GeneratorAverage(model, config.ema_decay) if config.ema_decay > 0 else None
    generator = torch.Generator().manual_seed(config.seed)
    for step in range(steps):
        for optimiser in (opt_d, opt_g):
            for group in optimiser.param_groups:
                group["lr"] = config.gan_lr * learning_rate_factor(step, steps, config.lr_final)
        real = codes[torch.randint(len(codes), (config.batch_size,), generator=generator)]
        z = torch.randn(config.batch_size, noise, generator=generator)
        disc.observe(real)
        with torch.no_grad():
            fake = gen(z)
        loss = discriminator_loss(disc, real, fake, config.r1_gamma)
        opt_d.zero_grad(set_to_none=True)
        loss.backward()
        opt_d.step()
        loss = F.softplus(-disc(gen(z))).mean()
        opt_g.zero_grad(set_to_none=True)
        loss.backward()
        opt_g.step()
        if average is not None:
            average.update(model)
    if average is None:
        return gen
    return average.shape if domain == "shape" else average.pose


def score(fake: torch.Tensor, train: torch.Tensor, real: torch.Tensor, k: int) -> dict:
    """Spread and shift against the training codes (enough of them to fit 32 directions
    without bias), the distribution metrics against the test codes."""
    match = realism.spread_summary(realism.spread_along_directions(train, fake, 32))
    mean, std = real.mean(0), real.std(0)
    metrics = realism.distribution_metrics((real - mean) / std, (fake - mean) / std, k,
                                           realism.median_distance((real - mean) / std))
    return {**match, **{key: metrics[key] for key in ("precision", "recall", "density",
                                                       "coverage")}}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--bundle", type=Path, default=Path("checkpoints/default"))
    parser.add_argument("--shapes", help="shape data set (default: the bundle's)")
    parser.add_argument("--poses", help="pose data set (default: the bundle's)")
    parser.add_argument("--steps", type=int, default=12000)
    parser.add_argument("--samples", type=int, default=2000)
    parser.add_argument("--domain", choices=["shape", "pose"], default="shape")
    parser.add_argument("--k", type=int, default=5)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)

    bundle = load_bundle(args.bundle)
    model_config = bundle.model.config
    config = TrainConfig(**bundle.manifest["training"]["config"]["train"])
    config = replace(config, **{k: v for k, v in (("shapes", args.shapes),
                                                  ("poses", args.poses)) if v})
    data = TrainingData(config, model_config.shape_basis)
    train_codes = codes_of(bundle, data, "train", args.domain)
    test_codes = codes_of(bundle, data, "test", args.domain)
    print(f"{args.domain} codes: {len(train_codes)} training, {len(test_codes)} test; "
          f"{args.steps} steps of batch {config.batch_size}, {args.samples} samples, k = {args.k}")

    rows = {}
    pick = torch.randperm(len(train_codes), generator=torch.Generator().manual_seed(1))
    ceiling = score(train_codes[pick[:args.samples]], train_codes, test_codes, args.k)
    ceiling.update(realism.spread_summary(realism.spread_along_directions(train_codes,
                                                                          test_codes, 32)))
    rows["real: training codes vs test (ceiling)"] = (ceiling, 0.0)
    mean = train_codes.mean(0)
    gaussian = torch.distributions.MultivariateNormal(mean, torch.cov((train_codes - mean).T))
    torch.manual_seed(0)
    rows["Gaussian of the codes"] = (score(gaussian.sample((args.samples,)), train_codes,
                                           test_codes, args.k), 0.0)
    for name, switches, settings in VARIANTS:
        started = time.time()
        variant_model = replace(model_config, **switches)
        gen = train_gan(train_codes, variant_model, replace(config, **settings), args.domain,
                        args.steps)
        noise = variant_model.shape_noise if args.domain == "shape" else variant_model.pose_noise
        with torch.no_grad():
            fake = gen(torch.randn(args.samples, noise,
                                   generator=torch.Generator().manual_seed(2)))
        rows[name] = (score(fake, train_codes, test_codes, args.k), time.time() - started)
        print(f"  {name}: done in {rows[name][1]:.0f} s", flush=True)

    columns = ["spread_min", "spread_max", "shift_max", "precision", "recall", "density",
               "coverage"]
    print("\n| variant | " + " | ".join(columns) + " | s |")
    print("| --- |" + " ---: |" * (len(columns) + 1))
    for name, (values, seconds) in rows.items():
        cells = [f"{values[c]:.3f}" for c in columns]
        print(f"| {name} | " + " | ".join(cells) + f" | {seconds:.0f} |")


if __name__ == "__main__":
    main()
