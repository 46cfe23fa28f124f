"""Evaluate a DSPP bundle against the priors a user would pick instead, on the test split.

    python -m model.evaluate --bundle checkpoints/default --out reports/default \
        [--baselines pca,geometry,vae] [--geometry DIR] [--vae DIR] [--quick]

Baselines not given as a directory are trained first, on the bundle's training split with its latent
sizes and budget (steps, batch size), into --work. Every method is then scored on the test split,
which none of them saw: reconstruction errors, and, from --samples samples per domain, precision /
recall / density / coverage and MMD in a fixed feature space plus plausibility checks (see
model/realism.py). The shape-distribution metrics are means over --draws independent sample sets
(the real row: disjoint sets of training bodies), with their standard deviations: one set's
real-vs-real ceiling moves by several hundredths with the pick. The report directory gets report.md,
metrics.json, contact sheets, histograms and the shape feature space (shape_features.safetensors).
`--pose-categories` scores the poses per category alone; `--build-sheets N` only draws, per pose
category, N served humans on each of light, average and heavy adults.

This module holds the command and the run; the scores are model/scores.py's, the pictures and
tables model/report.py's.
"""

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path

import torch
from safetensors.torch import save_file
from tqdm import tqdm

from model import realism
from model.baselines import (
    CodeGaussianPrior,
    GanPrior,
    PcaPrior,
    Prior,
    VaePrior,
    train_vae,
)
from model.bundle import load_bundle
from model.io import write_json
from model.networks import ModelConfig
from model.plausibility import bundle_check
from model.report import (
    build_contact_sheets,
    category_contact_sheet,
    contact_sheets,
    histograms,
    pose_category_report,
    spread_plot,
    write_report,
)
from model.scores import (
    POSE_SAMPLES,
    Reference,
    Settings,
    TrainingSet,
    average_draws,
    further_draws,
    pose_category_evaluation,
    reconstruction,
    sample,
    score_poses,
    score_shapes,
)
from model.train import TrainConfig, TrainingData, train

BASELINES = ("pca", "geometry", "vae")


def configs_of(bundle) -> tuple[ModelConfig, TrainConfig]:
    config = bundle.manifest["training"]["config"]
    return ModelConfig.from_dict(config["model"]), TrainConfig(**config["train"])


def load_methods(args, bundle, data: TrainingData, model_config: ModelConfig,
                 train_config: TrainConfig) -> list[Prior]:
    methods: list[Prior] = [GanPrior("dspp", bundle.model, bundle_check(bundle)),
                            CodeGaussianPrior(bundle.model, data)]
    wanted = [b for b in args.baselines.split(",") if b]
    unknown = sorted(set(wanted) - set(BASELINES))
    if unknown:
        raise ValueError(f"--baselines: unknown {unknown}; choose from {list(BASELINES)}")
    for name in wanted:
        started = time.time()
        if name == "pca":
            methods.append(PcaPrior.fit(data, model_config))
            continue
        if name == "geometry":
            path = args.geometry or args.work / "geometry"
            if args.geometry is None:
                print(f"training the geometry-space GAN into {path} ...", file=sys.stderr)
                train(replace(model_config, discriminator="geometry"), train_config, path,
                      args.work / "geometry-run")
            methods.append(GanPrior("geometry", load_bundle(path).model))
        elif name == "vae":
            path = args.vae or args.work / "vae"
            if args.vae is None:
                print(f"training the VAE into {path} ...", file=sys.stderr)
                train_vae(model_config, train_config, path, data)
            methods.append(VaePrior.load(path))
        if time.time() - started > 5:
            print(f"{name}: ready after {time.time() - started:.0f} s", file=sys.stderr)
    return methods


def evaluate(args) -> dict:
    started = time.time()
    settings = Settings(samples=args.samples, k=args.k, seed=args.seed, draws=args.draws,
                        sheet_columns=4 if args.quick else 8)
    bundle = load_bundle(args.bundle)
    model_config, train_config = configs_of(bundle)
    train_config = replace(train_config, **{k: v for k, v in (("shapes", args.shapes),
                                                                ("poses", args.poses),
                                                                ("steps", args.steps)) if v})
    torch.set_num_threads(train_config.threads)
    data = TrainingData.of_network(train_config, bundle.model)  # the codes gaussian's codes
    methods = load_methods(args, bundle, data, model_config, train_config)
    ref = Reference(data, settings)
    real = TrainingSet(ref, settings)

    results: dict[str, dict] = {}
    drawn = {"test set": (ref.test_vertices, ref.test_rotations)}
    measures = {"test set": ref.test_measures}
    steps = [(real.name, None), *((m.name, m) for m in methods)]
    for name, prior in tqdm(steps, desc="evaluate", unit="method"):
        if prior is None:
            vertices, rotations, rec = real.vertices, real.rotations, {}
        else:
            vertices, rotations = sample(prior, settings)
            rec = reconstruction(prior, ref)
            drawn[name] = (vertices, rotations)
        body_measures = ref.measure(vertices)
        if prior is not None:
            measures[name] = body_measures
        # The test clips are motions no method saw: methods are compared in-domain too.
        poses, in_domain = score_poses(rotations, ref, settings, against_training=prior is not None)
        results[name] = {"reconstruction": rec, "poses": poses,
                         **score_shapes(vertices, body_measures, ref, settings)}
        average_draws(results[name], further_draws(prior, ref, settings))
        if in_domain is not None:
            results[name]["poses_vs_train"] = in_domain
    args.out.mkdir(parents=True, exist_ok=True)
    contact_sheets(drawn, ref, args.out, settings.sheet_columns)
    histograms(measures, args.out)
    spread_plot(results, args.out)
    save_file({"mean_mm": ref.features.mean, "components": ref.features.components,
               "vertex_index": ref.feature_index}, args.out / "shape_features.safetensors")
    info = {"bundle": str(args.bundle), "bundle_id": bundle.bundle_id,
            "shapes": train_config.shapes, "poses": train_config.poses,
            "test_shapes": len(ref.test_vertices), "test_poses": len(ref.test_rotations),
            "samples": settings.samples, "seed": settings.seed, "k": settings.k,
            "feature_components": len(ref.features.components),
            "whitened_components": len(ref.whitened.components),
            "memory_bodies": 0 if ref.memory_features is None else len(ref.memory_features),
            "real_short_heavy": realism.tail_fractions(ref.test_measures,
                                                       ref.test_measures)["short_heavy"],
            "real_noise_mm": ref.real_noise_mm, "capsules": ref.capsules.names,
            "test_clips": ", ".join(sorted(set(data.poses.clip[data.poses.split("test")]))),
            "train_poses": len(ref.train_pose_features),
            "command": "python -m model.evaluate " + " ".join(args.argv),
            "seconds": time.time() - started}
    write_json(args.out / "metrics.json", {"info": info, "results": results})
    write_report(args.out, results, info)
    return results


