"""Benchmark: what cures mode dropping in the latent GAN, one change at a time.

    .venv/bin/python bench/latent_gan.py [--bundle checkpoints/default] [--steps 12000]
        [--domain shape|pose] [--variants 6,7]

The bundle's auto-encoder is frozen and encodes the training split; each variant trains a fresh
generator and discriminator on those codes alone (the GAN half of the training cycle, with the
shipped batch size and learning rates), and its samples are compared with the codes of the held-out
test split. Variants add one change at a time, from the paper's networks to the shipped ones.
Baseline in the same run: a full-covariance Gaussian fitted to the training codes, and the
training codes themselves (the real-vs-real ceiling).

Columns: spread (generated over real standard deviation) and shift (mean offset in real standard
deviations) along the training codes' principal directions, worst cases (the ceiling row: the
test codes'); for shapes, the decoded bodies in the evaluation's spaces (model/scores.py):
precision, recall, density and coverage (k = 5) against the test bodies in their whitened first
16 principal directions, and the KS statistics of height, waist and mass, each the mean over
three sample sets (the real row: the evaluation's three disjoint sets of training bodies); for
poses, precision to coverage against the test codes in their whitened space; seconds of
training. `--variants 6,7` trains only those rows; `--hidden 512` widens every row's GANs.
The networks are conditioned as the bundle's are (pose categories, body conditions): real codes
come with their own, drawn with training's pose weights, and the samples with those of
training codes drawn at random.
"""

import argparse
import time
from dataclasses import replace
from pathlib import Path

import torch

from model import realism
from model import scores as evaluation
from model.bundle import load_bundle
from model.calibration import calibrate_noise_scale, calibration_noise
from model.train import RealCodes, TrainConfig, TrainingData, domain_codes, fit_prior

# Each row adds its change to the row above: (name, model switches, train settings).
# Rows with `calibrated` sample the row above's generator at the noise scale training
# calibrates on the training codes (model/calibration.py calibrate_noise_scale), without retraining.
OFF = {"generator_skip": False, "minibatch_std": False}
VARIANTS = [
    ("paper: MLPs, constant lr", OFF, {"ema_decay": 0.0, "r1_gamma": 0.0, "lr_final": 1.0}),
    ("+ generator EMA", OFF, {"ema_decay": 0.999, "r1_gamma": 0.0, "lr_final": 1.0}),
    ("+ R1 penalty", OFF, {"ema_decay": 0.999, "r1_gamma": 1.0, "lr_final": 1.0}),
    ("+ minibatch std", {**OFF, "minibatch_std": True},
     {"ema_decay": 0.999, "r1_gamma": 1.0, "lr_final": 1.0}),
    ("+ generator skip", {**OFF, "generator_skip": True, "minibatch_std": True},
     {"ema_decay": 0.999, "r1_gamma": 1.0, "lr_final": 1.0}),
    ("+ cosine lr", {**OFF, "generator_skip": True, "minibatch_std": True},
     {"ema_decay": 0.999, "r1_gamma": 1.0, "lr_final": 0.05}),
    ("+ calibrated noise scale (shipped)", {**OFF, "generator_skip": True, "minibatch_std": True},
     {"ema_decay": 0.999, "r1_gamma": 1.0, "lr_final": 0.05, "calibrated": True}),
]
DRAWS = 3  # sample sets per variant (noise seeds 2, 3, 4), whose metrics are averaged


def sampling_inputs(reals: RealCodes, count: int, seed: int) -> tuple:
    """Categories or conditions for `count` samples, drawn from the training split's (the
    categories in proportion to its poses, not its weights)."""
    pick = torch.randint(len(reals.codes), (count,), generator=torch.Generator().manual_seed(seed))
    return tuple(None if x is None else x[pick] for x in (reals.labels, reals.conditions))


def code_scores(fake: torch.Tensor, train: torch.Tensor, real: torch.Tensor, k: int) -> dict:
    """Spread and shift against the training codes (enough of them to fit 32 directions
    without bias), the distribution metrics against the test codes in their whitened space."""
    match = realism.spread_summary(realism.spread_along_directions(train, fake, 32))
    mean, std = real.mean(0), real.std(0)
    metrics = realism.distribution_metrics((real - mean) / std, (fake - mean) / std, k,
                                           realism.median_distance((real - mean) / std))
    return {**match, **{key: metrics[key] for key in ("precision", "recall", "density",
                                                       "coverage")}}


def body_scores(bodies: list[torch.Tensor], ref: evaluation.Reference,
                settings: evaluation.Settings) -> dict:
    """The evaluation's whitened-16 metrics and measurement KS of decoded bodies, averaged over
    the sets (model.scores.average_draws)."""
    spaces = [evaluation.shape_spaces(v, ref.measure(v), ref, settings) for v in bodies]
    result = spaces[0]
    evaluation.average_draws(result, spaces[1:])
    w, s = result["shapes_whitened16"], result["shapes"]
    return {**{f"{key}16": w[key] for key in ("precision", "recall", "density", "coverage")},
            **{key: s[key] for key in ("ks_height", "ks_waist", "ks_mass")}}


