"""Evaluate a DSPP bundle against the priors a user would pick instead, on the test split.

    python -m model.evaluate --bundle checkpoints/default --out reports/default \
        [--baselines pca,geometry,vae] [--geometry DIR] [--vae DIR] [--quick]

Baselines not given as a directory are trained first, on the bundle's training split with its
latent sizes and budget (steps, batch size), into --work. Every method is then scored on the
test split, which none of them saw: reconstruction errors, and, from --samples samples per
domain, precision / recall / density / coverage and MMD in a fixed feature space plus
plausibility checks (see model/realism.py). The shape-distribution metrics are means over
--draws independent sample sets (the real row: disjoint sets of training bodies), with their
standard deviations: one set's real-vs-real ceiling moves by several hundredths with the pick. The report directory gets report.md, metrics.json,
contact sheets, histograms and the shape feature space (shape_features.safetensors).
"""

import argparse
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import save_file
from tqdm import tqdm

from model import plausibility, realism
from model.baselines import (
    CodeGaussianPrior,
    GanPrior,
    LinearGaussian,
    PcaPrior,
    Prior,
    VaePrior,
    train_vae,
)
from model.bundle import load_bundle
from model.io import write_json
from model.measure import BodyMeasure
from model.networks import ModelConfig
from model.plausibility import bundle_check
from model.rig import CANONICAL_JOINTS, Rig, place_on_ground
from model.rotations import geodesic_deg, matrix_to_quat, quat_to_axis_angle, quat_to_matrix
from model.train import TrainConfig, TrainingData, train

BASELINES = ("pca", "geometry", "vae")
FEATURE_COMPONENTS = 64  # shape features: PCA coordinates in mm
FEATURE_VERTEX_STRIDE = 4  # ... over every 4th vertex, which keeps the stored basis small
WHITENED_COMPONENTS = 16  # the second shape space: the test bodies' leading directions, whitened
SPREAD_DIRECTIONS = 32  # the test bodies' principal directions along which spreads are compared
MEASURES = ("height_m", "waist_m", "mass_kg")
TRAIN_POSE_FEATURES = 5000  # training poses the samples are also compared with (in-domain)
POSE_FEATURE_BONES = [*CANONICAL_JOINTS, "finger3-1.L", "finger3-1.R", "toe3-1.L", "toe3-1.R"]
LIMIT_MARGIN_RAD = plausibility.LIMIT_MARGIN_RAD
RANGE_QUANTILES = (0.01, 0.99)


@dataclass
class Settings:
    samples: int = 2000
    k: int = 5
    seed: int = 0
    sheet_columns: int = 8
    # Independent sets of `samples` shapes per method (the real row: disjoint training bodies)
    # over which the shape-distribution metrics are averaged: one set of 2,000 left the real
    # ceiling's whitened-16 recall anywhere in 0.863-0.906 with the training bodies picked.
    draws: int = 3


# --- the test set and the fixed feature spaces -----------------------------------------------

