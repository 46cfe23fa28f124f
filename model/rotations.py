"""Rotation conversions used across the project, in plain torch operations.

Quaternions are stored scalar-first, (w, x, y, z), everywhere in this project (data sets, bundle,
API). Every function works on any leading batch shape and keeps autograd (the fit and training
differentiate through them).

Written out here rather than taken from roma, which the tests still use as the reference
(tests/test_rotations.py): importing roma imports torch._dynamo, which cost every service worker
67 MB of resident memory (576 against 509 MB once the bundle was loaded) and about 2 s of
start-up for these dozen formulas (issue 16). The torch ops use only +, -, *, / and sqrt row by
row where the serving path needs them (no reductions, whose vectorised order could depend on the
batch), and serving itself takes compiled kernels for the two conversions of every decoded pose
(`_compiled`), so a pose has the same bits alone or in any batch.
"""

import numpy as np
import torch

from model import kernels

SMALL_ANGLE = 1e-4  # radians: below, the series of sin(t)/t and (1 - cos t)/t^2 (exact in float32)


def _compiled(x: torch.Tensor) -> bool:
    """Whether a conversion takes its compiled kernel (`model.kernels`): float32 on the CPU with
    no gradient to keep, as when serving. The kernels do the torch ops' float32 operations in
    their order, row by row, and agree with them to float32 rounding, not bit for bit: torch's
    vectorised float32 sqrt is off by one step in 0.6% of values, the kernels' is exact. A
    block of two poses takes 0.02 ms there against 0.3 ms in torch ops (and roma's)."""
    return (x.device.type == "cpu" and x.dtype == torch.float32
            and not (torch.is_grad_enabled() and x.requires_grad))


def compiled64(*tensors: torch.Tensor) -> bool:
    """Whether float64 math takes its compiled kernel (`model.kernels`): every tensor float64 on
    the CPU with no gradient to keep, as when the GLB encoder poses its skeletons. The kernels
    do the torch ops' operations in their order, row by row, and agree with them to float64
    rounding (torch's batched products may sum in another order)."""
    return all(x.device.type == "cpu" and x.dtype == torch.float64
               and not (torch.is_grad_enabled() and x.requires_grad) for x in tensors)


def wxyz_to_xyzw(q: torch.Tensor) -> torch.Tensor:
    return q[..., [1, 2, 3, 0]]


def xyzw_to_wxyz(q: torch.Tensor) -> torch.Tensor:
    return q[..., [3, 0, 1, 2]]


def _squared_norm(v: torch.Tensor) -> torch.Tensor:
    """(..., n) -> (...) sum of squares, component by component in a fixed order."""
    parts = v.unbind(-1)
    total = parts[0] * parts[0]
    for part in parts[1:]:
        total = total + part * part
    return total


