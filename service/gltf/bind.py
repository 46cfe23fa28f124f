"""The bind pose and the bone frames of a rigged file (`GlbOptions.bind`, `bone_axes`).

Anny's rest pose, the `a` bind, has the arms 48 degrees below horizontal and bones whose frames
are the world's. `t_bind` poses the rest body into the T-pose (`model.rig.t_pose`) and re-expresses
each body's pose against it, so that the file's skeleton shows the same world-space pose over a
T-posed mesh. `limb_frames` gives each bone a frame whose +Y runs along the limb; `limb_nodes`
turns world-aligned node rotations and translations into those frames, with inverse bind
matrices to match. Posed bones (the skin's joint matrices) do not change under either: only the
frames they are written in.
"""

import numpy as np
import scipy.sparse
import torch

from model.rig import canonical_transforms, t_pose
from model.rotations import matrix_to_quat
from service.gltf.posing import bone_transforms, quat_matrices, skin_vertices
from service.gltf.template import GlbTemplate

FORWARD, UP = np.array([0.0, 0.0, 1.0]), np.array([0.0, 1.0, 0.0])  # glTF's +Z and +Y


def t_bind(template: GlbTemplate, weights: scipy.sparse.csr_matrix, rest: np.ndarray,
           heads: np.ndarray, rotations: np.ndarray
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Re-bind glTF-axes bodies to the T-pose: (B, U, 3) rest vertices skinned by the (U, J)
    `weights`, (B, J, 3) rest heads and (B, C, 3, 3) canonical local rotations of their poses ->
    the T-posed vertices (float32), the T-posed heads and the rotations of the same world pose
    relative to the T-pose. A joint whose pose turns it by W (world) and the T-pose by T is turned
    by W T^-1 from the T-pose; locally, by its parent's (W T^-1)^-1 times its own."""
    canonical = template.canonical_bones
    t_local = t_pose(torch.from_numpy(heads[:, canonical])).numpy()
    t_affine = bone_transforms(template, heads, t_local)
    t_rest = skin_vertices(weights, rest, t_affine, np.empty(rest.shape)).astype(np.float32)
    t_matrices = t_affine.reshape(*heads.shape[:2], 3, 4)
    t_heads = np.einsum("bjik,bjk->bji", t_matrices[..., :3], heads) + t_matrices[..., 3]
    t_world = t_matrices[:, canonical, :, :3]
    world, _ = canonical_transforms(torch.from_numpy(heads[:, canonical]),
                                    torch.from_numpy(np.ascontiguousarray(rotations)),
                                    template.canonical_parent)
    turn = world.numpy() @ t_world.transpose(0, 1, 3, 2)  # (B, C, 3, 3) world turns from T
    parents = np.array(template.canonical_parent)
    parent_turn = np.where((parents < 0)[None, :, None, None], np.eye(3),
                           turn[:, np.maximum(parents, 0)])
    return t_rest, t_heads, parent_turn.transpose(0, 1, 3, 2) @ turn


def limb_frames(heads: np.ndarray, parents: np.ndarray, children: list[list[int]]) -> np.ndarray:
    """(B, n, 3, 3) bind frames of a skeleton's bones, columns their X, Y and Z axes in the
    world, from (B, n, 3) bind heads. +Y runs from a bone's head to its child's, or to the mean
    of its children's heads; a leaf, or a bone whose children sit on its head, takes its
    parent's +Y. +Z is the body's forward made orthogonal to +Y (its up where the bone points
    within 26 degrees of forward, as a foot does), X = Y x Z."""
    count = len(parents)
    mean_child = np.zeros((count, count))
    for j, kids in enumerate(children):
        mean_child[j, kids] = 1.0 / len(kids) if kids else 0.0
    along = np.einsum("jc,bci->bji", mean_child, heads) - heads
    length = np.linalg.norm(along, axis=-1, keepdims=True)
    bad = (length[..., 0] < 1e-6) | ~mean_child.any(1)[None]
    y = np.where(bad[..., None], 0.0, along / np.maximum(length, 1e-12))
    root = int(np.flatnonzero(parents < 0)[0])
    y[:, root] = np.where(bad[:, root, None], UP, y[:, root])
    bad[:, root] = False
    while bad.any():  # parents first: each pass fills the bones whose parent is known
        from_parent = y[:, np.maximum(parents, 0)]
        ready = bad & ~bad[:, np.maximum(parents, 0)]
        y = np.where(ready[..., None], from_parent, y)
        bad &= ~ready
    reference = np.where((np.abs(y @ FORWARD) > 0.9)[..., None], UP, FORWARD)
    z = reference - (reference * y).sum(-1, keepdims=True) * y
    z /= np.linalg.norm(z, axis=-1, keepdims=True)
    return np.stack([np.cross(y, z), y, z], axis=-1)


def limb_nodes(frames: np.ndarray, heads: np.ndarray, quats: np.ndarray, parents: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
    """Node translations (B, n, 3) and rotations (B, n, 4, x y z w) of bones with bind `frames`
    (B, n, 3, 3) at bind `heads` (B, n, 3), whose world-aligned local rotations are `quats`
    (B, n, 4, x y z w): a bone's node turns by its parent frame's inverse, its world-aligned
    rotation and its own frame (F_p^-1 Q F); the root's by Q F, placed at its head."""
    root = parents < 0
    parent_frames = frames[:, np.maximum(parents, 0)]
    parent_frames[:, root] = np.eye(3)
    inverse_parent = parent_frames.transpose(0, 1, 3, 2)
    local = inverse_parent @ quat_matrices(quats.reshape(-1, 4)).reshape(frames.shape) @ frames
    offsets = heads - heads[:, np.maximum(parents, 0)]
    offsets[:, root] = heads[:, root]
    translations = np.einsum("bjik,bjk->bji", inverse_parent, offsets)
    return translations, gltf_quats(local)


def gltf_quats(matrices: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 4) glTF (x, y, z, w) quaternions, w >= 0."""
    wxyz = matrix_to_quat(torch.from_numpy(np.ascontiguousarray(matrices))).numpy()
    return wxyz.astype(np.float64)[..., [1, 2, 3, 0]]


def inverse_bind_matrices(heads: np.ndarray, frames: np.ndarray | None) -> np.ndarray:
    """(..., n, 4, 4) inverse bind matrices of bones at bind `heads` (..., n, 3) with bind
    `frames` (..., n, 3, 3; None: the world's axes): the inverse of [F | h], [F^T | -F^T h]."""
    inverse = np.broadcast_to(np.eye(4), (*heads.shape[:-1], 4, 4)).copy()
    if frames is None:
        inverse[..., :3, 3] = -heads
        return inverse
    inverse[..., :3, :3] = np.swapaxes(frames, -1, -2)
    inverse[..., :3, 3] = -np.einsum("...ki,...k->...i", frames, heads)
    return inverse
