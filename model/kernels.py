"""Compiled CPU kernels (numba) for the per-body work of decoding and encoding bodies: enclosed
volume, vertex normals and linear-blend skinning. No HTTP, no torch.

Each kernel computes a body with one fixed sequence of float operations, whatever else is in
the batch (no library choosing its kernel by the batch's shape), so a body's bits are the same
alone or in any batch; one body's arrays stay in the cache while it is computed. They run
without the GIL. Compiled on first call and cached on disk (numba's `cache=True`: beside this
file, in the user's cache directory where this one is read-only, or in NUMBA_CACHE_DIR).

Measured on the 2-core machine, a body of the default template (13,718 vertices) at batch 64:
normals 0.22 ms against 0.9-1.4 ms for numpy's sparse product, skinning 0.25 against 0.9 ms,
volume 0.28 ms against 0.96 for torch's gather with the other measures. The PCA basis product
stays with MKL: a kernel for it took 0.74 ms a body against MKL's 0.61.
"""

import numba
import numpy as np

_jit = numba.njit(cache=True, nogil=True)


@_jit
def enclosed_volume(vertices, faces, out):
    """Volume (m^3) of closed (B, V, 3) meshes: the signed tetrahedra (origin, face) summed in
    float64 in face order; `out` is (B,)."""
    for b in range(vertices.shape[0]):
        v = vertices[b]
        total = 0.0
        for f in range(faces.shape[0]):
            i, j, k = faces[f, 0], faces[f, 1], faces[f, 2]
            x0, y0, z0 = np.float64(v[i, 0]), np.float64(v[i, 1]), np.float64(v[i, 2])
            x1, y1, z1 = np.float64(v[j, 0]), np.float64(v[j, 1]), np.float64(v[j, 2])
            x2, y2, z2 = np.float64(v[k, 0]), np.float64(v[k, 1]), np.float64(v[k, 2])
            total += x0 * (y1 * z2 - z1 * y2) + y0 * (z1 * x2 - x1 * z2) + z0 * (x1 * y2 - y1 * x2)
        out[b] = abs(total) / 6.0
    return out


@_jit
def vertex_normals(vertices, faces, degenerate, out):
    """Area-weighted unit normals of (B, V, 3) float32 meshes into (B, V, 3) float32 `out`:
    face normals in float32, summed onto their corners in float64 in face order, normalised in
    float64; a vertex without area gets `degenerate` (3,). (A vertex's few float32 terms sum
    exactly in float64, so this gives the bits of np.bincount's corner-by-corner order, and
    one pass over the faces instead of four: 0.22 against 0.30 ms a body at batch 64.)"""
    count = vertices.shape[1]
    sums = np.empty((count, 3))
    for b in range(vertices.shape[0]):
        v = vertices[b]
        sums[:] = 0.0
        for f in range(faces.shape[0]):
            i, j, k = faces[f, 0], faces[f, 1], faces[f, 2]
            ux, uy, uz = v[j, 0] - v[i, 0], v[j, 1] - v[i, 1], v[j, 2] - v[i, 2]
            wx, wy, wz = v[k, 0] - v[i, 0], v[k, 1] - v[i, 1], v[k, 2] - v[i, 2]
            nx, ny, nz = uy * wz - uz * wy, uz * wx - ux * wz, ux * wy - uy * wx
            for corner in (i, j, k):
                sums[corner, 0] += nx
                sums[corner, 1] += ny
                sums[corner, 2] += nz
        for i in range(count):
            length = np.sqrt(sums[i, 0] * sums[i, 0] + sums[i, 1] * sums[i, 1]
                             + sums[i, 2] * sums[i, 2])
            inverse = 1.0 / length if length > 1e-30 else 0.0
            for a in range(3):
                out[b, i, a] = sums[i, a] * inverse if length > 1e-30 else degenerate[a]
    return out


@_jit
def skin_points(vertices, indptr, indices, weights, affine, out):
    """Linear-blend skinning: (B, V, 3) float32 rest vertices, the (V, J) weights as CSR arrays,
    (B, J, 12) row-major (3, 4) bone transforms -> (B, V, 3) float64 `out`."""
    blend = np.empty(12)
    for b in range(vertices.shape[0]):
        for i in range(vertices.shape[1]):
            blend[:] = 0.0
            for s in range(indptr[i], indptr[i + 1]):
                w, bone = weights[s], indices[s]
                for e in range(12):
                    blend[e] += w * affine[b, bone, e]
            x, y, z = vertices[b, i, 0], vertices[b, i, 1], vertices[b, i, 2]
            for a in range(3):
                out[b, i, a] = (blend[4 * a] * x + blend[4 * a + 1] * y + blend[4 * a + 2] * z
                                + blend[4 * a + 3])
    return out