class Reference:
    """Real data and everything the metrics compare against: test shapes and poses, the shape
    feature PCA, the mean skeleton, rotation limits, measurement ranges, capsules."""

    def __init__(self, data: TrainingData, settings: Settings):
        shapes, poses = data.shapes, data.poses
        self.faces = torch.from_numpy(shapes.template["faces"]).long()
        self.waist_loop = torch.from_numpy(shapes.template["waist_loop"]).long()
        self.bone_names = [str(n) for n in shapes.template["bone_names"]]
        self.rig = Rig.from_assets(shapes.template, self.bone_names)
        train_index = shapes.split("train")
        self.test_vertices = torch.from_numpy(np.array(shapes.vertices[shapes.split("test")]))
        self.test_rotations = quat_to_matrix(torch.from_numpy(poses.quats[poses.split("test")]))
        self.train_rotations = data.pose_rotations

        rng = np.random.default_rng(settings.seed)
        pick = np.sort(rng.choice(train_index, min(settings.samples, len(train_index)),
                                  replace=False))
        self.train_vertices = torch.from_numpy(np.array(shapes.vertices[pick]))
        self.feature_index = torch.arange(0, data.mean.numel() // 3, FEATURE_VERTEX_STRIDE)
        self.features = LinearGaussian.fit(self._feature_input(self.train_vertices),
                                           min(FEATURE_COMPONENTS, len(pick) - 1), settings.seed)

        self.mean_vertices = data.mean.unflatten(0, (-1, 3))
        self.mean_heads = torch.from_numpy(shapes.bone_heads[train_index].mean(0))
        self.feature_bones = torch.tensor([self.bone_names.index(b) for b in POSE_FEATURE_BONES])
        self.limits = realism.rotation_limits(self.rotvecs(self.train_rotations), LIMIT_MARGIN_RAD)
        self.capsules = realism.build_capsules(self.bone_names, self.mean_heads, self.mean_vertices)
        self.laplacian = realism.umbrella_operator(self.faces, len(self.mean_vertices))
        self.mirror = torch.from_numpy(realism.mirror_index(shapes.template["template_vertices"]))
        self.measure = BodyMeasure(self.faces, self.waist_loop)
        self.test_measures = self.measure(self.test_vertices)
        self.ranges = {name: tuple(torch.quantile(v, torch.tensor(RANGE_QUANTILES)).tolist())
                       for name, v in self.test_measures.items()}
        self.real_noise_mm = self.noise(self.test_vertices).mean().item()
        self.test_shape_features = self.shape_features(self.test_vertices)
        # PCA-64 in mm is dominated by one direction (92% of its variance), where a dropped
        # mode can hide: the second space scales the test bodies' 16 leading directions to
        # unit variance, the third z-scores the measurements.
        test_input = self._feature_input(self.test_vertices)
        self.whitened = LinearGaussian.fit(test_input, min(WHITENED_COMPONENTS,
                                                           len(test_input) - 1), settings.seed)
        self.test_whitened = self.whitened_features(self.test_vertices)
        self.measure_mean = {k: v.mean() for k, v in self.test_measures.items()}
        self.measure_std = {k: v.std() for k, v in self.test_measures.items()}
        self.test_measure_features = self.measure_features(self.test_measures)
        self.spread_input = test_input
        # Memorisation: distances to training bodies outside `pick`, as many as test bodies.
        rest = np.setdiff1d(train_index, pick)
        memory = rest[:len(self.test_vertices)]
        self.memory_features = self.shape_features(torch.from_numpy(
            np.array(shapes.vertices[np.sort(memory)]))) if len(memory) else None
        # Further real draws for the ceiling row: disjoint from the pick and the memory bodies.
        spare = rng.permutation(rest[len(memory):])
        self.spare_draws = [np.sort(spare[i:i + len(pick)])
                            for i in range(0, len(spare) - len(pick) + 1, len(pick))]
        self.shape_vertices = shapes.vertices
        self.test_pose_features = self.pose_features(self.posed_heads(self.test_rotations))
        # At most TRAIN_POSE_FEATURES of them: the k-NN radii of all 29k training poses took a
        # (29k, 29k) distance matrix and 22 GB, and the machine killed the evaluation.
        some = torch.randperm(len(self.train_rotations), generator=torch.Generator()
                              .manual_seed(settings.seed))[:TRAIN_POSE_FEATURES]
        self.train_pose_features = self.pose_features(self.posed_heads(
            self.train_rotations[some.sort().values]))

    def _feature_input(self, vertices: torch.Tensor) -> torch.Tensor:
        return vertices[:, self.feature_index].flatten(1) * 1000.0  # mm

    def shape_features(self, vertices: torch.Tensor) -> torch.Tensor:
        return self.features.project(self._feature_input(vertices))

    def whitened_features(self, vertices: torch.Tensor) -> torch.Tensor:
        return self.whitened.project(self._feature_input(vertices)) / self.whitened.std

    def measure_features(self, measures: dict[str, torch.Tensor]) -> torch.Tensor:
        return torch.stack([(measures[k] - self.measure_mean[k]) / self.measure_std[k]
                            for k in MEASURES], 1)

    def spread(self, vertices: torch.Tensor) -> torch.Tensor:
        """(SPREAD_DIRECTIONS,) the bodies' spread over the test bodies' along the latter's
        principal directions."""
        return realism.spread_along_directions(self.spread_input, self._feature_input(vertices),
                                               SPREAD_DIRECTIONS)["spread"]

    def noise(self, vertices: torch.Tensor) -> torch.Tensor:
        """(B,) mean surface noise per body, in mm, in chunks to bound memory."""
        return torch.cat([realism.surface_noise_mm(chunk, self.faces, self.laplacian).mean(1)
                          for chunk in vertices.split(250)])

    @staticmethod
    def rotvecs(rotations: torch.Tensor) -> torch.Tensor:
        return quat_to_axis_angle(matrix_to_quat(rotations))

    def posed_heads(self, rotations: torch.Tensor) -> torch.Tensor:
        """(B, J, 3) bone heads of the mean skeleton in the given (B, C, 3, 3) poses."""
        quats = matrix_to_quat(rotations)
        heads = self.mean_heads.expand(len(quats), -1, -1)
        return self.rig.posed_heads(heads, quats)

    def pose_features(self, heads: torch.Tensor) -> torch.Tensor:
        """(B, K * 3) positions (m) of the canonical joints, hands and toes, root at the origin,
        from the (B, J, 3) heads of a posed skeleton."""
        return (heads[:, self.feature_bones] - heads[:, :1]).flatten(1)

    def posed_mean_bodies(self, rotations: torch.Tensor) -> torch.Tensor:
        n = len(rotations)
        return self.rig.skin(self.mean_vertices.expand(n, -1, -1),
                             self.mean_heads.expand(n, -1, -1), matrix_to_quat(rotations))


# --- scoring one method ----------------------------------------------------------------------

def reconstruction(prior: Prior, ref: Reference) -> dict[str, float]:
    errors = torch.cat([(prior.reconstruct_shapes(chunk) - chunk).norm(dim=-1).flatten() * 1000.0
                        for chunk in ref.test_vertices.split(250)])
    sample = errors[torch.randperm(len(errors), generator=torch.Generator().manual_seed(0))
                    [:1_000_000]]
    degrees = geodesic_deg(prior.reconstruct_poses(ref.test_rotations), ref.test_rotations)
    return {"shape_mean_mm": errors.mean().item(), "shape_p95_mm": sample.quantile(0.95).item(),
            "pose_mean_deg": degrees.mean().item()}


def score_shapes(vertices: torch.Tensor, measures: dict[str, torch.Tensor], ref: Reference,
                 settings: Settings) -> dict[str, dict]:
    """Distribution metrics in the three shape spaces, and the statistics of the measurements:
    KS against the test bodies, tail fractions, memorisation, plausibility."""
    features = ref.shape_features(vertices)
    spaces = shape_spaces(vertices, measures, ref, settings, features)
    result = spaces["shapes"]
    result.update(realism.tail_fractions(measures, ref.test_measures))
    if ref.memory_features is not None:
        # Median distance to the nearest training body over that to the nearest test body:
        # near 1 when samples are no closer to what was trained on than to fresh bodies.
        result["memorisation"] = (realism.nearest_distances(features, ref.memory_features)
                                  .median() / realism.nearest_distances(
                                      features, ref.test_shape_features).median()).item()
    result.update(
        noise_ratio=ref.noise(vertices).mean().item() / ref.real_noise_mm,
        asymmetry_mm=realism.asymmetry_mm(vertices, ref.mirror).mean().item(),
        in_range=realism.inside_ranges(measures, ref.ranges).double().mean().item(),
        height_mean_m=measures["height_m"].mean().item(),
        height_std_m=measures["height_m"].std().item(),
        mass_mean_kg=measures["mass_kg"].mean().item(),
        mass_std_kg=measures["mass_kg"].std().item(),
        waist_mean_m=measures["waist_m"].mean().item())
    return {**spaces, "shapes": result,
            "shape_spread": [round(x, 4) for x in ref.spread(vertices).tolist()]}


def shape_spaces(vertices: torch.Tensor, measures: dict[str, torch.Tensor], ref: Reference,
                 settings: Settings, features: torch.Tensor | None = None) -> dict[str, dict]:
    """The distribution metrics in the three shape spaces, and KS of the measurements (with
    the PCA-64 space's): everything `average_draws` averages over independent draws.
    `features`: the bodies' `ref.shape_features`, when the caller has them already."""
    features = ref.shape_features(vertices) if features is None else features
    shapes = distribution(features, ref.test_shape_features, settings)
    shapes.update({f"ks_{k.split('_')[0]}": realism.ks_statistic(measures[k],
                                                                  ref.test_measures[k])
                   for k in MEASURES})
    return {"shapes": shapes,
            "shapes_whitened16": distribution(ref.whitened_features(vertices), ref.test_whitened,
                                              settings),
            "shapes_measures": distribution(ref.measure_features(measures),
                                            ref.test_measure_features, settings)}


def average_draws(result: dict, draws: list[dict[str, dict]]) -> None:
    """Replace `result`'s shape-space metrics (its first draw) by their means over it and the
    further `draws` (`shape_spaces` of each), with the standard deviation as `KEY_sd`."""
    if not draws:
        return
    for space, first in draws[0].items():
        for key in first:
            values = torch.tensor([result[space][key]] + [d[space][key] for d in draws],
                                  dtype=torch.float64)
            result[space][key] = values.mean().item()
            result[space][f"{key}_sd"] = values.std().item()
        result[space]["draws"] = 1 + len(draws)


def score_poses(rotations: torch.Tensor, ref: Reference, settings: Settings,
                against_training: bool) -> tuple[dict[str, float], dict[str, float] | None]:
    """Metrics against the test poses with the plausibility checks, and, when asked for, the
    distribution metrics against the training poses."""
    heads = ref.posed_heads(rotations)
    fake = ref.pose_features(heads)
    result = distribution(fake, ref.test_pose_features, settings)
    result.update(
        apd_mm=realism.average_pairwise_distance(fake.unflatten(1, (-1, 3))) * 1000.0,
        beyond_limits=realism.beyond_limits(ref.rotvecs(rotations), *ref.limits)
        .double().mean().item(),
        penetration=ref.capsules.penetrating(heads).double().mean().item())
    in_domain = distribution(fake, ref.train_pose_features, settings) if against_training else None
    return result, in_domain


def distribution(fake: torch.Tensor, real: torch.Tensor, settings: Settings) -> dict:
    """Precision, recall, density, coverage and MMD of fake against real features; k shrinks
    for sets too small for it (the tiny test data)."""
    k = min(settings.k, len(real) - 1, len(fake) - 1)
    return realism.distribution_metrics(real, fake, k, realism.median_distance(real))


def sample(prior: Prior, settings: Settings) -> tuple[torch.Tensor, torch.Tensor]:
    generator = torch.Generator().manual_seed(settings.seed)
    shapes = sample_shapes(prior, settings.samples, generator)
    return shapes, prior.sample_poses(settings.samples, generator)


def sample_shapes(prior: Prior, count: int, generator: torch.Generator) -> torch.Tensor:
    return torch.cat([prior.sample_shapes(min(500, count - i), generator)
                      for i in range(0, count, 500)])


def training_draws(ref: Reference, count: int) -> list[torch.Tensor]:
    """Up to `count` sets of training bodies beside the evaluation's pick, disjoint from it,
    from each other and from the memorisation bodies: the real row's further draws."""
    return [torch.from_numpy(np.array(ref.shape_vertices[index]))
            for index in ref.spare_draws[:count]]


def further_draws(prior: Prior | None, ref: Reference, settings: Settings) -> list[dict]:
    """`shape_spaces` of `settings.draws - 1` more sets: samples from seeds after the
    evaluation's, or, for the real row (`prior` None), disjoint sets of training bodies."""
    if prior is None:
        sets = training_draws(ref, settings.draws - 1)
    else:
        sets = (sample_shapes(prior, settings.samples,
                              torch.Generator().manual_seed(settings.seed + 1000 * i))
                for i in range(1, settings.draws))
    return [shape_spaces(vertices, ref.measure(vertices), ref, settings) for vertices in sets]


class TrainingSet:
    """The real training data posing as a method: the ceiling any prior can reach."""

    name = "training data"

    def __init__(self, ref: Reference, settings: Settings):
        self.vertices = ref.train_vertices
        index = torch.randperm(len(ref.train_rotations),
                               generator=torch.Generator().manual_seed(settings.seed))
        self.rotations = ref.train_rotations[index[:settings.samples]]


# --- baselines -------------------------------------------------------------------------------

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


# --- pictures --------------------------------------------------------------------------------

def contact_sheets(rows: dict[str, tuple[torch.Tensor, torch.Tensor]], ref: Reference,
                   out: Path, columns: int) -> list[Path]:
    """Random samples of every method side by side, a row each, as in the paper's figures 7
    and 8: rest shapes, and the mean body in sampled poses."""
    from model.data.preview import contact_sheet

    faces = ref.faces.numpy()
    shapes, poses, titles = [], [], []
    for name, (vertices, rotations) in rows.items():
        generator = torch.Generator().manual_seed(0)  # the test set is ordered by clip
        vertices = vertices[torch.randperm(len(vertices), generator=generator)[:columns]]
        rotations = rotations[torch.randperm(len(rotations), generator=generator)[:columns]]
        shapes.append(place_on_ground(vertices))
        poses.append(ref.posed_mean_bodies(rotations))
        heights = ref.measure(vertices)["height_m"].tolist()
        titles += [f"{name}: {h:.2f} m" if i == 0 else f"{h:.2f} m" for i, h in enumerate(heights)]
    contact_sheet(torch.cat(shapes).numpy(), faces, titles, out / "samples_shapes.png",
                  columns=columns, title="Random shapes, a row per method (first row: test set)")
    pose_titles = [f"{name}" if i == 0 else "" for name in rows for i in range(columns)]
    contact_sheet(torch.cat(poses).numpy(), faces, pose_titles, out / "samples_poses.png",
                  columns=columns, title="Random poses on the mean body, a row per method "
                                         "(first row: test set)")
    return [out / "samples_shapes.png", out / "samples_poses.png"]


def histograms(measures: dict[str, dict[str, torch.Tensor]], out: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8))
    for ax, (key, label) in zip(axes, (("height_m", "height (m)"), ("mass_kg", "mass (kg)")),
                                strict=True):
        real = measures["test set"][key].numpy()
        bins = np.linspace(np.quantile(real, 0.001) * 0.85, np.quantile(real, 0.999) * 1.15, 40)
        ax.hist(real, bins=bins, density=True, color="0.8", label="test set")
        for name, values in measures.items():
            if name != "test set":
                ax.hist(values[key].clamp(bins[0], bins[-1]).numpy(), bins=bins, density=True,
                        histtype="step", linewidth=1.4, label=name)
        ax.set(xlabel=label, ylabel="density")
    axes[0].legend(fontsize=8)
    fig.suptitle("Height and mass: real test bodies against generated samples")
    fig.tight_layout()
    path = out / "histograms.png"
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


