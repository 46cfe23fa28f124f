"""Per-body geometry for the encoders: vertex normals, the skeleton's pose (forward kinematics
from model/rig.py, in float64), the posed bodies' footprints and lowest points, and the layout of
several bodies in one scene."""

import math

import numpy as np
import scipy.sparse
import torch

from model import bulk, kernels
from model.geometry import vertex_normals as _vertex_normals
from model.rig import canonical_transforms
from model.rotations import quat_to_matrix
from service.gltf.template import GlbTemplate

# Crowds: the bodies' posed bounding boxes are kept this far apart along X (and Z between grid
# rows), so no two meshes come closer than 5 cm; the extra centimetre covers Draco's 14-bit
# positions (0.1 mm) and any float rounding.
CLEARANCE_M = 0.06


def vertex_normals(vertices: np.ndarray, template: GlbTemplate) -> np.ndarray:
    """Unit vertex normals, float32, of (V, 3) or (B, V, 3) glTF-axes bodies of the template
    topology (seam copies share their vertex's normal); +Y where a vertex has no area; a body
    of a batch has the bits it has alone (`model.geometry.vertex_normals`)."""
    return _vertex_normals(vertices, template.faces)


def quat_matrices(q: np.ndarray) -> np.ndarray:
    """(N, 4) unit quaternions (x, y, z, w), float64 -> (N, 3, 3) rotation matrices
    (`model.rotations.quat_to_matrix`)."""
    wxyz = np.ascontiguousarray(np.asarray(q, dtype=np.float64)[..., [3, 0, 1, 2]])
    return quat_to_matrix(torch.from_numpy(wxyz)).numpy()


def skin_vertices(weights: scipy.sparse.csr_matrix, vertices: np.ndarray, affine: np.ndarray,
                  out: np.ndarray) -> np.ndarray:
    """(B, V, 3) rest vertices blended by the sparse (V, J) weights of the (B, J, 12) bone
    transforms into `out` (B, V, 3) float64 (`model.kernels.skin_points`, ~2.5 influences a
    vertex)."""
    return kernels.skin_points(np.ascontiguousarray(vertices, dtype=np.float32), weights.indptr,
                               weights.indices, weights.data, affine, out)


def bone_transforms(template: GlbTemplate, heads: np.ndarray, rotations: np.ndarray
                    ) -> np.ndarray:
    """Forward kinematics of a batch in float64 (`model.rig.canonical_transforms`): (B, J, 3)
    rest heads and (B, C, 3, 3) canonical-joint rotations -> every bone's (3, 4) transform
    x -> R_j x + s_j, row-major (B, J, 12)."""
    heads = torch.from_numpy(np.ascontiguousarray(heads, dtype=np.float64))
    world_rot, shift = canonical_transforms(
        heads[:, template.canonical_bones],
        torch.from_numpy(np.ascontiguousarray(rotations, dtype=np.float64)),
        template.canonical_parent)
    affine = torch.cat([world_rot, shift[..., None]], -1)[:, template.owner]
    return affine.reshape(len(heads), template.bone_count, 12).numpy()


def layout_offsets(bounds: np.ndarray, layout: str = "row",
                   clearance: float = CLEARANCE_M) -> np.ndarray:
    """(n, 2) X and Z offsets placing bodies by their (n, 4) footprints [x_min, x_max, z_min,
    z_max] so that no two boxes come closer than `clearance`: `row`, side by side along +X;
    `grid`, rows of ceil(sqrt(n)) bodies, each row behind the previous one (-Z). Centred on the
    origin. Boxes apart by `clearance` along an axis keep the meshes inside them that far apart.
    """
    count = len(bounds)
    per_row = count if layout == "row" else math.ceil(math.sqrt(count))
    offsets = np.zeros((count, 2))
    front = 0.0
    for start in range(0, count, per_row):
        row = slice(start, min(start + per_row, count))
        widths = bounds[row, 1] - bounds[row, 0]
        left = np.r_[0.0, np.cumsum(widths[:-1] + clearance)]
        offsets[row, 0] = left - bounds[row, 0] - (left[-1] + widths[-1]) / 2.0  # centred
        if layout == "grid":  # the row's front at z = front, the next row behind its back
            offsets[row, 1] = front - bounds[row, 3].max()
            front = bounds[row, 2].min() + offsets[start, 1] - clearance
    if layout == "grid":
        offsets[:, 1] -= (front + clearance) / 2.0  # centre the rows on z = 0
    return offsets


