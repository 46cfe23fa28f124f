"""Vertex normals of one triangle topology, for one body or a batch: the one home of this math
(the GLB encoder and the realism metrics both call it)."""

import numpy as np
import scipy.sparse


def corner_incidence(corners: np.ndarray, vertex_count: int) -> scipy.sparse.csr_matrix:
    """The (V, F) float64 matrix with a 1 where a vertex is a corner of a face; `corners` is
    the (3, F) transpose of the faces."""
    faces = np.tile(np.arange(corners.shape[1]), 3)
    ones = np.ones(corners.size)
    return scipy.sparse.csr_matrix((ones, (corners.reshape(-1), faces)),
                                   shape=(vertex_count, corners.shape[1]))


def vertex_normals(vertices: np.ndarray, corners: np.ndarray,
                   incidence: scipy.sparse.csr_matrix | None = None,
                   degenerate: tuple[float, float, float] = (0.0, 1.0, 0.0)) -> np.ndarray:
    """Area-weighted unit vertex normals, float32, of (V, 3) or (B, V, 3) vertices; a vertex
    with no area gets `degenerate`.

    Face normals in float32 over (3, F) coordinate planes, summed onto the vertices by the
    sparse incidence matrix in float64 (in face order, as np.bincount does: the same bits), all
    bodies of a batch in one sparse product over (F, 3B) columns, so a body's normals have the
    same bits alone or in a batch. Normalised in float64: unit to ~1e-7 in float32.
    """
    vertices = np.asarray(vertices)
    single = vertices.ndim == 2
    batch = vertices[None] if single else vertices
    count = batch.shape[1]
    if incidence is None:
        incidence = corner_incidence(corners, count)
    # (3 coordinates, 3 corners, F, B): planes of every face corner, bodies last
    planes = np.take(np.ascontiguousarray(batch.transpose(2, 1, 0)), corners, axis=1)
    u, w = planes[:, 1] - planes[:, 0], planes[:, 2] - planes[:, 0]
    faces = np.stack([u[1] * w[2] - u[2] * w[1], u[2] * w[0] - u[0] * w[2],
                      u[0] * w[1] - u[1] * w[0]], axis=1)  # (F, 3, B)
    sums = incidence @ faces.reshape(len(faces), -1).astype(np.float64)  # (V, 3B)
    sums = sums.reshape(count, 3, -1)
    length = np.sqrt(sums[:, 0] * sums[:, 0] + sums[:, 1] * sums[:, 1] + sums[:, 2] * sums[:, 2])
    area = length > 1e-30
    inverse = np.divide(1.0, length, out=np.zeros_like(length), where=area)  # (V, B)
    normals = (sums * inverse[:, None]).astype(np.float32).transpose(2, 0, 1)  # (B, V, 3)
    if not area.all():
        normals[~area.T] = degenerate
    normals = np.ascontiguousarray(normals)
    return normals[0] if single else normals