# --- the report ------------------------------------------------------------------------------

SHAPE_COLUMNS = [("shape_mean_mm", "rec. mean (mm)", 2), ("shape_p95_mm", "rec. p95 (mm)", 2),
                 ("precision", "precision", 3), ("recall", "recall", 3),
                 ("density", "density", 3), ("coverage", "coverage", 3), ("mmd", "MMD²", 4),
                 ("noise_ratio", "noise / real", 3), ("asymmetry_mm", "asym. (mm)", 2),
                 ("in_range", "in range", 3)]
SPACE_COLUMNS = [("precision", "precision", 3), ("recall", "recall", 3), ("density", "density", 3),
                 ("coverage", "coverage", 3), ("mmd", "MMD²", 4)]
MEASURE_COLUMNS = [("height_mean_m", "height (m)", 3), ("waist_mean_m", "waist (m)", 3),
                   ("mass_mean_kg", "mass (kg)", 1), ("ks_height", "KS height", 3),
                   ("ks_waist", "KS waist", 3), ("ks_mass", "KS mass", 3),
                   ("bmi_above_p95", "BMI > p95", 3), ("bmi_below_p5", "BMI < p5", 3),
                   ("short_heavy", "short & heavy", 3), ("memorisation", "memorisation", 2)]
POSE_COLUMNS = [("pose_mean_deg", "rec. (deg)", 2), ("precision", "precision", 3),
                ("recall", "recall", 3), ("density", "density", 3), ("coverage", "coverage", 3),
                ("mmd", "MMD²", 4), ("apd_mm", "APD (mm)", 1),
                ("beyond_limits", "beyond limits", 3), ("penetration", "penetration", 3)]