SCATTER_TRIES = 256  # candidate places for a body before the area grows by a tenth
SCATTER_DENSITY = 0.3  # share of the area the bodies' discs take at the start


def place_bodies(bounds: np.ndarray, layout: str, seeds: list[int],
                 clearance: float = CLEARANCE_M) -> tuple[np.ndarray, np.ndarray]:
    """(n, 2) X and Z offsets and (n,) headings (radians about +Y) of bodies with (n, 4)
    footprints about their own origin. `row` and `grid` face every body to +Z
    (`layout_offsets`); `scatter` turns each to a heading and places it at random, both drawn
    from the request's seeds (the same request, the same crowd), no two bodies' discs closer
    than `clearance`: a disc about a body's origin covers its footprint whatever its heading."""
    if layout != "scatter":
        return layout_offsets(bounds, layout, clearance), np.zeros(len(bounds))
    rng = np.random.default_rng([seed % 2**63 for seed in seeds] or [0])
    radii = np.hypot(np.abs(bounds[:, :2]).max(1), np.abs(bounds[:, 2:]).max(1))
    headings = rng.uniform(0.0, 2 * np.pi, len(bounds))
    side = np.sqrt(np.pi * ((radii + clearance) ** 2).sum() / SCATTER_DENSITY)
    offsets = np.zeros((len(bounds), 2))
    for i, radius in enumerate(radii):  # bodies in turn; each looks at those placed before it
        while True:
            candidates = rng.uniform(-side / 2, side / 2, (SCATTER_TRIES, 2))
            gaps = np.linalg.norm(candidates[:, None] - offsets[None, :i], axis=-1) \
                - radii[None, :i] - radius
            free = np.flatnonzero((gaps >= clearance).all(1))
            if len(free):
                offsets[i] = candidates[free[0]]
                break
            side *= 1.1
    return offsets - offsets.mean(0), headings


def heading_quaternion(heading: float) -> tuple[float, float, float, float]:
    """A turn about glTF's up axis (+Y) as a glTF (x, y, z, w) quaternion."""
    return (0.0, float(np.sin(heading / 2)), 0.0, float(np.cos(heading / 2)))


def posed_footprints(weights: scipy.sparse.csr_matrix, vertices: np.ndarray, affine: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray]:
    """The footprints (B, 4) and lowest y (B,) of the bodies `skin_vertices` poses (same
    arguments), with its bits and those of `_footprint`, without writing the posed vertices
    (`model.kernels.posed_footprints`: 0.36 against 0.59 ms a body at batch 64; the runs in
    docs/evaluation.md, "Block sizes"). A body the kernel marks (a zero bound or a NaN
    coordinate) is posed and reduced as before."""
    vertices = np.ascontiguousarray(vertices, dtype=np.float32)
    affine = np.ascontiguousarray(affine, dtype=np.float64)
    footprints, lowest = np.empty((len(vertices), 4)), np.empty(len(vertices))
    unsure = np.empty(len(vertices), np.bool_)
    bulk.run(lambda start, stop: kernels.posed_footprints(
        vertices[start:stop], weights.indptr, weights.indices, weights.data, affine[start:stop],
        footprints[start:stop], lowest[start:stop], unsure[start:stop]), len(vertices))
    if unsure.any():
        posed = np.empty((1,) + vertices.shape[1:])
        for i in np.flatnonzero(unsure):
            skin_vertices(weights, vertices[i:i + 1], affine[i:i + 1], posed)
            footprints[i], lowest[i] = _footprint(posed[0])
    return footprints, lowest


def _footprint(body: np.ndarray) -> tuple[np.ndarray, float]:
    """[x_min, x_max, z_min, z_max] and the lowest y of one (V, 3) body, reduced over
    contiguous planes (twice as fast as over strided columns)."""
    planes = np.ascontiguousarray(body.T)
    low, high = planes.min(1), planes.max(1)
    if not (low.all() and high.all()):  # a zero bound: keep the sign the strided order gives
        return _footprints(body[None])[0], body[:, 1].min()
    return np.array([low[0], high[0], low[2], high[2]]), low[1]


def _footprints(points: np.ndarray) -> np.ndarray:
    """(B, 4) [x_min, x_max, z_min, z_max] of (B, V, 3) bodies."""
    x, z = points[..., 0], points[..., 2]
    return np.stack([x.min(1), x.max(1), z.min(1), z.max(1)], axis=1)