def _safe_length(squared: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Whether a length is below SMALL_ANGLE, and the length itself where it is not (1 where
    it is): the small case takes a series in the squared length instead, and neither branch of
    the torch.where sees a 0/0 or the sqrt's infinite slope at 0, which would make the
    gradient NaN at the identity."""
    small = squared < SMALL_ANGLE * SMALL_ANGLE
    return small, torch.sqrt(torch.where(small, torch.ones_like(squared), squared))


def _norm(v: torch.Tensor) -> torch.Tensor:
    """(..., n) -> (..., 1) Euclidean norm, summed component by component in a fixed order."""
    return torch.sqrt(_squared_norm(v))[..., None]


def _dot(u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """(..., 3) x (..., 3) -> (..., 1)."""
    return (u[..., 0] * v[..., 0] + u[..., 1] * v[..., 1] + u[..., 2] * v[..., 2])[..., None]


def _cross(u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    ux, uy, uz = u.unbind(-1)
    vx, vy, vz = v.unbind(-1)
    return torch.stack([uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx], -1)


def _matrix(*entries: torch.Tensor) -> torch.Tensor:
    """Nine (...) tensors, row by row -> (..., 3, 3)."""
    return torch.stack(entries, -1).unflatten(-1, (3, 3))


def quat_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """(..., 4) unit quaternions (w, x, y, z) -> (..., 3, 3) rotation matrices; in float64
    without autograd on the CPU, a compiled kernel (`compiled64`: 0.016 against 0.25 ms for
    64 poses of 20 joints)."""
    if compiled64(q):
        flat = q.detach().reshape(-1, 4).contiguous().numpy()
        matrices = kernels.quat_to_matrix(flat, np.empty((len(flat), 3, 3)))
        return torch.from_numpy(matrices).reshape(*q.shape[:-1], 3, 3)
    w, x, y, z = q.unbind(-1)
    return _matrix(1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
                   2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
                   2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y))


def matrix_to_quat(R: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) rotation matrices -> (..., 4) unit quaternions (w, x, y, z) with w >= 0.

    Shepperd's method: of the four ways to read the quaternion off the matrix, the one that
    divides by its largest component (chosen by the largest of the trace and the diagonal).
    Without autograd, on the CPU, a compiled kernel (`_compiled`)."""
    if _compiled(R):
        flat = R.detach().reshape(-1, 3, 3).contiguous().numpy()
        quats = kernels.matrix_to_quat(flat, np.empty((len(flat), 4), np.float32))
        return torch.from_numpy(quats).reshape(*R.shape[:-2], 4)
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = R.flatten(-2).unbind(-1)
    trace = r00 + r11 + r22
    candidates = torch.stack([  # each proportional to (w, x, y, z), by 4w, 4x, 4y, 4z
        torch.stack([1 + trace, r21 - r12, r02 - r20, r10 - r01], -1),
        torch.stack([r21 - r12, 1 + r00 - r11 - r22, r01 + r10, r02 + r20], -1),
        torch.stack([r02 - r20, r01 + r10, 1 - r00 + r11 - r22, r12 + r21], -1),
        torch.stack([r10 - r01, r02 + r20, r12 + r21, 1 - r00 - r11 + r22], -1),
    ], -2)
    pivot = torch.stack([trace, r00, r11, r22], -1).argmax(-1)
    q = candidates.gather(-2, pivot[..., None, None].expand(*pivot.shape, 1, 4))[..., 0, :]
    return canonical_quat(q / _norm(q))


def canonical_quat(q: torch.Tensor) -> torch.Tensor:
    """The representative of q and -q with a non-negative scalar part."""
    return torch.where(q[..., :1] < 0, -q, q)


def quat_mul(p: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """The Hamilton product p q (rotate by q, then by p)."""
    pw, px, py, pz = p.unbind(-1)
    qw, qx, qy, qz = q.unbind(-1)
    return torch.stack([pw * qw - px * qx - py * qy - pz * qz,
                        pw * qx + px * qw + py * qz - pz * qy,
                        pw * qy - px * qz + py * qw + pz * qx,
                        pw * qz + px * qy - py * qx + pz * qw], -1)


def quat_conj(q: torch.Tensor) -> torch.Tensor:
    return q * q.new_tensor([1.0, -1.0, -1.0, -1.0])


def quat_power(q: torch.Tensor, t: float) -> torch.Tensor:
    """q^t: the same axis, t times the angle (shortest arc)."""
    return axis_angle_to_quat(quat_to_axis_angle(q) * t)


def axis_angle_to_quat(rotvec: torch.Tensor) -> torch.Tensor:
    """(..., 3) rotation vectors (axis times angle, radians) -> (..., 4) unit quaternions."""
    square = _squared_norm(rotvec)
    small, angle = _safe_length(square)
    scale = torch.where(small, 0.5 - square / 48.0, torch.sin(angle / 2) / angle)
    w = torch.where(small, 1.0 - square / 8.0, torch.cos(angle / 2))
    return torch.cat([w[..., None], rotvec * scale[..., None]], -1)


def quat_to_axis_angle(q: torch.Tensor) -> torch.Tensor:
    """(..., 4) unit quaternions -> (..., 3) rotation vectors of the shortest arc (angle in
    [0, pi])."""
    q = canonical_quat(q)
    w, v = q[..., 0], q[..., 1:]
    small, sine = _safe_length(_squared_norm(v))  # sin(angle / 2)
    # angle / sin(angle / 2) = 2 atan2(s, w) / s, which tends to 2 / w as s -> 0
    scale = torch.where(small, 2.0 / w.clamp_min(SMALL_ANGLE), 2.0 * torch.atan2(sine, w) / sine)
    return v * scale[..., None]


def axis_angle_to_matrix(rotvec: torch.Tensor) -> torch.Tensor:
    """(..., 3) rotation vectors -> (..., 3, 3) rotation matrices (Rodrigues' formula,
    R = I + a K + b K^2 with K the cross-product matrix of the rotation vector)."""
    square = _squared_norm(rotvec)
    small, angle = _safe_length(square)
    a = torch.where(small, 1.0 - square / 6.0, torch.sin(angle) / angle)
    b = torch.where(small, 0.5 - square / 24.0, (1.0 - torch.cos(angle)) / (angle * angle))
    x, y, z = rotvec.unbind(-1)
    diagonal = 1.0 - b * square  # K^2 = r r^T - |r|^2 I
    return _matrix(diagonal + b * x * x, b * x * y - a * z, b * x * z + a * y,
                   b * x * y + a * z, diagonal + b * y * y, b * y * z - a * x,
                   b * x * z - a * y, b * y * z + a * x, diagonal + b * z * z)


def matrix_to_axis_angle(R: torch.Tensor) -> torch.Tensor:
    return quat_to_axis_angle(matrix_to_quat(R))


AXES = {"X": 0, "Y": 1, "Z": 2}


def euler_to_quat(convention: str, angles_deg: torch.Tensor) -> torch.Tensor:
    """Euler angles in degrees (..., D) about the D axes of `convention` -> quaternions.
    Upper case: intrinsic (each turn about the axes as already turned, as BVH and roma read
    "XYZ"); lower case: extrinsic (fixed axes)."""
    if not (convention.isupper() or convention.islower()) or set(convention.upper()) - set(AXES):
        raise ValueError(f"an Euler convention is X, Y and Z letters all of one case, "
                         f"got {convention!r}")
    if angles_deg.shape[-1] != len(convention):
        raise ValueError(f"{len(convention)} angles expected for {convention!r}, "
                         f"got {angles_deg.shape[-1]}")
    half = torch.deg2rad(angles_deg) / 2
    turns = []
    for axis, angle in zip(convention.upper(), half.unbind(-1), strict=True):
        parts = [torch.cos(angle)] + [torch.zeros_like(angle)] * 3
        parts[1 + AXES[axis]] = torch.sin(angle)
        turns.append(torch.stack(parts, -1))
    if convention.islower():  # fixed axes: the first turn is the innermost
        turns.reverse()
    q = turns[0]
    for turn in turns[1:]:
        q = quat_mul(q, turn)
    return q / _norm(q)


def quat_to_euler_xyz_deg(q: torch.Tensor, epsilon: float = 1e-7) -> torch.Tensor:
    """Intrinsic XYZ Euler angles in degrees, (..., 3) float32; at gimbal lock the third angle
    is 0.

    A compiled kernel (`model.kernels.euler_xyz_degrees`), quaternion by quaternion: the same
    answers as roma.unitquat_to_euler("XYZ", ..., degrees=True) to within 2 float32 steps (1e-4
    degrees), the same bits for a quaternion alone or in any batch, and 0.003 ms for a pose
    instead of 0.15 (torch's ops on 20 rows).
    """
    flat = np.ascontiguousarray(q.detach().cpu().reshape(-1, 4).numpy(), dtype=np.float32)
    angles = kernels.euler_xyz_degrees(flat, epsilon, np.empty((len(flat), 3), np.float32))
    return torch.from_numpy(angles).reshape(*q.shape[:-1], 3).to(q.device)


def matrix_to_6d(R: torch.Tensor) -> torch.Tensor:
    """The continuous 6D representation (Zhou et al. 2019): the first two columns, (..., 6)."""
    return R[..., :, :2].transpose(-1, -2).reshape(*R.shape[:-2], 6)


def sixd_to_matrix(x: torch.Tensor) -> torch.Tensor:
    """(..., 6) -> (..., 3, 3) rotation matrices by Gram-Schmidt; always a valid rotation. The
    columns are the first three numbers normalised, the last three made orthogonal to them and
    normalised, and their cross product. Without autograd, on the CPU, a compiled kernel
    (`_compiled`)."""
    if _compiled(x):
        flat = x.detach().reshape(-1, 6).contiguous().numpy()
        matrices = kernels.sixd_to_matrix(flat, np.empty((len(flat), 3, 3), np.float32))
        return torch.from_numpy(matrices).reshape(*x.shape[:-1], 3, 3)
    first = x[..., :3] / _norm(x[..., :3])
    second = x[..., 3:] - _dot(first, x[..., 3:]) * first
    second = second / _norm(second)
    return torch.stack([first, second, _cross(first, second)], -1)


def geodesic_deg(R1: torch.Tensor, R2: torch.Tensor) -> torch.Tensor:
    """Angle of R1^T R2 in degrees, from its cosine and sine together (an arccos alone loses
    precision near 0 and 180 degrees)."""
    M = R1.transpose(-1, -2) @ R2
    cosine = M[..., 0, 0] + M[..., 1, 1] + M[..., 2, 2] - 1.0  # 2 cos
    sine = _norm(torch.stack([M[..., 2, 1] - M[..., 1, 2], M[..., 0, 2] - M[..., 2, 0],
                              M[..., 1, 0] - M[..., 0, 1]], -1))[..., 0]  # 2 sin
    return torch.rad2deg(torch.atan2(sine, cosine))


def rotation_between(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """The smallest rotation (..., 3, 3) taking direction a onto direction b."""
    a = a / a.norm(dim=-1, keepdim=True)
    b = b / b.norm(dim=-1, keepdim=True)
    axis = torch.linalg.cross(a, b)
    sin = axis.norm(dim=-1, keepdim=True)
    cos = (a * b).sum(-1, keepdim=True)
    angle = torch.atan2(sin, cos)
    # Opposite directions: any axis perpendicular to a will do.
    fallback = torch.linalg.cross(a, torch.where(a[..., :1].abs() < 0.9, a.new_tensor([1.0, 0, 0]),
                                                 a.new_tensor([0, 1.0, 0])))
    axis = torch.where(sin > 1e-8, axis, fallback)
    axis = axis / axis.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    return axis_angle_to_matrix(axis * angle)


def remove_heading(q: torch.Tensor) -> torch.Tensor:
    """Split q = heading * tilt, heading a rotation about the vertical (Z) axis; return the tilt.

    The heading is the normalised (w, 0, 0, z) part of q (swing-twist decomposition); when q is a
    half turn about a horizontal axis the heading is undefined and taken as the identity.
    """
    twist = torch.zeros_like(q)
    twist[..., 0] = q[..., 0]
    twist[..., 3] = q[..., 3]
    norm = twist.norm(dim=-1, keepdim=True)
    identity = torch.zeros_like(q)
    identity[..., 0] = 1.0
    twist = torch.where(norm > 1e-6, twist / norm.clamp_min(1e-12), identity)
    return canonical_quat(quat_mul(quat_conj(twist), q))


def heading_matrices(angle: torch.Tensor) -> torch.Tensor:
    """(...,) angles about +Z -> (..., 3, 3) rotations."""
    c, s = torch.cos(angle), torch.sin(angle)
    zero, one = torch.zeros_like(angle), torch.ones_like(angle)
    return torch.stack([c, -s, zero, s, c, zero, zero, zero, one], -1).unflatten(-1, (3, 3))


def right_jacobian(rotvec: torch.Tensor) -> torch.Tensor:
    """(..., 3) rotation vectors -> (..., 3, 3) right Jacobians of the exponential map:
    exp(r + e) = exp(r) exp(J e) to first order."""
    theta = rotvec.norm(dim=-1, keepdim=True)[..., None].clamp_min(1e-8)
    zero = torch.zeros_like(rotvec[..., 0])
    skew = torch.stack([zero, -rotvec[..., 2], rotvec[..., 1], rotvec[..., 2], zero,
                        -rotvec[..., 0], -rotvec[..., 1], rotvec[..., 0], zero],
                       -1).unflatten(-1, (3, 3))
    small = theta < 1e-4
    a = torch.where(small, 0.5, (1 - torch.cos(theta)) / theta ** 2)
    b = torch.where(small, 1.0 / 6.0, (theta - torch.sin(theta)) / theta ** 3)
    return torch.eye(3) - a * skew + b * skew @ skew
