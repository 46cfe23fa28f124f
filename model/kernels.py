"""Compiled CPU kernels (numba) for the per-body work of decoding and encoding bodies: enclosed
volume, vertex normals, linear-blend skinning and the posed footprints of a GLB's layout, the glTF
axis swap and the bounds of its positions, and per pose the plausibility check of samples, the
decoded rotations (6D to matrix to quaternion), the Euler angles of pose JSON and, for a GLB's
skeletons, their forward kinematics in float64 and the JSON text of their nodes. No HTTP, no
torch.

Each kernel computes a body with one fixed sequence of float operations, whatever else is in
the batch (no library choosing its kernel by the batch's shape), so a body's bits are the same
alone or in any batch; one body's arrays stay in the cache while it is computed. They run
without the GIL. Compiled on first call and cached on disk (numba's `cache=True`: beside this
file, in the user's cache directory where this one is read-only, or in NUMBA_CACHE_DIR).

Measured on the 2-core machine, a body of the default template (13,718 vertices) at batch 64:
normals 0.22 ms against 0.9-1.4 ms for numpy's sparse product, skinning 0.25 against 0.9 ms,
volume 0.28 ms against 0.96 for torch's gather with the other measures. The pose check: 0.012 ms
for one pose against 0.81 for the torch version it replaced, 0.003 against 0.034 a pose at
batch 64, with the same answers on 20,000 sampled poses. The PCA basis product stays with MKL
(in fixed blocks, `model.humans.BASIS_ROWS`): kernels for it took 0.74 ms a body against MKL's
0.61, and a blocked one 0.40 against MKL's 0.29 at batch 64.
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
def vertex_normals(vertices, faces, rows, degenerate, out):
    """Area-weighted unit normals of (B, V, 3) float32 meshes into (B, N, 3) float32 `out`, row
    n the normal of vertex `rows[n]` (N, a vertex may be written to several rows): face normals
    in float32, summed onto their corners in float64 in face order, normalised in float64; a
    vertex without area gets `degenerate` (3,). (A vertex's few float32 terms sum exactly in
    float64, so this gives the bits of np.bincount's corner-by-corner order, and one pass over
    the faces instead of four: 0.22 against 0.30 ms a body at batch 64.)"""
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
        for n in range(rows.shape[0]):
            i = rows[n]
            length = np.sqrt(sums[i, 0] * sums[i, 0] + sums[i, 1] * sums[i, 1]
                             + sums[i, 2] * sums[i, 2])
            inverse = 1.0 / length if length > 1e-30 else 0.0
            for a in range(3):
                out[b, n, a] = sums[i, a] * inverse if length > 1e-30 else degenerate[a]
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


@_jit
def _rotation_vector(r, out):
    """(3, 3) rotation matrix -> its rotation vector (axis times angle, angle in [0, pi]) in
    float64 `out` (3,), through the quaternion with w >= 0 (Shepperd's choice of pivot)."""
    trace = r[0, 0] + r[1, 1] + r[2, 2]
    if trace >= r[0, 0] and trace >= r[1, 1] and trace >= r[2, 2]:
        s = 2.0 * np.sqrt(max(1.0 + trace, 0.0))
        w, x = 0.25 * s, (r[2, 1] - r[1, 2]) / s
        y, z = (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s
    elif r[0, 0] >= r[1, 1] and r[0, 0] >= r[2, 2]:
        s = 2.0 * np.sqrt(max(1.0 + r[0, 0] - r[1, 1] - r[2, 2], 0.0))
        w, x = (r[2, 1] - r[1, 2]) / s, 0.25 * s
        y, z = (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s
    elif r[1, 1] >= r[2, 2]:
        s = 2.0 * np.sqrt(max(1.0 - r[0, 0] + r[1, 1] - r[2, 2], 0.0))
        w, x = (r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s
        y, z = 0.25 * s, (r[1, 2] + r[2, 1]) / s
    else:
        s = 2.0 * np.sqrt(max(1.0 - r[0, 0] - r[1, 1] + r[2, 2], 0.0))
        w, x = (r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s
        y, z = (r[1, 2] + r[2, 1]) / s, 0.25 * s
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    sine = np.sqrt(x * x + y * y + z * z)
    if sine < 1e-12:  # near the identity: angle / sine -> 2
        scale = 2.0
    else:
        scale = 2.0 * np.arctan2(sine, w) / sine
    out[0], out[1], out[2] = x * scale, y * scale, z * scale


@_jit
def _segment_distance(s, i, j) -> float:
    """Shortest distance between segments i and j of (K, 2, 3) `s` (start, stop), as
    `model.realism.segment_distances`."""
    a = b = c = e = f = 0.0
    for k in range(3):
        d1, d2, r = s[i, 1, k] - s[i, 0, k], s[j, 1, k] - s[j, 0, k], s[i, 0, k] - s[j, 0, k]
        a, e, b, c, f = a + d1 * d1, e + d2 * d2, b + d1 * d2, c + d1 * r, f + d2 * r
    u = min(max((b * f - c * e) / max(a * e - b * b, 1e-12), 0.0), 1.0)
    t = min(max((b * u + f) / max(e, 1e-12), 0.0), 1.0)
    u = min(max((b * t - c) / max(a, 1e-12), 0.0), 1.0)
    squared = 0.0
    for k in range(3):
        on_i = s[i, 0, k] + (s[i, 1, k] - s[i, 0, k]) * u
        on_j = s[j, 0, k] + (s[j, 1, k] - s[j, 0, k]) * t
        squared += (on_i - on_j) * (on_i - on_j)
    return np.sqrt(squared)


@_jit
def _rotate(r, x, out):
    """out = r @ x for a (3, 3) r and (3,) x."""
    for a in range(3):
        out[a] = r[a, 0] * x[0] + r[a, 1] * x[1] + r[a, 2] * x[2]


@_jit
def pose_checks(rotations, low, high, parents, joint_offsets, root_head, end_owner,
                end_offsets, starts, stops, pairs, contact, beyond, penetrating):
    """The plausibility check of (B, C, 3, 3) local joint rotations, pose by pose in float64
    (`model.plausibility.PlausibilityCheck` holds the skeleton's arrays): `beyond` (B,) where a
    joint's rotation vector leaves [low, high] (C, 3); `penetrating` (B,) where two capsules of
    `pairs` (P, 2) come closer than `contact` (P,). A capsule runs between the means of two
    posed capsule-end points (`starts`, `stops`: (K, 2) end indices); an end point moves
    rigidly with its owning joint."""
    joints, ends = rotations.shape[1], end_owner.shape[0]
    local = np.empty((3, 3))
    world = np.empty((joints, 3, 3))
    heads = np.empty((joints, 3))
    rotvec, step = np.empty(3), np.empty(3)
    points = np.empty((ends, 3))
    segments = np.empty((starts.shape[0], 2, 3))
    for b in range(rotations.shape[0]):
        outside = False
        for c in range(joints):
            for a in range(3):
                for d in range(3):
                    local[a, d] = rotations[b, c, a, d]
            _rotation_vector(local, rotvec)
            for a in range(3):
                outside |= rotvec[a] < low[c, a] or rotvec[a] > high[c, a]
            p = parents[c]
            if p < 0:
                world[c] = local
                heads[c] = root_head
                continue
            for a in range(3):
                for d in range(3):
                    world[c, a, d] = (world[p, a, 0] * local[0, d] + world[p, a, 1] * local[1, d]
                                      + world[p, a, 2] * local[2, d])
            _rotate(world[p], joint_offsets[c], step)
            for a in range(3):
                heads[c, a] = heads[p, a] + step[a]
        beyond[b] = outside
        for u in range(ends):
            owner = end_owner[u]
            _rotate(world[owner], end_offsets[u], step)
            for a in range(3):
                points[u, a] = step[a] + heads[owner, a]
        for k in range(starts.shape[0]):
            for a in range(3):
                segments[k, 0, a] = 0.5 * (points[starts[k, 0], a] + points[starts[k, 1], a])
                segments[k, 1, a] = 0.5 * (points[stops[k, 0], a] + points[stops[k, 1], a])
        touching = False
        for q in range(pairs.shape[0]):
            if _segment_distance(segments, pairs[q, 0], pairs[q, 1]) < contact[q]:
                touching = True
                break
        penetrating[b] = touching


_PI = np.float32(np.pi)
_HALF_PI = np.float32(np.pi / 2)
_TWO_PI = np.float32(2 * np.pi)
_DEGREES = np.float32(180 / np.pi)


@_jit
def _wrapped_degrees(angle):
    if angle < -_PI:
        angle += _TWO_PI
    elif angle > _PI:
        angle -= _TWO_PI
    return angle * _DEGREES


@_jit
def euler_xyz_degrees(quats, epsilon, out):
    """Intrinsic XYZ Euler angles in degrees of (N, 4) float32 unit quaternions (w, x, y, z)
    into (N, 3) float32 `out`, in float32 as `model.rotations.quat_to_euler_xyz_deg`; at gimbal
    lock the third angle is 0. Quaternion by quaternion, so a pose's angles do not depend on
    what it is computed with."""
    eps = np.float32(epsilon)
    for n in range(quats.shape[0]):
        w, x, y, z = quats[n, 0], quats[n, 1], quats[n, 2], quats[n, 3]
        a, b, c, d = w - y, z - x, y + w, -x - z
        second = np.float32(2) * np.arctan2(np.hypot(c, d), np.hypot(a, b))
        at_zero = abs(second) <= eps
        at_pi = abs(second - _PI) <= eps
        half_sum, half_diff = np.arctan2(b, a), np.arctan2(d, c)
        third = np.float32(0) if at_zero or at_pi else half_sum - half_diff
        if at_pi:
            first = -(np.float32(2) * half_diff)
        elif at_zero:
            first = -(np.float32(2) * half_sum)
        else:
            first = -(half_sum + half_diff)
        out[n, 0] = _wrapped_degrees(first)
        out[n, 1] = _wrapped_degrees(second - _HALF_PI)
        out[n, 2] = _wrapped_degrees(third)
    return out


@_jit
def gltf_axes(points, out):
    """(N, 3) Anny-axes points (Z up) into (N, 3) float32 `out` in glTF axes (Y up):
    (x, y, z) -> (x, z, -y), in one pass (numpy's three strided column copies took 3x longer)."""
    for i in range(points.shape[0]):
        out[i, 0] = points[i, 0]
        out[i, 1] = points[i, 2]
        out[i, 2] = -points[i, 1]
    return out


@_jit
def gltf_axes_rows(points, rows, out):
    """The `rows` (U,) of (V, 3) Anny-axes points into (U, 3) float32 `out` in glTF axes, as
    `gltf_axes`, in one pass; False if a value of `out` is not finite."""
    finite = True
    for i in range(rows.shape[0]):
        r = rows[i]
        out[i, 0] = points[r, 0]
        out[i, 1] = points[r, 2]
        out[i, 2] = -points[r, 1]
        finite &= np.isfinite(out[i, 0]) & np.isfinite(out[i, 1]) & np.isfinite(out[i, 2])
    return finite


@_jit
def bounds(points, low, high):
    """Per body of (B, N, 3) points, the smallest and largest of each coordinate into (B, 3)
    `low` and `high`, in one pass (numpy reduces axis 1 fast only over a transposed copy, whose
    fresh pages cost more than the reduction on a trimmed heap)."""
    for b in range(points.shape[0]):
        p = points[b]
        x_low = x_high = p[0, 0]
        y_low = y_high = p[0, 1]
        z_low = z_high = p[0, 2]
        for i in range(1, p.shape[0]):
            x, y, z = p[i, 0], p[i, 1], p[i, 2]
            x_low, x_high = min(x_low, x), max(x_high, x)
            y_low, y_high = min(y_low, y), max(y_high, y)
            z_low, z_high = min(z_low, z), max(z_high, z)
        low[b, 0], low[b, 1], low[b, 2] = x_low, y_low, z_low
        high[b, 0], high[b, 1], high[b, 2] = x_high, y_high, z_high
    return low, high


@_jit
def posed_footprints(vertices, indptr, indices, weights, affine, footprints, lowest, unsure):
    """The footprints [x_min, x_max, z_min, z_max] (B, 4) and lowest y (B,) of the bodies that
    `skin_points` poses (same arguments), without writing the posed vertices: a vertex's 12
    blended numbers in scalars and its posed coordinates in the float operations of
    `skin_points` (so each has its bits), folded into the bounds as they come, body by body.
    `unsure` (B,) marks a body with a NaN coordinate, which the fold drops, or a bound of zero,
    whose sign numpy's reduction order would decide (a posed zero is +0: it ends with `+ blend`,
    which starts at +0, so never -0; marked all the same): the caller poses such a body with
    `skin_points` and reduces it with numpy. Unsigned indices spare the checks for negative ones
    (0.248 against 0.266 ms a body at batch 64). Timings: `service.gltf.posing.posed_footprints`."""
    twelve = np.uint64(12)
    for b in range(vertices.shape[0]):
        a = affine[b].ravel()
        x_low = y_low = z_low = np.inf
        x_high = z_high = -np.inf
        nan = False
        for i in range(vertices.shape[1]):
            b0 = b1 = b2 = b3 = b4 = b5 = b6 = b7 = b8 = b9 = b10 = b11 = 0.0
            for s in range(np.uint64(indptr[i]), np.uint64(indptr[i + 1])):
                w, row = weights[s], twelve * np.uint64(indices[s])
                b0 += w * a[row]
                b1 += w * a[row + 1]
                b2 += w * a[row + 2]
                b3 += w * a[row + 3]
                b4 += w * a[row + 4]
                b5 += w * a[row + 5]
                b6 += w * a[row + 6]
                b7 += w * a[row + 7]
                b8 += w * a[row + 8]
                b9 += w * a[row + 9]
                b10 += w * a[row + 10]
                b11 += w * a[row + 11]
            x, y, z = vertices[b, i, 0], vertices[b, i, 1], vertices[b, i, 2]
            px = b0 * x + b1 * y + b2 * z + b3
            py = b4 * x + b5 * y + b6 * z + b7
            pz = b8 * x + b9 * y + b10 * z + b11
            nan |= np.isnan(px) | np.isnan(py) | np.isnan(pz)
            x_low, x_high = min(x_low, px), max(x_high, px)
            y_low = min(y_low, py)
            z_low, z_high = min(z_low, pz), max(z_high, pz)
        footprints[b, 0], footprints[b, 1] = x_low, x_high
        footprints[b, 2], footprints[b, 3] = z_low, z_high
        lowest[b] = y_low
        unsure[b] = (nan or x_low == 0.0 or x_high == 0.0 or z_low == 0.0 or z_high == 0.0
                     or y_low == 0.0)
    return unsure


@_jit
def sixd_to_matrix(x, out):
    """(N, 6) float32 6D rotations -> (N, 3, 3) float32 matrices `out` by Gram-Schmidt, in the
    float32 operations of `model.rotations.sixd_to_matrix`'s torch ops, one after the other,
    for inference, where no gradient is needed (the same answers to float32 rounding: torch's
    vectorised sqrt is not correctly rounded, this one is)."""
    for n in range(x.shape[0]):
        a0, a1, a2, b0, b1, b2 = x[n, 0], x[n, 1], x[n, 2], x[n, 3], x[n, 4], x[n, 5]
        length = np.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
        e0, e1, e2 = a0 / length, a1 / length, a2 / length
        dot = e0 * b0 + e1 * b1 + e2 * b2
        s0, s1, s2 = b0 - dot * e0, b1 - dot * e1, b2 - dot * e2
        length = np.sqrt(s0 * s0 + s1 * s1 + s2 * s2)
        f0, f1, f2 = s0 / length, s1 / length, s2 / length
        out[n, 0, 0], out[n, 1, 0], out[n, 2, 0] = e0, e1, e2
        out[n, 0, 1], out[n, 1, 1], out[n, 2, 1] = f0, f1, f2
        out[n, 0, 2] = e1 * f2 - e2 * f1
        out[n, 1, 2] = e2 * f0 - e0 * f2
        out[n, 2, 2] = e0 * f1 - e1 * f0
    return out


@_jit
def matrix_to_quat(matrices, out):
    """(N, 3, 3) float32 rotation matrices -> (N, 4) float32 unit quaternions (w, x, y, z),
    w >= 0, `out`: Shepperd's method in the float32 operations of `model.rotations.
    matrix_to_quat`'s torch ops, for inference."""
    one = np.float32(1.0)
    q = np.empty(4, np.float32)
    for n in range(matrices.shape[0]):
        m = matrices[n]
        r00, r01, r02 = m[0, 0], m[0, 1], m[0, 2]
        r10, r11, r12 = m[1, 0], m[1, 1], m[1, 2]
        r20, r21, r22 = m[2, 0], m[2, 1], m[2, 2]
        trace = r00 + r11 + r22
        pivot, largest = 0, trace  # the first of the largest, as torch.argmax
        if r00 > largest:
            pivot, largest = 1, r00
        if r11 > largest:
            pivot, largest = 2, r11
        if r22 > largest:
            pivot = 3
        if pivot == 0:
            q[0], q[1], q[2], q[3] = one + trace, r21 - r12, r02 - r20, r10 - r01
        elif pivot == 1:
            q[0], q[1], q[2], q[3] = r21 - r12, one + r00 - r11 - r22, r01 + r10, r02 + r20
        elif pivot == 2:
            q[0], q[1], q[2], q[3] = r02 - r20, r01 + r10, one - r00 + r11 - r22, r12 + r21
        else:
            q[0], q[1], q[2], q[3] = r10 - r01, r02 + r20, r12 + r21, one - r00 - r11 + r22
        length = np.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
        sign = -one if q[0] / length < 0 else one
        for k in range(4):
            out[n, k] = sign * (q[k] / length)
    return out


@_jit
def canonical_transforms(heads, rotations, parents, world, shift):
    """The forward kinematics of `model.rig.canonical_transforms` in its order of operations,
    body by body: (B, C, 3) rest heads, (B, C, 3, 3) local rotations and the (C,) canonical
    parents (-1 for the root, parents first) -> world rotations `world` (B, C, 3, 3) and
    shifts `shift` (B, C, 3)."""
    posed = np.empty((parents.shape[0], 3))
    for b in range(heads.shape[0]):
        h, r, w = heads[b], rotations[b], world[b]
        for c in range(parents.shape[0]):
            p = parents[c]
            if p < 0:
                w[c] = r[c]
                posed[c] = h[c]
                continue
            for i in range(3):
                for j in range(3):
                    w[c, i, j] = (w[p, i, 0] * r[c, 0, j] + w[p, i, 1] * r[c, 1, j]
                                  + w[p, i, 2] * r[c, 2, j])
                posed[c, i] = posed[p, i] + (w[p, i, 0] * (h[c, 0] - h[p, 0])
                                             + w[p, i, 1] * (h[c, 1] - h[p, 1])
                                             + w[p, i, 2] * (h[c, 2] - h[p, 2]))
        for c in range(parents.shape[0]):
            for i in range(3):
                shift[b, c, i] = posed[c, i] - (w[c, i, 0] * h[c, 0] + w[c, i, 1] * h[c, 1]
                                                + w[c, i, 2] * h[c, 2])
    return world, shift


@_jit
def quat_to_matrix(q, out):
    """(N, 4) float64 unit quaternions (w, x, y, z) -> (N, 3, 3) rotation matrices `out`, in
    the operations of `model.rotations.quat_to_matrix`."""
    for n in range(q.shape[0]):
        w, x, y, z = q[n, 0], q[n, 1], q[n, 2], q[n, 3]
        out[n, 0, 0] = 1 - 2 * (y * y + z * z)
        out[n, 0, 1] = 2 * (x * y - w * z)
        out[n, 0, 2] = 2 * (x * z + w * y)
        out[n, 1, 0] = 2 * (x * y + w * z)
        out[n, 1, 1] = 1 - 2 * (x * x + z * z)
        out[n, 1, 2] = 2 * (y * z - w * x)
        out[n, 2, 0] = 2 * (x * z - w * y)
        out[n, 2, 1] = 2 * (y * z + w * x)
        out[n, 2, 2] = 1 - 2 * (x * x + y * y)
    return out


JSON_DECIMALS = 8  # the places of `json_template`'s numbers
_JSON_UNIT = np.uint64(10**JSON_DECIMALS)
_TEN, _ZERO = np.uint64(10), np.uint64(48)  # unsigned: numba then divides by a multiplication


@_jit
def json_template(text, ends, gaps, widths, rows, out, at):
    """A JSON text filled in: the constant pieces of uint8 `text` (piece k ends at `ends[k]`),
    after piece k the first `widths[k]` numbers of `rows[gaps[k]]`, comma-separated in fixed
    decimals (`_fixed_decimal`), written into uint8 `out` from position `at`; returns the
    position after the last piece. The numbers must be below 1e9 in magnitude."""
    start = 0
    for k in range(gaps.shape[0]):
        out[at:at + ends[k] - start] = text[start:ends[k]]
        at += ends[k] - start
        start = ends[k]
        row = rows[gaps[k]]
        for w in range(widths[k]):
            if w:
                out[at] = 44  # ,
                at += 1
            at = _fixed_decimal(row[w], out, at)
    end = ends[gaps.shape[0]]
    out[at:at + end - start] = text[start:end]
    return at + end - start


@_jit
def _fixed_decimal(x, out, at):
    """`x` rounded to `JSON_DECIMALS` places as a JSON number into `out` at `at`: sign, whole
    digits, and a fraction without trailing zeros, if any (-1e-10 -> 0, 0.25, -12.5); returns
    the position after it."""
    scaled = np.rint(x * 10.0**JSON_DECIMALS)
    if scaled < 0:
        out[at] = 45  # -
        at += 1
        scaled = -scaled
    n = np.uint64(scaled)
    whole = n // _JSON_UNIT
    fraction = n - whole * _JSON_UNIT
    digits, rest = 1, whole // _TEN
    while rest:
        rest //= _TEN
        digits += 1
    for d in range(digits - 1, -1, -1):
        out[at + d] = _ZERO + whole % _TEN
        whole //= _TEN
    at += digits
    if fraction:
        out[at] = 46  # .
        for d in range(JSON_DECIMALS, 0, -1):
            out[at + d] = _ZERO + fraction % _TEN
            fraction //= _TEN
        at += JSON_DECIMALS + 1
        while out[at - 1] == 48:  # trailing zeros
            at -= 1
    return at
