"""Scoring for the evaluation report (model/evaluate.py): the reference feature spaces built from
the training and test splits, reconstruction errors, the shape and pose distribution metrics
(model/realism.py) averaged over independent draws, and the per-category pose metrics.
"""

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from model import plausibility, realism
from model.baselines import (
    GanPrior,
    LinearGaussian,
    Prior,
)
from model.bundle import load_bundle
from model.measure import BodyMeasure
from model.plausibility import bundle_check
from model.rig import CANONICAL_JOINTS, Rig
from model.rotations import geodesic_deg, matrix_to_quat, quat_to_axis_angle, quat_to_matrix
from model.train import TrainingData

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
    for the samples ("training data" columns). Per source of the pose set (`sources`): its
    training and test clips and poses, and the coverage and recall of its test poses by the
    whole prior's samples and by the ceiling's training poses."""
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

    def capped(held: np.ndarray) -> np.ndarray:
        """At most HELD_OUT_CAP of the held-out poses, drawn at random, to bound the k-NN cost."""
        return held if len(held) <= HELD_OUT_CAP else np.sort(
            rng.choice(held, HELD_OUT_CAP, replace=False))

    def scored(real_features: torch.Tensor) -> dict[str, float]:
        """Coverage and recall of held-out poses by the prior's samples and by the ceiling."""
        coverage, recall = coverage_recall(real_features, mixture_features, k)
        coverage_train, recall_train = coverage_recall(real_features, ceiling_features, k)
        return {"coverage": coverage, "recall": recall, "coverage_train": coverage_train,
                "recall_train": recall_train}

    rows = {}
    for c, name in enumerate(names):
        held = test_index[category[test_index] == c]
        row = {"test_clips": len(set(poses.clip[held])), "test_poses": len(held),
               "train_poses": int(train_frames[c])}
        held = capped(held)
        if len(held) > k:
            real = rotations[held]
            with torch.no_grad():
                decoded = net.pose_ae.decode(net.pose_ae.encode(real))
            real_heads = space.posed_heads(real)
            real_features = space.features(real_heads)
            row["rec_deg"] = geodesic_deg(decoded, real).mean().item()
            row["rec_mm"] = ((space.posed_heads(decoded) - real_heads)[:, space.feature_bones]
                             .norm(dim=-1).mean().item() * 1000.0)
            row.update(scored(real_features))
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
    overall.update(scored(held_features))
    by_source = {}
    for name in sorted(set(poses.source.tolist())):
        train, held = (index[poses.source[index] == name] for index in (train_index, test_index))
        row = {"train_clips": len(set(poses.clip[train])), "train_poses": len(train),
               "test_clips": len(set(poses.clip[held])), "test_poses": len(held)}
        held = capped(held)
        if len(held) > k:
            row.update(scored(space.features(space.posed_heads(rotations[held]))))
        by_source[name or "unknown"] = row
    return {"bundle": str(bundle_dir), "bundle_id": bundle.bundle_id, "poses": str(poses.root),
            "conditional": conditional, "samples": samples, "k": k, "seed": seed,
            "overall": overall, "categories": rows, "sources": by_source}