def cell(values: dict, key: str, digits: int) -> str:
    """A value, with its standard deviation over draws when it has one."""
    if key not in values:
        return ""
    text = f"{values[key]:.{digits}f}"
    return text + (f" ± {values[key + '_sd']:.{digits}f}" if key + "_sd" in values else "")


def table(rows: dict[str, dict], columns) -> str:
    lines = ["| method | " + " | ".join(label for _, label, _ in columns) + " |",
             "| --- |" + " ---: |" * len(columns)]
    for name, values in rows.items():
        cells = [cell(values, key, digits) for key, _, digits in columns]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def spread_plot(results: dict, out: Path) -> Path:
    """Each method's spread over the test bodies' along their principal directions."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 3.8))
    for name, r in results.items():
        spread = r["shape_spread"]
        ax.plot(range(1, len(spread) + 1), spread, marker="o", markersize=3, label=name,
                linestyle="--" if name == TrainingSet.name else "-")
    ax.axhspan(0.9, 1.1, color="0.9", zorder=0)
    ax.axhline(1.0, color="0.5", linewidth=0.8)
    ax.set(xlabel="principal direction of the test bodies", ylabel="spread / real spread",
           title="Sample spread per principal direction (shaded: 0.9-1.1)")
    ax.legend(fontsize=8, ncol=2)
    fig.tight_layout()
    path = out / "shape_spread.png"
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def write_report(out: Path, results: dict, info: dict) -> Path:
    shape_rows = {name: {**r.get("reconstruction", {}), **r["shapes"]} for name, r in results.items()}
    whitened_rows = {name: r["shapes_whitened16"] for name, r in results.items()}
    measure_rows = {name: r["shapes_measures"] for name, r in results.items()}
    pose_rows = {name: {**r.get("reconstruction", {}), **r["poses"]} for name, r in results.items()}
    in_domain = {name: r["poses_vs_train"] for name, r in results.items() if "poses_vs_train" in r}
    text = f"""# Evaluation: {info['bundle_id']}

