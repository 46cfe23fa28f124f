"""Vertex normals of one triangle topology, for one body or a batch: the one home of this math
(the GLB encoder and the realism metrics both call it)."""

import numpy as np

from model import bulk, kernels


def vertex_normals(vertices: np.ndarray, faces: np.ndarray,
                   degenerate: tuple[float, float, float] = (0.0, 1.0, 0.0),
                   rows: np.ndarray | None = None) -> np.ndarray:
    """Area-weighted unit vertex normals, float32, of (V, 3) or (B, V, 3) vertices over (F, 3)
    faces; a vertex with no area gets `degenerate`. With `rows` (N,), row n of the answer is the
    normal of vertex `rows[n]` (vertices written out with copies, as a glTF file's seams).

    Face normals in float32, summed onto the vertices in float64 in face order, body by body
    (`model.kernels.vertex_normals`), so a body's normals have the same bits alone or in a
    batch, and a bulk batch is split over the cores (`model.bulk`). Normalised in float64: unit
    to ~1e-7 in float32.
    """
    vertices = np.asarray(vertices, dtype=np.float32)
    single = vertices.ndim == 2
    batch = np.ascontiguousarray(vertices[None] if single else vertices)
    faces = np.ascontiguousarray(faces, dtype=np.int32)
    degenerate = np.asarray(degenerate, dtype=np.float32)
    rows = np.arange(batch.shape[1]) if rows is None else np.ascontiguousarray(rows)
    out = np.empty((len(batch), len(rows), 3), dtype=np.float32)
    bulk.run(lambda start, stop: kernels.vertex_normals(batch[start:stop], faces, rows,
                                                        degenerate, out[start:stop]), len(batch))
    return out[0] if single else out
