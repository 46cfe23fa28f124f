"""Rotation conversions used across the project.

Quaternions are stored scalar-first, (w, x, y, z), everywhere in this project (data sets, bundle,
API). roma works scalar-last, so every call into it goes through the two converters here.
"""

import numpy as np
import roma
import torch

from model import kernels


def wxyz_to_xyzw(q: torch.Tensor) -> torch.Tensor:
    return roma.quat_wxyz_to_xyzw(q)


def xyzw_to_wxyz(q: torch.Tensor) -> torch.Tensor:
    return roma.quat_xyzw_to_wxyz(q)


def quat_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """(..., 4) unit quaternions (w, x, y, z) -> (..., 3, 3) rotation matrices."""
    return roma.unitquat_to_rotmat(wxyz_to_xyzw(q))


def matrix_to_quat(R: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) rotation matrices -> (..., 4) unit quaternions (w, x, y, z) with w >= 0."""
    return canonical_quat(xyzw_to_wxyz(roma.rotmat_to_unitquat(R)))


def canonical_quat(q: torch.Tensor) -> torch.Tensor:
    """The representative of q and -q with a non-negative scalar part."""
    return torch.where(q[..., :1] < 0, -q, q)


def quat_mul(p: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    return xyzw_to_wxyz(roma.quat_product(wxyz_to_xyzw(p), wxyz_to_xyzw(q)))


def quat_conj(q: torch.Tensor) -> torch.Tensor:
    return q * q.new_tensor([1.0, -1.0, -1.0, -1.0])


def quat_power(q: torch.Tensor, t: float) -> torch.Tensor:
    """q^t: the same axis, t times the angle (shortest arc)."""
    rotvec = roma.unitquat_to_rotvec(wxyz_to_xyzw(q))
    return xyzw_to_wxyz(roma.rotvec_to_unitquat(rotvec * t))


def axis_angle_to_quat(rotvec: torch.Tensor) -> torch.Tensor:
    return xyzw_to_wxyz(roma.rotvec_to_unitquat(rotvec))


def quat_to_axis_angle(q: torch.Tensor) -> torch.Tensor:
    return roma.unitquat_to_rotvec(wxyz_to_xyzw(q))


def euler_to_quat(convention: str, angles_deg: torch.Tensor) -> torch.Tensor:
    """Euler angles in degrees -> quaternions. Upper-case convention = intrinsic (BVH), as roma."""
    return xyzw_to_wxyz(roma.euler_to_unitquat(convention, angles_deg, degrees=True))


def quat_to_euler_xyz_deg(q: torch.Tensor, epsilon: float = 1e-7) -> torch.Tensor:
    """Intrinsic XYZ Euler angles in degrees, (..., 3) float32; at gimbal lock the third angle
    is 0.

    roma.unitquat_to_euler("XYZ", ..., degrees=True) written out for this one convention as a
    compiled kernel (`model.kernels.euler_xyz_degrees`), quaternion by quaternion: the same
    answers as roma to within 2 float32 steps (1e-4 degrees), the same bits for a quaternion
    alone or in any batch, and 0.003 ms for a pose instead of 0.15 (torch's ops on 20 rows).
    """
    flat = np.ascontiguousarray(q.detach().cpu().reshape(-1, 4).numpy(), dtype=np.float32)
    angles = kernels.euler_xyz_degrees(flat, epsilon, np.empty((len(flat), 3), np.float32))
    return torch.from_numpy(angles).reshape(*q.shape[:-1], 3).to(q.device)


def matrix_to_6d(R: torch.Tensor) -> torch.Tensor:
    """The continuous 6D representation (Zhou et al. 2019): the first two columns, (..., 6)."""
    return R[..., :, :2].transpose(-1, -2).reshape(*R.shape[:-2], 6)


def sixd_to_matrix(x: torch.Tensor) -> torch.Tensor:
    """(..., 6) -> (..., 3, 3) rotation matrices by Gram-Schmidt; always a valid rotation."""
    return roma.special_gramschmidt(x.reshape(*x.shape[:-1], 2, 3).transpose(-1, -2))


def geodesic_deg(R1: torch.Tensor, R2: torch.Tensor) -> torch.Tensor:
    """Angle of R1^T R2 in degrees."""
    return torch.rad2deg(roma.rotmat_geodesic_distance(R1, R2))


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
    return roma.rotvec_to_rotmat(axis * angle)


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
