"""Conditioned shapes against anny's own conditional distribution, bin by bin (issue 25).

    .venv/bin/python bench/conditions.py [--bodies 400] [--bundle checkpoints/default]
        [--picture docs/images/conditions.png]

For each bin (female/male x age 2-12, 13-17, 18-39, 40-64, 65-80; adult height and BMI bands;
the unconditioned adult draw), three sets of `--bodies` bodies: fresh anny bodies of the bin
(the anchor, drawn with anny's calibrated distribution, ages uniform in the bin as in training),
a second fresh set (the real-vs-real ceiling) and the bundle's samples asked for the bin's
conditions. Precision, recall, density and coverage (k = 5) in the anchor's whitened-16 space
(its 16 leading directions over every 4th vertex, scaled to unit variance), and KS of height,
waist and mass, for the samples and the ceiling. Then how often a served body meets its
measured conditions, the cost of conditions at batch 1 and 64 beside the unconditioned draw,
and the time of an impossible request's refusal. It needs the `train` extra (anny).
"""

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from model import realism
from model.baselines import LinearGaussian
from model.bundle import load_bundle
from model.conditions import BodyRequest, measured_bounds, measured_values
from model.data.shapes import ShapeSampler, load_anny
from model.errors import BodyConditionError
from model.humans import HumanModel
from model.measure import measurements

AGE_BANDS = [(2, 12), (13, 17), (18, 39), (40, 64), (65, 80)]
HEIGHT_BANDS = [(1.50, 1.60), (1.60, 1.70), (1.70, 1.80), (1.80, 1.90)]
BMI_BANDS = [(18.5, 25.0), (25.0, 30.0), (30.0, 40.0)]
SEX_BLENDS = {"male": (0.0, 0.5), "female": (0.5, 1.0)}  # anny: 0 male, 1 female
MEASURES = ("height_m", "waist_m", "mass_kg")
STRIDE = 4  # every 4th vertex, as the evaluation's shape spaces


def age_range(band: tuple[int, int]) -> tuple[float, float]:
    """A band of whole years, [12, 13) for "12": ages are continuous."""
    return float(band[0]), float(band[1] + 1) - 1e-3


class RealBodies:
    """Fresh anny bodies of a bin: drawn in batches and kept when they meet the bin."""

    def __init__(self, anny_model, seed: int):
        self.model = anny_model
        self.faces = torch.from_numpy(anny_model.get_triangular_faces().numpy()).long()
        from anny import Anthropometry

        self.waist = torch.tensor(Anthropometry(anny_model).waist_vertex_indices).long()
        torch.manual_seed(seed)

    def draw(self, count: int, body: BodyRequest) -> tuple[torch.Tensor, dict]:
        ages = age_range(body.age) if body.age else (18.0, 80.0)
        sampler = ShapeSampler(self.model, ages=ages)
        kept, kept_measures = [], {k: [] for k in MEASURES}
        total = 0
        while total < count:
            phenotypes, local = sampler.sample_parameters(512)
            vertices, _ = sampler.bodies(phenotypes, local)
            measures = measurements(vertices, self.faces, self.waist)
            ok = torch.ones(len(vertices), dtype=torch.bool)
            if body.sex:
                low, high = SEX_BLENDS[body.sex]
                blend = phenotypes[:, sampler.phenotype_labels.index("gender")]
                ok &= (blend > low) & (blend <= high) if body.sex == "female" else \
                    (blend >= low) & (blend <= high)
            bmi = measures["mass_kg"] / measures["height_m"] ** 2
            for name, values in (("height_m", measures["height_m"]), ("bmi", bmi)):
                bounds = getattr(body, name)
                if bounds:
                    ok &= (values >= bounds[0]) & (values <= bounds[1])
            kept.append(vertices[ok])
            for k in MEASURES:
                kept_measures[k].append(measures[k][ok])
            total += int(ok.sum())
        return (torch.cat(kept)[:count],
                {k: torch.cat(v)[:count] for k, v in kept_measures.items()})


def whitened_space(anchor: torch.Tensor) -> callable:
    def features(vertices):
        return vertices[:, ::STRIDE].flatten(1).double() * 1000.0

    space = LinearGaussian.fit(features(anchor).float(), 16, 0)
    return lambda vertices: space.project(features(vertices).float()) / space.std


def scores(anchor: torch.Tensor, anchor_measures: dict, other: torch.Tensor,
           other_measures: dict) -> dict:
    space = whitened_space(anchor)
    real, fake = space(anchor), space(other)
    precision, recall = realism.precision_recall(real, fake, k=5)
    density, coverage = realism.density_coverage(real, fake, k=5)
    ks = max(realism.ks_statistic(other_measures[k], anchor_measures[k]) for k in MEASURES)
    return {"P": precision, "R": recall, "D": density, "C": coverage, "KS": ks}


def served(humans: HumanModel, body: BodyRequest | None, count: int, seed: int):
    seeds = list(range(seed, seed + count))
    shapes = [humans.sample_shapes(seeds[i:i + 64], bodies=[body] * len(seeds[i:i + 64]))
              for i in range(0, count, 64)]
    vertices = torch.cat([s.rest_vertices for s in shapes])
    measures = {k: torch.cat([s.measurements[k] for s in shapes]) for k in MEASURES}
    return vertices, measures


