"""Numbers for realism: distribution metrics between real and generated sets in a feature space,
and plausibility checks of single shapes and poses. Torch, vectorised, no training here.

Distribution metrics, with k-nearest-neighbour balls around the points of a set:
- precision and recall (Kynkaanniemi et al. 2019): the fraction of generated points inside the
  real set's manifold (the union of its balls), and of real points inside the generated one's;
- density and coverage (Naeem et al. 2020): how many real balls hold each generated point on
  average, over k; and the fraction of real balls that hold at least one generated point;
- MMD: the squared maximum mean discrepancy with a Gaussian kernel (unbiased estimate).
"""

import itertools
from dataclasses import dataclass

import numpy as np
import torch

from model import geometry

# --- distribution metrics --------------------------------------------------------------------

def knn_radii(points: torch.Tensor, k: int) -> torch.Tensor:
    """(N,) distance of each point to its k-th nearest neighbour in the set, itself excluded."""
    distances = torch.cdist(points, points)
    return distances.kthvalue(k + 1, dim=1).values  # the 1st is the point itself, at 0


def precision_recall(real: torch.Tensor, fake: torch.Tensor, k: int = 5) -> tuple[float, float]:
    real, fake = real.double(), fake.double()
    distances = torch.cdist(fake, real)  # (M, N)
    precision = (distances <= knn_radii(real, k)[None]).any(1).double().mean()
    recall = (distances.T <= knn_radii(fake, k)[None]).any(1).double().mean()
    return precision.item(), recall.item()


def density_coverage(real: torch.Tensor, fake: torch.Tensor, k: int = 5) -> tuple[float, float]:
    real, fake = real.double(), fake.double()
    distances = torch.cdist(fake, real)  # (M, N)
    inside = distances <= knn_radii(real, k)[None]
    density = inside.double().sum() / (k * len(fake))
    coverage = inside.any(0).double().mean()
    return density.item(), coverage.item()


def spread_along_directions(real: torch.Tensor, fake: torch.Tensor,
                            directions: int | None = None) -> dict[str, torch.Tensor]:
    """Along the real set's principal directions (the first `directions`, or all): the fake
    set's standard deviation over the real one's ("spread", 1 when it matches) and its mean's
    offset in real standard deviations ("shift", 0 when it matches). A mode the generator drops
    shows as a spread below 1 on the directions that separate it."""
    real, fake = real.double(), fake.double()
    mean = real.mean(0)
    _, singular, v = torch.linalg.svd(real - mean, full_matrices=False)
    rank = int((singular > 1e-6 * singular[0]).sum())  # directions the real set spans
    v = v[:min(rank, directions or rank)].T  # (D, directions)
    real_std = ((real - mean) @ v).std(0)
    projected = (fake - mean) @ v
    return {"spread": (projected.std(0) / real_std).float(),
            "shift": (projected.mean(0) / real_std).float()}


def spread_summary(match: dict[str, torch.Tensor]) -> dict[str, float]:
    """The worst directions of `spread_along_directions`: for logs and the manifest."""
    return {"spread_min": match["spread"].min().item(), "spread_max": match["spread"].max().item(),
            "shift_max": match["shift"].abs().max().item()}


def ks_statistic(a: torch.Tensor, b: torch.Tensor) -> float:
    """The two-sample Kolmogorov-Smirnov statistic: the largest gap between the two empirical
    distribution functions (0 for identical samples, 1 for disjoint ones)."""
    a, b = a.double().sort().values, b.double().sort().values
    grid = torch.cat([a, b])
    cdf_a = torch.searchsorted(a, grid, right=True) / len(a)
    cdf_b = torch.searchsorted(b, grid, right=True) / len(b)
    return (cdf_a - cdf_b).abs().max().item()


