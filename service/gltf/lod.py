"""Levels of detail: `lod` 1, 2 and 3 keep about 50, 25 (23) and 10% of the template's triangles.

Each level is simplified once per template, from one reference body (the bundle's mean rest
shape), by meshoptimizer's quadric simplifier over the glTF vertices: its result indexes the
original vertices, so a level keeps a subset of the template's vertices (and their UVs, skin
weights and template index as they are) with new triangles, and every body of a level shares
that connectivity. Seam copies share a position, which the simplifier keeps together, so UV
seams stay closed. A body of a level is its kept vertices' rows: its per-body work (axes,
footprints, normals, positions) falls with the vertex count.
"""

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse

from model.geometry import vertex_normals
from service.gltf.template import GlbTemplate, Skin, VertexOrder, meshopt_order, to_gltf_axes

# Of the template's triangles, per level. Level 2 keeps 23%, not 25: a body's skeleton nodes and
# bind matrices (about 30 kB) do not shrink with it, and at 23% a crowd's file is under 30% of
# lod 0's bytes (29.7% at count=64; 31.5% at 25%), well within its error bound (bench/lod.py).
TRIANGLE_SHARES = {1: 0.5, 2: 0.23, 3: 0.1}

# The reference is rounded to 0.1 mm before simplifying, so that another device's last-bit
# differences in the mean shape seldom change a level's triangles (only a coordinate that lies
# on a rounding boundary can).
REFERENCE_DECIMALS = 4


@dataclass
class Lod:
    """One level: `kept` (U,) ascending template vertices its bodies keep (None: all of them),
    `faces` (F, 3) int32 triangles over the kept rows, `order` the glTF vertices over the kept
    rows. A file's per-body arrays of a level are in the glTF vertex order it writes (`order`,
    or meshopt's, `vertex_order`): the glTF vertices' `template_vertex` rows of the bodies."""

    level: int
    kept: np.ndarray | None
    faces: np.ndarray
    order: VertexOrder
    _orders: dict = field(default_factory=dict, repr=False)
    _faces: dict = field(default_factory=dict, repr=False)
    _skin_matrices: dict = field(default_factory=dict, repr=False)

    @property
    def triangle_count(self) -> int:
        return len(self.faces)

    def normals(self, vertices: np.ndarray, order: VertexOrder) -> np.ndarray:
        """Unit vertex normals of (B, N, 3) bodies in `order` (one of the level's), over the
        level's triangles laid on the first copy of each vertex; a seam copy gets the normal of
        the vertex it copies, as it would in row order."""
        if id(order) not in self._faces:
            self._faces[id(order)] = order.first_copy[self.faces].astype(np.int32)
        return vertex_normals(vertices, self._faces[id(order)], rows=order.copy_of)

    def vertex_order(self, template: GlbTemplate, compress: str) -> VertexOrder:
        """The level's glTF vertices, reordered for meshopt's codecs when `compress` is
        meshopt (level 0: the template's own)."""
        if self.kept is None:
            return template.vertex_order(compress)
        if compress != "meshopt":
            return self.order
        if "meshopt" not in self._orders:
            self._orders["meshopt"] = meshopt_order(self.order)
        return self._orders["meshopt"]

    def skin_matrix(self, skin: Skin, order: VertexOrder) -> scipy.sparse.csr_matrix:
        """The skin's (N, J) weights of the glTF vertices of `order`."""
        key = (id(skin), id(order))
        if key not in self._skin_matrices:
            self._skin_matrices[key] = skin.skin_matrix[order.template_vertex]
        return self._skin_matrices[key]


def full_level(template: GlbTemplate) -> Lod:
    """Level 0, all of the template (built once)."""
    if template.full_level is None:
        template.full_level = Lod(0, None, template.faces, template.order)
    return template.full_level


def build_lods(template: GlbTemplate, reference_vertices) -> None:
    """Simplify the template into levels 1 to 3 from (V, 3) Anny-axes `reference_vertices`,
    once: a template that has them keeps them."""
    if template.lods:
        return
    reference = np.round(to_gltf_axes(reference_vertices).astype(np.float64),
                         REFERENCE_DECIMALS).astype(np.float32)
    template.lods.update({level: simplified_level(template, reference, level, share)
                          for level, share in TRIANGLE_SHARES.items()})


def simplified_level(template: GlbTemplate, reference: np.ndarray, level: int,
                     share: float) -> Lod:
    """The level keeping about `share` of the triangles of the template's glTF vertices,
    simplified over the (V, 3) glTF-axes reference body."""
    import meshoptimizer

    base = template.order
    positions = np.ascontiguousarray(reference[base.vertex])
    indices = base.indices.astype(np.uint32)
    target = int(round(len(indices) // 3 * share)) * 3
    destination = np.zeros(len(indices), np.uint32)
    # target_error 1 (the whole mesh's extent): the triangle count alone decides
    count = meshoptimizer.simplify(destination, indices, positions, target_index_count=target,
                                   target_error=1.0)
    corners = destination[:count].astype(np.int64)
    used = np.unique(corners)  # ascending glTF vertices: template vertices, then seam copies
    kept = np.unique(base.vertex[used])
    order = VertexOrder(np.searchsorted(kept, base.vertex[used]),
                        None if base.texcoords is None else base.texcoords[used],
                        np.searchsorted(used, corners), kept)
    faces = np.searchsorted(kept, base.vertex[corners]).reshape(-1, 3).astype(np.int32)
    return Lod(level, kept, faces, order)


def levels(template: GlbTemplate, lod: int | str) -> list[Lod]:
    """The levels a file of option `lod` holds, finest first: one, or all four for `all`."""
    wanted = [0, *TRIANGLE_SHARES] if lod == "all" else [lod]
    if any(level > 0 for level in wanted) and not template.lods:
        raise ValueError("this template has no levels of detail (service.gltf.lod.build_lods)")
    return [full_level(template) if level == 0 else template.lods[level] for level in wanted]