Bundle `{info['bundle']}`; shapes `{info['shapes']}` ({info['test_shapes']} test bodies), poses
`{info['poses']}` ({info['test_poses']} test poses). {info['samples']} samples per method and
domain, seed {info['seed']}, k = {info['k']}. Written by `{info['command']}` in
{info['seconds']:.0f} s.

## Shapes

{table(shape_rows, SHAPE_COLUMNS)}

Reconstruction: per-vertex error of the test bodies. Precision, recall, density, coverage
(k = {info['k']}) and MMD² (Gaussian kernel, bandwidth the median test distance) are measured in
the first {info['feature_components']} PCA coordinates (mm) of every {FEATURE_VERTEX_STRIDE}th
vertex, fitted on training bodies (`shape_features.safetensors`). Noise / real: the mean normal
component of the uniform mesh Laplacian over that of the test bodies ({info['real_noise_mm']:.3f}
mm). Asym.: mean distance between a vertex and its mirrored left/right twin. In range: the
fraction whose height, waist and mass all lie inside the test set's 1st-99th percentiles.
The first row is real: training bodies against the test bodies, the ceiling of every column.

In that space one direction holds 92% of the variance, so a dropped mode can hide. The same
metrics in the test bodies' first {info['whitened_components']} principal directions, each
scaled to unit variance, where every direction counts:

{table(whitened_rows, SPACE_COLUMNS)}

And in height, waist and mass, z-scored by the test bodies:

{table(measure_rows, SPACE_COLUMNS)}

Measurements: means, two-sample Kolmogorov-Smirnov statistics against the test bodies, the
fractions in the test bodies' tails (BMI above their 95th and below their 5th percentile; shorter
than their 10th height percentile with a BMI above their 90th: a real set has 0.05, 0.05 and
{info['real_short_heavy']:.3f}), and memorisation (median distance of a sample to the nearest of
{info['memory_bodies']} training bodies over that to the nearest of the test bodies, in the
PCA-64 space; near 1 means samples are no closer to what was trained on than to fresh bodies):

{table(shape_rows, MEASURE_COLUMNS)}

![spread per direction](shape_spread.png)