@torch.no_grad()
def decoded(bundle, codes: torch.Tensor) -> torch.Tensor:
    return torch.cat([bundle.model.shape_ae.decode(part) for part in codes.split(500)])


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
    parser.add_argument("--variants", help="comma-separated row numbers (1 = the paper's); "
                                           "default all")
    parser.add_argument("--hidden", type=int, help="the GANs' width (default: the bundle's)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)

    bundle = load_bundle(args.bundle)
    model_config = bundle.model.config
    config = TrainConfig(**bundle.manifest["training"]["config"]["train"])
    config = replace(config, **{k: v for k, v in (("shapes", args.shapes),
                                                  ("poses", args.poses)) if v})
    data = TrainingData.of_network(config, bundle.model)
    train_reals = domain_codes(bundle.model, data, "train", args.domain)
    test_codes = domain_codes(bundle.model, data, "test", args.domain).codes
    train_codes = train_reals.codes
    shapes = args.domain == "shape"
    settings = evaluation.Settings(samples=args.samples, k=args.k, draws=DRAWS)
    ref = evaluation.Reference(data, settings) if shapes else None
    print(f"{args.domain} codes: {len(train_codes)} training, {len(test_codes)} test; "
          f"{args.steps} steps of batch {config.batch_size}, {DRAWS} x {args.samples} samples, "
          f"k = {args.k}", flush=True)

    def scores(sets: list[torch.Tensor], bodies: list[torch.Tensor] | None = None) -> dict:
        values = code_scores(sets[0], train_codes, test_codes, args.k)
        if shapes:
            values.update(body_scores(bodies or [decoded(bundle, c) for c in sets], ref,
                                      settings))
        return values

    rows = {}
    pick = torch.randperm(len(train_codes), generator=torch.Generator().manual_seed(1))
    real_bodies = None
    if shapes:  # the evaluation's real row: its pick of training bodies and disjoint sets
        real_bodies = [ref.train_vertices, *evaluation.training_draws(ref, DRAWS - 1)]
    ceiling = scores([train_codes[pick[:args.samples]]], real_bodies)
    ceiling.update(realism.spread_summary(realism.spread_along_directions(train_codes,
                                                                          test_codes, 32)))
    rows["real: training data vs test (ceiling)"] = (ceiling, 0.0)
    mean = train_codes.mean(0)
    gaussian = torch.distributions.MultivariateNormal(mean, torch.cov((train_codes - mean).T))
    torch.manual_seed(0)
    rows["Gaussian of the codes"] = (scores([gaussian.sample((args.samples,))
                                             for _ in range(DRAWS)]), 0.0)
    shipped = bundle.model.shape_gen if shapes else bundle.model.pose_gen  # its noise scale
    width = model_config.shape_noise if shapes else model_config.pose_noise
    with torch.no_grad():
        own = [shipped(torch.randn(args.samples, width,
                                   generator=torch.Generator().manual_seed(2 + d)),
                       *sampling_inputs(train_reals, args.samples, 2 + d)) for d in range(DRAWS)]
    rows["the bundle's own generator (trained with its auto-encoder)"] = (scores(own), 0.0)
    wanted = range(len(VARIANTS)) if not args.variants else [
        int(i) - 1 for i in args.variants.split(",")]
    trained = {}  # a row's generator, by its switches and settings (calibrated rows reuse it)
    for i in wanted:
        name, switches, settings_ = VARIANTS[i]
        settings_ = dict(settings_)
        calibrated = settings_.pop("calibrated", False)
        started = time.time()
        width = args.hidden or model_config.gan_width(args.domain)
        variant_model = replace(model_config, **switches, **{f"{args.domain}_gan_hidden": width})
        key = repr((switches, settings_))
        if key not in trained:
            trained[key] = fit_prior(train_reals, variant_model, replace(config, **settings_),
                                     args.domain, args.steps, bundle.model, data)[0]
        gen = trained[key]
        noise = variant_model.shape_noise if shapes else variant_model.pose_noise
        scale = 1.0
        if calibrated:  # as training calibrates: each training code's own label or conditions
            scale = calibrate_noise_scale(
                lambda z, gen=gen: gen(z, train_reals.labels, train_reals.conditions),
                train_codes,
                calibration_noise(len(train_codes), noise))
            name = f"{name}, x{scale:.4f}"
        with torch.no_grad():
            fakes = [gen(scale * torch.randn(args.samples, noise,
                                             generator=torch.Generator().manual_seed(2 + d)),
                         *sampling_inputs(train_reals, args.samples, 2 + d))
                     for d in range(DRAWS)]
        seconds = time.time() - started
        rows[name] = (scores(fakes), seconds)
        print(f"  {name}: trained in {seconds:.0f} s", flush=True)

    columns = ["spread_min", "spread_max", "shift_max"] + (
        ["precision16", "recall16", "density16", "coverage16", "ks_height", "ks_waist",
         "ks_mass"] if shapes else ["precision", "recall", "density", "coverage"])
    print("\n| variant | " + " | ".join(columns) + " | s |")
    print("| --- |" + " ---: |" * (len(columns) + 1))
    for name, (values, seconds) in rows.items():
        cells = [f"{values[c]:.3f}" for c in columns]
        print(f"| {name} | " + " | ".join(cells) + f" | {seconds:.0f} |")


if __name__ == "__main__":
    main()
