"""Measuring a fit against a surface (model/fit.py): points sampled on a mesh by area, vertex
subsets spread over the template, exact point-to-mesh distances, and the targets whose
symmetric losses the fit minimises (sampled points with their k-d tree, or known
correspondences).
"""

import math
from functools import cached_property

import numpy as np
import torch
import trimesh
from scipy.spatial import cKDTree


def sample_surface(vertices: np.ndarray, faces: np.ndarray, count: int,
                   seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(count, 3) points spread over the surface by area, and their face normals."""
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    points, face_index = trimesh.sample.sample_surface(mesh, count, seed=seed)
    return np.asarray(points), np.asarray(mesh.face_normals[face_index])


def spread_subset(points: np.ndarray, count: int) -> np.ndarray:
    """Sorted indices of about `count` points spread evenly: one per cell of a cubic grid
    whose cell size is searched for (vectorised; greedy farthest-point sampling of 2,500 of
    the template's vertices took 1.9 s)."""
    low, high = 1e-4, float(np.ptp(points, axis=0).max())
    chosen = np.arange(len(points))
    for _ in range(30):
        size = math.sqrt(low * high)
        cells = np.floor((points - points.min(0)) / size).astype(np.int64)
        _, first = np.unique(cells, axis=0, return_index=True)
        if len(first) > count:
            low = size
        else:
            high = size
        if abs(len(first) - count) <= 0.02 * count:
            chosen = first
            break
        chosen = first
    return np.sort(chosen)


class FaceRing:
    """The faces around each vertex of a mesh, padded with -1, for `surface_distances`."""

    def __init__(self, faces: np.ndarray, vertex_count: int):
        flat = faces.reshape(-1)
        order = np.argsort(flat, kind="stable")
        vertex_of = flat[order]
        counts = np.bincount(vertex_of, minlength=vertex_count)
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        slot = np.arange(len(order)) - starts[vertex_of]
        self.ring = np.full((vertex_count, max(int(counts.max()), 1)), -1, dtype=np.int64)
        self.ring[vertex_of, slot] = order // 3
        self.faces = faces
        self.used = np.flatnonzero(counts)
        self.vertex_count = vertex_count

    @cached_property
    def rim(self) -> np.ndarray:
        """(V,) the vertices on a hole's rim: on an edge of one face only (an edge as one
        number: np.unique over rows is ten times slower)."""
        count = self.vertex_count
        edges = np.sort(self.faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2).astype(np.int64), axis=1)
        keys, uses = np.unique(edges[:, 0] * count + edges[:, 1], return_counts=True)
        single = keys[uses == 1]
        rim = np.zeros(count, dtype=bool)
        rim[np.concatenate([single // count, single % count])] = True
        return rim

    def over_holes(self, points: np.ndarray, vertices: np.ndarray) -> np.ndarray:
        """(N,) whether each point's nearest vertex of the mesh is on a hole's rim: a point of
        another surface that lies over a hole of this one (a scan's cut-away part)."""
        _, nearest = cKDTree(vertices[self.used]).query(points)
        return self.rim[self.used[nearest]]


def surface_distances(points: np.ndarray, vertices: np.ndarray, ring: FaceRing,
                      neighbours: int = 3) -> np.ndarray:
    """Distance of each point to the triangle mesh, exact whenever the closest point lies on a
    triangle around one of the point's `neighbours` nearest vertices."""
    used = ring.used  # vertices no face refers to (a cut mesh keeps them) have no ring
    _, nearest = cKDTree(vertices[used]).query(points, k=min(neighbours, len(used)))
    candidates = ring.ring[used[nearest]].reshape(len(points), -1)  # (N, k * D)
    rows, cols = np.nonzero(candidates >= 0)
    triangles = vertices[ring.faces[candidates[rows, cols]]]
    closest = trimesh.triangles.closest_point(triangles, points[rows])
    distance = np.full(candidates.shape, np.inf)
    distance[rows, cols] = np.linalg.norm(closest - points[rows], axis=1)
    return distance.min(1)


class _Pairs:
    """One round's correspondences, gathered once, component-major ((3, Q) arrays): kept model
    points' indices with their mesh samples and normals (model -> mesh), and kept mesh
    samples' model points with the samples and the model's normals there (mesh -> model)."""

    def __init__(self, there, keep_there, back, samples, target, model_normals):
        self.keep_there = torch.nonzero(keep_there)[:, 0]
        self.there_points = target.points[there].T.contiguous()
        self.there_normals = target.normals[there].T.contiguous()
        self.back = back
        self.back_points = target.points[samples].T.contiguous()
        self.back_normals = model_normals[back].T.contiguous()


class Target:
    """The mesh's surface samples, normals and k-d tree, and the symmetric loss against them."""

    def __init__(self, points: torch.Tensor, normals: torch.Tensor, coarse: int = 300):
        self.points, self.normals = points, normals
        self.tree = cKDTree(points.numpy())
        self.coarse = points[:: max(1, len(points) // coarse)]
        self.medium = points[:: max(1, len(points) // 1000)]

    def start_cost(self, placed: torch.Tensor) -> torch.Tensor:
        """(B, P, 3) placed coarse model points -> (B,) chamfer distances to the mesh."""
        return _chamfer(placed, self.coarse)

    def limb_cost(self, placed: torch.Tensor, moved: torch.Tensor) -> torch.Tensor:
        """(B, P, 3) bodies that differ only in the (P,) `moved` points -> (B,) chamfer
        distances to a finer sample of the mesh, the points that stay measured once (5-9 ms a
        limb for 65 candidates, 26-34 ms measuring every point of every body; the coarse sample
        instead left body 40001 noisy+cut 14.8 degrees off at bench/fit.py --seconds 6)."""
        stay = torch.cdist(placed[0, ~moved], self.medium)  # (P - M, Q)
        near = torch.cdist(placed[:, moved], self.medium.expand(len(placed), -1, -1))
        there = (stay.amin(1).sum() + near.amin(2).sum(1)) / placed.shape[1]
        return there + torch.minimum(near.amin(1), stay.amin(0)).mean(1)

    def cover_cost(self, placed: torch.Tensor) -> torch.Tensor:
        """(B, P, 3) -> (B,) mean distance from the finer sample to the nearest model point:
        the direction a hole in the mesh does not pull (a cut elbow drew the other direction's
        arm into the gap)."""
        return torch.cdist(self.medium.expand(len(placed), -1, -1), placed).amin(2).mean(1)

    def correspondences(self, model: torch.Tensor, trim: float, normals: torch.Tensor,
                        index=None, back_count: int | None = None, agree: float = 0.3):
        """Nearest mesh sample of each model point and nearest model point of each of about
        `back_count` samples (every k-th), with masks that drop pairs farther than `trim`
        (parts missing from the mesh, or from a coarse model, pull nothing) or facing apart
        by the model's normals (an arm against the chest)."""
        detached = model.detach().numpy()
        distance, there = self.tree.query(detached)
        there = torch.from_numpy(there)
        keep_there = torch.from_numpy(distance < trim)
        keep_there &= (normals * self.normals[there]).sum(-1) > agree
        stride = max(1, len(self.points) // back_count) if back_count else 1
        samples = torch.arange(0, len(self.points), stride)
        distance, back = cKDTree(detached).query(self.points[samples].numpy())
        back = torch.from_numpy(back)
        keep_back = torch.from_numpy(distance < trim)
        keep_back &= (normals[back] * self.normals[samples]).sum(-1) > agree
        return there, keep_there, back[keep_back], samples[keep_back]


class KnownTarget(Target):
    """A posed mesh in the template's vertex order: model vertex i pairs with mesh vertex i,
    with no search and nothing dropped (the back direction adds nothing)."""

    def __init__(self, points: torch.Tensor, normals: torch.Tensor, coarse_index: torch.Tensor,
                 medium_index: torch.Tensor, cover_index: torch.Tensor):
        self.points, self.normals = points, normals
        self.coarse = points[coarse_index]
        self.medium = points[medium_index]
        self.cover = points[cover_index]

    def start_cost(self, placed: torch.Tensor) -> torch.Tensor:
        return (placed - self.coarse).norm(dim=-1).mean(1)

    def limb_cost(self, placed: torch.Tensor, moved: torch.Tensor) -> torch.Tensor:
        return (placed - self.medium).norm(dim=-1).mean(1)

    def cover_cost(self, placed: torch.Tensor) -> torch.Tensor:
        return (placed - self.cover).norm(dim=-1).mean(1)

    def correspondences(self, model, trim, normals, index=None, back_count=None,
                        agree: float = 0.3):
        there = torch.arange(len(self.points)) if index is None else index
        none = torch.zeros(0, dtype=torch.long)
        return there, torch.ones(len(there), dtype=torch.bool), none, none


def _chamfer(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(B, P, 3) against (Q, 3): mean nearest distances both ways, (B,)."""
    distance = torch.cdist(a, b.expand(len(a), -1, -1))
    return distance.amin(2).mean(1) + distance.amin(1).mean(1)