## Poses

{table(pose_rows, POSE_COLUMNS)}

Reconstruction: mean per-joint geodesic error of the test poses. Distribution metrics in the
positions of {len(POSE_FEATURE_BONES)} joints (canonical joints, hands, toes) from forward
kinematics on the mean training skeleton. APD: mean distance between two samples' joints.
Beyond limits: the fraction with a joint's rotation vector outside the training range by more
than {np.rad2deg(LIMIT_MARGIN_RAD):.0f} degrees on an axis. Penetration: the fraction whose
mean-body capsules ({len(info['capsules'])} parts: {', '.join(info['capsules'])}; radius the
median distance of the part's vertices to its segment) overlap by more than 40% of their radii for a pair of
parts that do not meet at a joint.

The test poses are whole clips held out ({info['test_clips']}): motions unlike any training clip,
so even real training poses score a precision near zero against them, and these columns measure
how far a prior reaches beyond its training motions. Against the {info['train_poses']} training
poses instead (which rewards memorising them, but shows realism and dropped modes within the
motions it was taught):

{table(in_domain, POSE_COLUMNS[1:6])}

## Pictures

![shapes](samples_shapes.png)

![poses](samples_poses.png)

![height and mass](histograms.png)
"""
    path = out / "report.md"
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    tmp.replace(path)
    return path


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
    data = TrainingData(train_config, model_config.shape_basis)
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


# --- poses by category, on held-out clips (issue 11) ---------------------------------------

POSE_SAMPLES = 10_000
HELD_OUT_CAP = 2_000  # held-out frames per category, drawn at random, to bound the k-NN cost


def nearest_labels(points: torch.Tensor, reference: torch.Tensor, labels: torch.Tensor,
                   chunk: int = 1024) -> torch.Tensor:
    """(N,) label of each point's nearest reference point."""
    return torch.cat([labels[torch.cdist(part, reference).argmin(1)]
                      for part in points.split(chunk)])


def knn_radii_chunked(points: torch.Tensor, k: int, chunk: int = 1024) -> torch.Tensor:
    """`realism.knn_radii` in row chunks: 10,000 points would need an 800 MB distance matrix."""
    return torch.cat([torch.cdist(part, points).kthvalue(k + 1, dim=1).values
                      for part in points.split(chunk)])


def coverage_recall(real: torch.Tensor, fake: torch.Tensor, k: int) -> tuple[float, float]:
    """Coverage (the fraction of real k-NN balls holding a generated point) and recall (the
    fraction of real points inside the generated set's k-NN balls) of (N, D) real features by
    (M, D) generated ones, as in model/realism.py, without an (M, M) matrix."""
    real, fake = real.double(), fake.double()
    real_radii, fake_radii = knn_radii_chunked(real, k), knn_radii_chunked(fake, k)
    covered = torch.zeros(len(real), dtype=torch.bool)
    recalled = torch.zeros(len(real), dtype=torch.bool)
    for part, radii in zip(fake.split(1024), fake_radii.split(1024), strict=True):
        distances = torch.cdist(part, real)  # (m, N)
        covered |= (distances <= real_radii[None]).any(0)
        recalled |= (distances <= radii[:, None]).any(0)
    return covered.double().mean().item(), recalled.double().mean().item()


class PoseSpace:
    """Poses on a bundle's mean body: joint-position features (m, root at the origin, no
    heading: the canonical poses carry none), rotation vectors and capsule penetration."""

    def __init__(self, bundle):
        from model.humans import HumanModel

        self.humans = HumanModel(bundle)
        mean = self.humans.mean_shape
        self.rig = self.humans.rig
        self.heads = mean.bone_heads[0]
        names = list(bundle.manifest["bone_names"])
        self.feature_bones = torch.tensor([names.index(b) for b in POSE_FEATURE_BONES])
        self.capsules = realism.build_capsules(names, self.heads, mean.rest_vertices[0])

    def posed_heads(self, rotations: torch.Tensor) -> torch.Tensor:
        quats = matrix_to_quat(rotations)
        heads = self.heads.expand(len(quats), -1, -1)
        return torch.cat([self.rig.posed_heads(h, q)
                          for h, q in zip(heads.split(2048), quats.split(2048), strict=True)])

    def features(self, heads: torch.Tensor) -> torch.Tensor:
        return (heads[:, self.feature_bones] - heads[:, :1]).flatten(1)


def pose_category_evaluation(bundle_dir: Path, poses_dir: Path | None = None,
                             samples: int = POSE_SAMPLES, k: int = 5, seed: int = 0) -> dict:
    """Per category of the pose data set: reconstruction of its held-out (test) clips through
    the pose auto-encoder (degrees per joint; mm of joint positions on the mean body), and the
    coverage and recall of those clips by `samples` samples of the whole prior (each sample's
    category drawn in proportion to the training frames, for a bundle with categories); for a
    bundle with categories also by `samples` samples of that category alone, with their share
    beyond the category's learned rotation limits and their capsule penetration next to the
    category's training rate. As a ceiling, as many random training poses as samples stand in
    for the samples ("training data" columns)."""
    from model.data.poses import PoseData

    bundle = load_bundle(bundle_dir)
    poses = PoseData(poses_dir or bundle.manifest["training"]["config"]["train"]["poses"])
    space = PoseSpace(bundle)
    net = space.humans.net
    conditional = space.humans.conditional
    bundle_names = space.humans.categories.names if conditional else []
    rng = np.random.default_rng(seed)
    generator = torch.Generator().manual_seed(seed)

    check = bundle_check(bundle)
    served, unchecked_prior = GanPrior("dspp", net, check), GanPrior("dspp", net)

    @torch.no_grad()
    def draw(count: int, label: int | None, labels=None, checked: bool = True) -> torch.Tensor:
        """Samples as the service draws them (failing the bundle's plausibility check, drawn
        again), or unchecked: the generator's own first draws."""
        if conditional and labels is None:
            labels = torch.full((count,), label, dtype=torch.long)
        prior = served if checked else unchecked_prior
        return net.pose_ae.decode(prior.pose_codes(count, generator, labels))

    train_index, test_index = poses.split("train"), poses.split("test")
    rotations = quat_to_matrix(torch.from_numpy(poses.quats))
    category = poses.category
    names = poses.category_names
    train_frames = np.array([(category[train_index] == c).sum() for c in range(len(names))])
    if conditional:
        weights = np.array([train_frames[names.index(n)] if n in names else 0
                            for n in bundle_names], dtype=float)
        labels = torch.from_numpy(rng.choice(len(bundle_names), samples, p=weights / weights.sum()))
        mixture = draw(samples, None, labels)
        unchecked = draw(samples, None, labels, checked=False)
    else:
        mixture = draw(samples, None)
        unchecked = draw(samples, None, checked=False)
    mixture_heads = space.posed_heads(mixture)
    mixture_features = space.features(mixture_heads)
    train_rot = rotations[train_index]
    train_heads = space.posed_heads(train_rot)
    # The ceiling: as many training poses as samples, drawn at random, as if they were samples.
    ceiling = torch.from_numpy(rng.choice(len(train_index), min(samples, len(train_index)),
                                          replace=False))
    ceiling_features = space.features(train_heads[ceiling])
    ceiling_labels = torch.from_numpy(category[train_index][ceiling.numpy()])
    limits = realism.rotation_limits(Reference.rotvecs(train_rot), LIMIT_MARGIN_RAD)
    overall = {
        "beyond_limits": realism.beyond_limits(Reference.rotvecs(mixture), *limits)
        .double().mean().item(),
        "penetration": space.capsules.penetrating(mixture_heads).double().mean().item(),
        "train_penetration": space.capsules.penetrating(train_heads).double().mean().item(),
        "checked": check is not None,
        "unchecked_beyond_limits": realism.beyond_limits(Reference.rotvecs(unchecked), *limits)
        .double().mean().item(),
        "unchecked_penetration": space.capsules.penetrating(space.posed_heads(unchecked))
        .double().mean().item(),
    }
    rows = {}
    for c, name in enumerate(names):
        held = test_index[category[test_index] == c]
        row = {"test_clips": len(set(poses.clip[held])), "test_poses": len(held),
               "train_poses": int(train_frames[c])}
        if len(held) > HELD_OUT_CAP:
            held = np.sort(rng.choice(held, HELD_OUT_CAP, replace=False))
        if len(held) > k:
            real = rotations[held]
            with torch.no_grad():
                decoded = net.pose_ae.decode(net.pose_ae.encode(real))
            real_heads = space.posed_heads(real)
            real_features = space.features(real_heads)
            row["rec_deg"] = geodesic_deg(decoded, real).mean().item()
            row["rec_mm"] = ((space.posed_heads(decoded) - real_heads)[:, space.feature_bones]
                             .norm(dim=-1).mean().item() * 1000.0)
            row["coverage"], row["recall"] = coverage_recall(real_features, mixture_features, k)
            row["coverage_train"], row["recall_train"] = coverage_recall(
                real_features, ceiling_features, k)
        if conditional and name in bundle_names:
            own = draw(samples, bundle_names.index(name))
            own_heads = space.posed_heads(own)
            # Does the label steer the sample? The share whose nearest training pose is of the
            # asked category (by chance: the category's share of the training poses).
            row["nearest_own"] = (nearest_labels(space.features(own_heads), ceiling_features,
                                                 ceiling_labels) == c).double().mean().item()
            row["train_share"] = float(train_frames[c] / train_frames.sum())
            if len(held) > k:
                row["coverage_own"], row["recall_own"] = coverage_recall(
                    real_features, space.features(own_heads), k)
            cat_train = train_index[category[train_index] == c]
            if len(cat_train):
                cat_limits = realism.rotation_limits(Reference.rotvecs(rotations[cat_train]),
                                                     LIMIT_MARGIN_RAD)
                row["beyond_own_limits"] = realism.beyond_limits(
                    Reference.rotvecs(own), *cat_limits).double().mean().item()
                row["beyond_limits"] = realism.beyond_limits(
                    Reference.rotvecs(own), *limits).double().mean().item()
                row["penetration"] = space.capsules.penetrating(own_heads).double().mean().item()
                raw = draw(samples, bundle_names.index(name), checked=False)
                row["unchecked_beyond_limits"] = realism.beyond_limits(
                    Reference.rotvecs(raw), *limits).double().mean().item()
                row["unchecked_penetration"] = space.capsules.penetrating(
                    space.posed_heads(raw)).double().mean().item()
                row["train_penetration"] = space.capsules.penetrating(
                    train_heads[np.isin(train_index, cat_train)]).double().mean().item()
        rows[name] = row
    held = test_index if len(test_index) <= HELD_OUT_CAP * 4 else np.sort(
        rng.choice(test_index, HELD_OUT_CAP * 4, replace=False))
    held_features = space.features(space.posed_heads(rotations[held]))
    overall["coverage"], overall["recall"] = coverage_recall(held_features, mixture_features, k)
    overall["coverage_train"], overall["recall_train"] = coverage_recall(
        held_features, ceiling_features, k)
    return {"bundle": str(bundle_dir), "bundle_id": bundle.bundle_id, "poses": str(poses.root),
            "conditional": conditional, "samples": samples, "k": k, "seed": seed,
            "overall": overall, "categories": rows}


POSE_CATEGORY_COLUMNS = [
    ("test_clips", "test clips", 0), ("test_poses", "test poses", 0),
    ("rec_deg", "rec. (deg)", 1), ("rec_mm", "rec. (mm)", 1),
    ("coverage", "coverage (prior)", 3), ("recall", "recall (prior)", 3),
    ("coverage_train", "coverage (training data)", 3), ("recall_train", "recall (training data)", 3),
    ("coverage_own", "coverage (category)", 3), ("recall_own", "recall (category)", 3),
    ("nearest_own", "nearest is own", 3), ("train_share", "training share", 3),
    ("beyond_own_limits", "beyond own limits", 3), ("beyond_limits", "beyond limits", 3),
    ("penetration", "penetration", 3), ("train_penetration", "training penetration", 3),
    ("unchecked_beyond_limits", "unchecked: beyond limits", 3),
    ("unchecked_penetration", "unchecked: penetration", 3)]


def pose_category_report(result: dict) -> str:
    """Markdown: the overall numbers and one row per category (blank where not measured)."""
    o = result["overall"]
    lines = [f"# Poses by category: {result['bundle_id']}", "",
             f"Pose set `{result['poses']}`; {result['samples']:,} samples per set, k = "
             f"{result['k']}, seed {result['seed']}; "
             + ("a bundle with pose categories." if result["conditional"]
                else "a bundle without pose categories (prior samples only)."), "",
             (f"Whole prior: coverage {o['coverage']:.3f}, recall {o['recall']:.3f} of all "
              f"held-out poses (as many training poses: {o['coverage_train']:.3f}, "
              f"{o['recall_train']:.3f}); {o['beyond_limits']:.1%} beyond the learned rotation "
              "limits; "
              f"penetration {o['penetration']:.1%} (training data "
              f"{o['train_penetration']:.1%})"
              + (f"; the generator's unchecked first draws: {o['unchecked_beyond_limits']:.1%} "
                 f"beyond the limits, penetration {o['unchecked_penetration']:.1%}. Samples "
                 "that fail the plausibility check are drawn again, as the service does"
                 if o.get("checked") else "; the bundle has no plausibility check") + "."), ""]
    used = [c for c in POSE_CATEGORY_COLUMNS
            if any(c[0] in row for row in result["categories"].values())]
    lines.append("| category | " + " | ".join(label for _, label, _ in used) + " |")
    lines.append("| --- |" + " ---: |" * len(used))
    for name, row in result["categories"].items():
        cells = [("" if key not in row else f"{row[key]:,.{digits}f}") for key, _, digits in used]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def category_contact_sheet(bundle_dir: Path, out: Path, per_row: int = 8, seed: int = 0) -> Path:
    """One row per pose category of a bundle with categories: `per_row` samples of that
    category on the bundle's mean body (seeds 0, 1, ...: as the service draws them)."""
    from model.data.preview import contact_sheet
    from model.humans import HumanModel

    humans = HumanModel(load_bundle(bundle_dir))
    if not humans.conditional:
        raise ValueError(f"{bundle_dir}: a bundle without pose categories")
    bodies, titles = [], []
    seeds = list(range(seed, seed + per_row))
    for name in humans.categories.names:
        poses = humans.sample_poses(seeds, categories=[name])
        bodies.append(humans.pose_vertices(humans.mean_shape, poses))
        titles += [f"{name}, seed {s}" for s in seeds]
    contact_sheet(torch.cat(bodies).numpy(), humans.faces.numpy(), titles, out, columns=per_row,
                  title=f"samples per pose category on the mean body, bundle {humans.bundle.bundle_id}")
    return out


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
    args = parser.parse_args(argv)
    args.argv = argv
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