def tail_fractions(measures: dict[str, torch.Tensor],
                   real: dict[str, torch.Tensor]) -> dict[str, float]:
    """The fractions of bodies in the tails of the real set: BMI above its 95th and below its
    5th percentile, and short (below the 10th height percentile) with a BMI above the 90th."""
    def bmi(m):
        return m["mass_kg"] / m["height_m"] ** 2

    real_bmi, values = bmi(real), bmi(measures)
    q = torch.quantile(real_bmi.double(), torch.tensor([0.05, 0.90, 0.95], dtype=torch.float64))
    short = torch.quantile(real["height_m"].double(), 0.10)
    short_heavy = (measures["height_m"] < short) & (values > q[1])
    return {"bmi_above_p95": (values > q[2]).double().mean().item(),
            "bmi_below_p5": (values < q[0]).double().mean().item(),
            "short_heavy": short_heavy.double().mean().item()}


def nearest_distances(points: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
    """(N,) distance from each point to its nearest reference point."""
    return torch.cat([torch.cdist(chunk.double(), reference.double()).amin(1)
                      for chunk in points.split(1024)])


def median_distance(points: torch.Tensor) -> float:
    distances = torch.cdist(points.double(), points.double())
    upper = torch.triu_indices(len(points), len(points), offset=1)
    return distances[upper[0], upper[1]].median().item()


def mmd2(x: torch.Tensor, y: torch.Tensor, bandwidth: float) -> float:
    """Unbiased squared MMD with the kernel exp(-|a - b|^2 / (2 bandwidth^2))."""
    x, y = x.double(), y.double()

    def kernel(a, b):
        return torch.exp(-torch.cdist(a, b).pow(2) / (2.0 * bandwidth**2))

    kxx, kyy, kxy = kernel(x, x), kernel(y, y), kernel(x, y)
    m, n = len(x), len(y)
    xx = (kxx.sum() - kxx.diagonal().sum()) / (m * (m - 1))
    yy = (kyy.sum() - kyy.diagonal().sum()) / (n * (n - 1))
    return (xx + yy - 2.0 * kxy.mean()).item()


def distribution_metrics(real: torch.Tensor, fake: torch.Tensor, k: int,
                         bandwidth: float) -> dict[str, float]:
    precision, recall = precision_recall(real, fake, k)
    density, coverage = density_coverage(real, fake, k)
    return {"precision": precision, "recall": recall, "density": density,
            "coverage": coverage, "mmd": mmd2(real, fake, bandwidth)}


# --- shape plausibility ----------------------------------------------------------------------

def vertex_normals(vertices: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """(B, V, 3) area-weighted unit vertex normals (`model.geometry.vertex_normals`; zero
    where a vertex has no area)."""
    normals = geometry.vertex_normals(vertices.detach().cpu().numpy(), faces.cpu().numpy(),
                                      degenerate=(0.0, 0.0, 0.0))
    return torch.from_numpy(normals).to(vertices.device)


def umbrella_operator(faces: torch.Tensor, vertex_count: int) -> torch.Tensor:
    """Sparse (V, V) uniform Laplacian L = I - D^-1 A over the mesh's edges."""
    edges = torch.cat([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    edges = torch.cat([edges, edges.flip(1)]).unique(dim=0)
    degree = torch.bincount(edges[:, 0], minlength=vertex_count).clamp_min(1).double()
    eye = torch.arange(vertex_count)
    index = torch.cat([edges.T, torch.stack([eye, eye])], dim=1)
    values = torch.cat([-1.0 / degree[edges[:, 0]], torch.ones(vertex_count, dtype=torch.double)])
    return torch.sparse_coo_tensor(index, values, (vertex_count, vertex_count),
                                   check_invariants=True).coalesce().float()


def surface_noise_mm(vertices: torch.Tensor, faces: torch.Tensor,
                     laplacian: torch.Tensor) -> torch.Tensor:
    """(B, V) magnitude of the uniform Laplacian along the vertex normal, in mm. Its tangential
    part only reflects how regular the triangulation is, so a flat plane scores zero however it
    is triangulated, and a bumpy surface scores high."""
    batch = vertices.shape[0]
    flat = vertices.permute(1, 0, 2).reshape(vertices.shape[1], -1)  # (V, B*3)
    delta = torch.sparse.mm(laplacian, flat).reshape(-1, batch, 3).permute(1, 0, 2)
    return (delta * vertex_normals(vertices, faces)).sum(-1).abs() * 1000.0


def mirror_index(vertices: np.ndarray) -> np.ndarray:
    """For each vertex of a (V, 3) symmetric body, the vertex nearest its mirror image through
    the X = 0 plane."""
    from scipy.spatial import cKDTree

    reflected = vertices * np.array([-1.0, 1.0, 1.0])
    return cKDTree(vertices).query(reflected)[1]


def asymmetry_mm(vertices: torch.Tensor, mirror: torch.Tensor) -> torch.Tensor:
    """(B,) mean distance between each vertex and the mirror image of its left/right twin."""
    reflected = vertices[:, mirror] * vertices.new_tensor([-1.0, 1.0, 1.0])
    return (vertices - reflected).norm(dim=-1).mean(-1) * 1000.0


def inside_ranges(values: dict[str, torch.Tensor], ranges: dict[str, tuple[float, float]]):
    """(B,) True where every named value lies inside its [low, high] range."""
    inside = [(values[name] >= low) & (values[name] <= high)
              for name, (low, high) in ranges.items()]
    return torch.stack(inside).all(0)


# --- pose plausibility -----------------------------------------------------------------------

def average_pairwise_distance(points: torch.Tensor) -> float:
    """APD of (B, K, 3) joint positions: the mean over pairs of samples of their mean per-joint
    distance."""
    distances = torch.cdist(points.permute(1, 0, 2).double(), points.permute(1, 0, 2).double())
    b = points.shape[0]
    return (distances.mean(0).sum() / (b * (b - 1))).item()


def rotation_limits(rotvecs: torch.Tensor, margin_rad: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Per joint and axis, the [min, max] of (N, J, 3) training rotation vectors, widened by a
    margin."""
    return rotvecs.amin(0) - margin_rad, rotvecs.amax(0) + margin_rad


def beyond_limits(rotvecs: torch.Tensor, low: torch.Tensor, high: torch.Tensor) -> torch.Tensor:
    """(B,) True where any joint of (B, J, 3) rotation vectors leaves the learned box."""
    return ((rotvecs < low) | (rotvecs > high)).flatten(1).any(1)


def segment_distances(p0, p1, q0, q1) -> torch.Tensor:
    """Shortest distances between segments p0-p1 and q0-q1, (..., 3) each -> (...)."""
    d1, d2, r = p1 - p0, q1 - q0, p0 - q0
    a, e = (d1 * d1).sum(-1), (d2 * d2).sum(-1)
    b, c, f = (d1 * d2).sum(-1), (d1 * r).sum(-1), (d2 * r).sum(-1)
    denominator = (a * e - b * b).clamp_min(1e-12)  # zero for parallel segments: any s works
    s = ((b * f - c * e) / denominator).clamp(0.0, 1.0)
    t = ((b * s + f) / e.clamp_min(1e-12)).clamp(0.0, 1.0)
    s = ((b * t - c) / a.clamp_min(1e-12)).clamp(0.0, 1.0)  # back onto p once t was clamped
    return ((p0 + d1 * s[..., None]) - (q0 + d2 * t[..., None])).norm(dim=-1)


DEPTH = 0.4


@dataclass
class Capsules:
    """Capsules around the body's parts, between joint positions of a posed skeleton.

    Each end of a segment is the mean of some bone heads. The radius of a capsule is the median
    distance to its segment of the rest-body vertices nearest to it, so that it stands for the
    part's average thickness. Two capsules that do not meet at a joint penetrate when they
    overlap by more than DEPTH of their radii: parts at rest against each other (a hand hanging
    by the thigh) do not count, a forearm through the thigh does."""

    ends: list[tuple[list[int], list[int]]]  # bone indices averaged at each end of a segment
    radii: torch.Tensor  # (C,)
    pairs: torch.Tensor  # (P, 2) capsule pairs that may penetrate
    names: list[str]

    def segments(self, heads: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, J, 3) bone heads -> the (B, C, 3) start and end points of every capsule."""
        starts = torch.stack([heads[:, a].mean(1) for a, _ in self.ends], dim=1)
        stops = torch.stack([heads[:, b].mean(1) for _, b in self.ends], dim=1)
        return starts, stops

    def penetrating(self, heads: torch.Tensor, depth: float = DEPTH) -> torch.Tensor:
        """(B,) True where, for a pair of capsules that do not meet at a joint, the segments
        come closer than (1 - depth) times the sum of the radii."""
        starts, stops = self.segments(heads)
        i, j = self.pairs[:, 0], self.pairs[:, 1]
        distances = segment_distances(starts[:, i], stops[:, i], starts[:, j], stops[:, j])
        return (distances < (1.0 - depth) * (self.radii[i] + self.radii[j])).any(1)


# (name, start bones, end bones) on the Anny rig; sides are filled in for ".S".
CAPSULE_PARTS = [
    ("torso", ["spine05"], ["neck01"]),
    ("head", ["head"], ["eye.L", "eye.R"]),
    ("upperarm.S", ["upperarm01.S"], ["lowerarm01.S"]),
    ("forearm.S", ["lowerarm01.S"], ["wrist.S"]),
    ("hand.S", ["wrist.S"], ["finger3-1.S"]),
    ("thigh.S", ["upperleg01.S"], ["lowerleg01.S"]),
    ("shin.S", ["lowerleg01.S"], ["foot.S"]),
    ("foot.S", ["foot.S"], ["toe3-1.S"]),
]
# Parts that always touch where they meet, though not at a shared joint.
TOUCHING = [("torso", "upperarm.L"), ("torso", "upperarm.R"), ("torso", "thigh.L"),
            ("torso", "thigh.R"), ("thigh.L", "thigh.R"), ("torso", "head")]


def build_capsules(bone_names: list[str], rest_heads: torch.Tensor,
                   rest_vertices: torch.Tensor) -> Capsules:
    """Capsules of the CAPSULE_PARTS for one (J, 3) rest skeleton and its (V, 3) body."""
    parts = []
    for name, start, stop in CAPSULE_PARTS:
        sides = ("L", "R") if name.endswith(".S") else ("",)
        for side in sides:
            def resolve(bones, side=side):
                return [bone_names.index(b.replace(".S", f".{side}")) for b in bones]

            parts.append((name.replace(".S", f".{side}"), resolve(start), resolve(stop)))
    names = [p[0] for p in parts]
    capsules = Capsules([(a, b) for _, a, b in parts], torch.zeros(len(parts)),
                        torch.zeros(0, 2, dtype=torch.long), names)
    starts, stops = capsules.segments(rest_heads[None])
    distances = _vertex_segment_distances(rest_vertices, starts[0], stops[0])  # (V, C)
    nearest = distances.argmin(1)
    capsules.radii = torch.stack([distances[nearest == c, c].median() for c in range(len(parts))])
    shared = {frozenset((a, b)) for a, b in TOUCHING}
    pairs = []
    for (i, (_, a0, a1)), (j, (_, b0, b1)) in itertools.combinations(enumerate(parts), 2):
        adjacent = bool({*a0, *a1} & {*b0, *b1})
        if not adjacent and frozenset((names[i], names[j])) not in shared:
            pairs.append((i, j))
    capsules.pairs = torch.tensor(pairs)
    return capsules


def _vertex_segment_distances(points: torch.Tensor, starts: torch.Tensor,
                              stops: torch.Tensor) -> torch.Tensor:
    """(V, C) distance of every point to every segment."""
    direction = stops - starts  # (C, 3)
    t = ((points[:, None] - starts[None]) * direction[None]).sum(-1)
    t = (t / (direction * direction).sum(-1).clamp_min(1e-12)).clamp(0.0, 1.0)
    closest = starts[None] + t[..., None] * direction[None]
    return (points[:, None] - closest).norm(dim=-1)