def run_pose_categories(args) -> int:
    """--pose-categories: only the per-category pose evaluation, into args.out."""
    result = pose_category_evaluation(args.bundle, Path(args.poses) if args.poses else None,
                                      samples=args.pose_samples, k=args.k, seed=args.seed)
    args.out.mkdir(parents=True, exist_ok=True)
    write_json(args.out / "poses_by_category.json", result)
    if result["conditional"]:
        category_contact_sheet(args.bundle, args.out / "samples_by_category.png")
    report = pose_category_report(result)
    (args.out / "poses_by_category.md").write_text(report)
    print(report)
    return 0


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = argparse.ArgumentParser(prog="python -m model.evaluate", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--bundle", type=Path, default=Path("checkpoints/default"))
    parser.add_argument("--out", type=Path, required=True, help="report directory")
    parser.add_argument("--baselines", default=",".join(BASELINES),
                        help="comma-separated, from: " + ", ".join(BASELINES))
    parser.add_argument("--geometry", type=Path, help="a trained geometry-space GAN bundle")
    parser.add_argument("--vae", type=Path, help="a trained VAE directory")
    parser.add_argument("--work", type=Path, help="where baselines are trained "
                                                  "(default runs/eval-NAME)")
    parser.add_argument("--shapes", help="shape data set (default: the bundle's)")
    parser.add_argument("--poses", help="pose data set (default: the bundle's)")
    parser.add_argument("--samples", type=int, default=2000)
    parser.add_argument("--k", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--draws", type=int, default=Settings.draws,
                        help="independent shape sample sets per method whose metrics are "
                             "averaged (mean ± standard deviation in the report)")
    parser.add_argument("--steps", type=int, help="training steps of the baselines "
                                                  "(default: the bundle's)")
    parser.add_argument("--quick", action="store_true",
                        help="a smoke run: 200 samples, baselines trained for 20 steps")
    parser.add_argument("--pose-categories", action="store_true",
                        help="only the poses per category on held-out clips (reconstruction, "
                             "coverage and recall, plausibility): poses_by_category.md")
    parser.add_argument("--pose-samples", type=int, default=POSE_SAMPLES)
    parser.add_argument("--build-sheets", type=int, metavar="N",
                        help="only the contact sheets of served humans per pose category on "
                             "light, average and heavy adults, N a build: "
                             "samples_<category>_by_build.png")
    args = parser.parse_args(argv)
    args.argv = argv
    if args.build_sheets is not None:
        if args.build_sheets < 1:
            parser.error("--build-sheets must be at least 1")
        try:
            written = build_contact_sheets(args.bundle, args.out, args.build_sheets, args.seed)
        except (ValueError, FileNotFoundError) as error:
            print(f"error: {error}", file=sys.stderr)
            return 2
        print("\n".join(f"wrote {path}" for path in written))
        return 0
    if args.pose_categories:
        try:
            return run_pose_categories(args)
        except (ValueError, FileNotFoundError) as error:
            print(f"error: {error}", file=sys.stderr)
            return 2
    if args.quick:
        args.samples, args.steps = min(args.samples, 200), args.steps or 20
    args.work = args.work or Path("runs") / f"eval-{args.out.name}"
    if args.samples < 2:
        parser.error("--samples must be at least 2")
    if args.draws < 1:
        parser.error("--draws must be at least 1")
    try:
        results = evaluate(args)
    except (ValueError, FileNotFoundError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    for name, r in results.items():
        s, w, p = r["shapes"], r["shapes_whitened16"], r["poses"]
        print(f"{name:>14}: shapes P {s['precision']:.3f} R {s['recall']:.3f} "
              f"D {s['density']:.3f} C {s['coverage']:.3f} | whitened P {w['precision']:.3f} "
              f"R {w['recall']:.3f} D {w['density']:.3f} C {w['coverage']:.3f} | "
              f"poses P {p['precision']:.3f} R {p['recall']:.3f} D {p['density']:.3f} "
              f"C {p['coverage']:.3f}")
    print(f"wrote {args.out / 'report.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