def met(body: BodyRequest | None, measures: dict) -> float:
    """The share of bodies measuring inside the request's ranges (the service's own test)."""
    values = measured_values(measures["height_m"], measures["mass_kg"], measures["waist_m"])
    low, high = measured_bounds([body or BodyRequest()] * len(values))
    return float(((values >= low) & (values <= high)).all(1).double().mean())


def bins() -> list[tuple[str, BodyRequest | None]]:
    out = [("adults, unconditioned", None)]
    for sex in ("female", "male"):
        for band in AGE_BANDS:
            out.append((f"{sex} {band[0]}-{band[1]}", BodyRequest(sex=sex, age=age_range(band))))
    for band in HEIGHT_BANDS:
        out.append((f"adults height {band[0]:.2f}-{band[1]:.2f} m", BodyRequest(height_m=band)))
    for band in BMI_BANDS:
        out.append((f"adults BMI {band[0]:g}-{band[1]:g}", BodyRequest(bmi=band)))
    return out


def cost(humans: HumanModel, body: BodyRequest | None, batch: int, repeats: int = 5) -> float:
    """Milliseconds a draw of `batch` shapes takes (decoded and measured), best of `repeats`."""
    best = float("inf")
    for r in range(repeats):
        started = time.perf_counter()
        humans.sample_shapes(list(range(r * 100, r * 100 + batch)), bodies=[body] * batch)
        best = min(best, time.perf_counter() - started)
    return best * 1000.0


def picture(humans: HumanModel, out: Path) -> None:
    from model.data.preview import contact_sheet

    bodies, titles = [], []
    for sex in ("female", "male"):
        for band in AGE_BANDS:
            shapes = humans.sample_shapes([7], bodies=[BodyRequest(sex=sex, age=age_range(band))])
            vertices = shapes.rest_vertices[0].cpu().numpy().copy()
            vertices[:, 2] -= vertices[:, 2].min()
            bodies.append(vertices)
            titles.append(f"{sex} {band[0]}-{band[1]}, "
                          f"{float(shapes.measurements['height_m'][0]):.2f} m")
    contact_sheet(np.stack(bodies), humans.faces.cpu().numpy(), titles, out,
                  columns=len(AGE_BANDS), title="body conditions: rows sex, columns age (seed 7)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bodies", type=int, default=400)
    parser.add_argument("--bundle", default="checkpoints/default")
    parser.add_argument("--seed", type=int, default=70_000)
    parser.add_argument("--picture", type=Path)
    args = parser.parse_args()
    humans = HumanModel(load_bundle(args.bundle))
    real = RealBodies(load_anny(), args.seed)
    n = args.bodies
    print(f"{'bin':<30} {'DSPP P':>6} {'R':>5} {'D':>5} {'C':>5} {'KS':>5} | "
          f"{'ceil P':>6} {'R':>5} {'D':>5} {'C':>5} {'KS':>5} | {'met':>5}")
    for name, body in bins():
        request = body or BodyRequest()
        anchor, anchor_measures = real.draw(n, request)
        ceiling_bodies, ceiling_measures = real.draw(n, request)
        fake, fake_measures = served(humans, body, n, args.seed)
        dspp = scores(anchor, anchor_measures, fake, fake_measures)
        ceiling = scores(anchor, anchor_measures, ceiling_bodies, ceiling_measures)
        row = " ".join(f"{dspp[k]:>{6 if k == 'P' else 5}.3f}" for k in dspp)
        row += " | " + " ".join(f"{ceiling[k]:>{6 if k == 'P' else 5}.3f}" for k in ceiling)
        print(f"{name:<30} {row} | {met(body, fake_measures):>5.3f}", flush=True)
    print("\ncost of a draw (decoded, measured), best of 5, milliseconds:")
    for label, body in (("unconditioned (baseline)", None),
                        ("female 65-80", BodyRequest(sex="female", age=(65.0, 80.0))),
                        ("male 2-12", BodyRequest(sex="male", age=(2.0, 12.999))),
                        ("height 1.80-1.90 m", BodyRequest(height_m=(1.8, 1.9))),
                        ("male, height 1.85-1.95, BMI 27-33",
                         BodyRequest(sex="male", height_m=(1.85, 1.95), bmi=(27.0, 33.0)))):
        print(f"  {label:<36} batch 1 {cost(humans, body, 1):7.2f}   "
              f"batch 64 {cost(humans, body, 64):8.2f}")
    for body in (BodyRequest(age=(200.0, 300.0)), BodyRequest(height_m=(2.6, 3.0)),
                 BodyRequest(age=(2.0, 5.0), height_m=(1.8, 2.0))):
        started = time.perf_counter()
        try:
            humans.sample_shapes([0], bodies=[body])
            verdict = "served (!)"
        except BodyConditionError as error:
            verdict = str(error)
        print(f"  refused in {(time.perf_counter() - started) * 1000:.2f} ms: {verdict}")
    if args.picture:
        picture(humans, args.picture)
        print(f"\nwrote {args.picture}")


if __name__ == "__main__":
    main()
