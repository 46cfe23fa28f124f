"""The evaluation report's pictures and text (model/evaluate.py): contact sheets, histograms, the
shape spread plot, the Markdown tables of report.md and the pose-category report.
"""

from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from model.bundle import load_bundle
from model.conditions import DEFAULT_BODY, BodyRequest, matching_rows, table_values
from model.rig import place_on_ground
from model.scores import (
    FEATURE_VERTEX_STRIDE,
    LIMIT_MARGIN_RAD,
    POSE_FEATURE_BONES,
    Reference,
    TrainingSet,
)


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
    shape_rows = {name: {**r.get("reconstruction", {}), **r["shapes"]}
                  for name, r in results.items()}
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
median distance of the part's vertices to its segment) overlap by more than 40% of their radii
for a pair of parts that do not meet at a joint.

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


POSE_CATEGORY_COLUMNS = [
    ("test_clips", "test clips", 0), ("test_poses", "test poses", 0),
    ("rec_deg", "rec. (deg)", 1), ("rec_mm", "rec. (mm)", 1),
    ("coverage", "coverage (prior)", 3), ("recall", "recall (prior)", 3),
    ("coverage_train", "coverage (training data)", 3),
    ("recall_train", "recall (training data)", 3),
    ("coverage_own", "coverage (category)", 3), ("recall_own", "recall (category)", 3),
    ("nearest_own", "nearest is own", 3), ("train_share", "training share", 3),
    ("beyond_own_limits", "beyond own limits", 3), ("beyond_limits", "beyond limits", 3),
    ("penetration", "penetration", 3), ("train_penetration", "training penetration", 3),
    ("unchecked_beyond_limits", "unchecked: beyond limits", 3),
    ("unchecked_penetration", "unchecked: penetration", 3)]
POSE_SOURCE_COLUMNS = [
    ("train_clips", "training clips", 0), ("train_poses", "training poses", 0),
    ("test_clips", "test clips", 0), ("test_poses", "test poses", 0),
    ("coverage", "coverage (prior)", 3), ("recall", "recall (prior)", 3),
    ("coverage_train", "coverage (training data)", 3),
    ("recall_train", "recall (training data)", 3)]


def pose_category_report(result: dict) -> str:
    """Markdown: the overall numbers, one row per category (blank where not measured) and one
    per source."""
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
    if result.get("sources"):
        lines += ["", "By source (the whole prior's samples and the training poses, as above, "
                  "against each source's held-out poses):", "",
                  "| source | " + " | ".join(label for _, label, _ in POSE_SOURCE_COLUMNS) + " |",
                  "| --- |" + " ---: |" * len(POSE_SOURCE_COLUMNS)]
        for name, row in result["sources"].items():
            cells = [("" if key not in row else f"{row[key]:,.{digits}f}")
                     for key, _, digits in POSE_SOURCE_COLUMNS]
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
                  title="samples per pose category on the mean body, bundle "
                        f"{humans.bundle.bundle_id}")
    return out


BUILDS = ("light", "average", "heavy")  # the adult bodies' BMI terciles, as bench/penetration.py


def build_requests(humans) -> dict[str, BodyRequest]:
    """A body request per build: BMI within the lightest, middle and heaviest third of the
    bundle's adult bodies."""
    table = humans.condition_table
    bmi = table_values(table[matching_rows(table, DEFAULT_BODY)])["bmi"]
    edges = [float(bmi.min()), *bmi.quantile(torch.tensor([1 / 3, 2 / 3],
                                                          dtype=bmi.dtype)).tolist(),
             float(bmi.max())]
    return {name: BodyRequest(bmi=(low, high))
            for name, low, high in zip(BUILDS, edges, edges[1:], strict=False)}


def served_humans(humans, seeds: list[int], category: str, bodies: list[BodyRequest]):
    """The seeds' humans as /v1/sample serves them with that category and a body request each:
    the body drawn to its request, the pose of the category, cleared of its body.
    (Shapes, Poses)."""
    shapes = humans.sample_shapes(seeds, bodies=bodies)
    poses = humans.sample_poses(seeds, categories=[category])
    return shapes, humans.clear_of_bodies(shapes, poses)[0]


def build_contact_sheets(bundle_dir: Path, out: Path, per_build: int = 4, seed: int = 0,
                         categories: list[str] | None = None) -> list[Path]:
    """One PNG per pose category (`samples_<category>_by_build.png`): a row per build (light,
    average, heavy adults), `per_build` served humans each, women and men by turns, the same
    seeds in every row."""
    from model.data.preview import contact_sheet
    from model.humans import HumanModel

    humans = HumanModel(load_bundle(bundle_dir))
    if not (humans.conditional and humans.body_conditioned):
        raise ValueError(f"{bundle_dir}: a bundle without pose categories or body conditions")
    requests, seeds = build_requests(humans), list(range(seed, seed + per_build))
    written = []
    for name in tqdm(categories or humans.categories.names, desc="build sheets", unit="category"):
        bodies, titles = [], []
        for build, body in requests.items():
            asked = [replace(body, sex=("female", "male")[i % 2]) for i in range(per_build)]
            with torch.no_grad():
                shapes, poses = served_humans(humans, seeds, name, asked)
                bodies.append(humans.pose_vertices(shapes, poses))
            bmi = shapes.measurements["mass_kg"] / shapes.measurements["height_m"].square()
            titles += [f"{build} {request.sex}, BMI {value:.1f}"
                       for request, value in zip(asked, bmi.tolist(), strict=True)]
        path = out / f"samples_{name}_by_build.png"
        low, high = requests["light"].bmi[1], requests["heavy"].bmi[0]
        contact_sheet(torch.cat(bodies).numpy(), humans.faces.numpy(), titles, path,
                      columns=per_build,
                      title=f"{name}, served (seeds {seeds[0]}-{seeds[-1]}), "
                            f"{humans.bundle.bundle_id}"
                            f"\nrows: light (BMI < {low:.1f}), average, heavy (> {high:.1f})")
        written.append(path)
    return written
