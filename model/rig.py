"""The Anny rig without anny: canonical pose joints, forward kinematics, skinning, joint regressor.

Bone frames are world-aligned at rest (Z-up, the body facing -Y, its left at +X): a bone's pose
rotation is expressed in its parent's frame with the world axes of the rest pose, as in SMPL. A
pose is the rotation of each canonical joint (every other bone keeps its rest orientation relative
to its parent) plus the root's tilt; it carries no heading and no translation, and a posed body is
placed with its lowest point on the ground plane (z = 0).
"""

from dataclasses import dataclass

import numpy as np
import torch

from model import kernels
from model.rotations import compiled64, quat_to_matrix, rotation_between

ROOT = "root"
CANONICAL_JOINTS = [
    ROOT,  # the root's tilt: its orientation with the heading removed
    "spine05", "spine03", "spine01", "neck01", "head",
    "clavicle.L", "upperarm01.L", "lowerarm01.L", "wrist.L",
    "clavicle.R", "upperarm01.R", "lowerarm01.R", "wrist.R",
    "upperleg01.L", "lowerleg01.L", "foot.L",
    "upperleg01.R", "lowerleg01.R", "foot.R",
]


def mirror_name(name: str) -> str:
    if name.endswith(".L"):
        return name[:-2] + ".R"
    if name.endswith(".R"):
        return name[:-2] + ".L"
    return name


def mirror_poses(quats: torch.Tensor, joints: list[str] = CANONICAL_JOINTS) -> torch.Tensor:
    """Left/right mirror of (..., J, 4) poses through the X = 0 plane: swap sides, and conjugate
    each rotation by the reflection, which for (w, x, y, z) negates y and z."""
    swap = [joints.index(mirror_name(name)) for name in joints]
    return quats[..., swap, :] * quats.new_tensor([1.0, 1.0, -1.0, -1.0])


@dataclass
class Rig:
    """Template skeleton and skin: everything posing a body needs, in torch."""

    bone_names: list[str]
    parents: torch.Tensor  # (J,) long, -1 for the root
    skin_weights: torch.Tensor  # (V, J) dense, rows sum to one

    def __post_init__(self):
        self.canonical_bones = torch.tensor([self.bone_names.index(n) for n in CANONICAL_JOINTS])
        for j, p in enumerate(self.parents.tolist()):
            if p >= j:
                raise ValueError("bones must be ordered parents first")
        self.canonical_parent, self.owner = self.canonical_tree()
        # Only the canonical joints rotate: a bone moves as its owner, so skinning needs C
        # transforms, not J (20 against 104), with the weights summed per owner.
        onehot = torch.zeros(len(self.bone_names), len(self.canonical_parent),
                             dtype=self.skin_weights.dtype, device=self.skin_weights.device)
        onehot[torch.arange(len(self.bone_names)), self.owner] = 1.0
        self.canonical_weights = self.skin_weights @ onehot  # (V, C)

    def canonical_tree(self) -> tuple[list[int], torch.Tensor]:
        """`canonical_tree` of this rig's skeleton."""
        return canonical_tree(self.bone_names, self.parents.tolist())

    @classmethod
    def from_sparse_weights(cls, bone_names, parents, indices, weights, vertex_count=None):
        """Build from per-vertex (V, K) bone indices and weights."""
        indices = torch.as_tensor(np.asarray(indices), dtype=torch.long)
        weights = torch.as_tensor(np.asarray(weights), dtype=torch.float32)
        dense = torch.zeros(indices.shape[0], len(bone_names))
        dense.scatter_add_(1, indices, weights)
        dense = dense / dense.sum(1, keepdim=True).clamp_min(1e-12)
        return cls(list(bone_names), torch.as_tensor(np.asarray(parents), dtype=torch.long), dense)

    @classmethod
    def from_assets(cls, assets: dict, bone_names) -> "Rig":
        """From a shape data set's template or a bundle's assets (same keys) and bone names."""
        return cls.from_sparse_weights(bone_names, assets["bone_parents"], assets["skin_indices"],
                                       assets["skin_weights"])

    def to(self, device) -> "Rig":
        return Rig(self.bone_names, self.parents.to(device), self.skin_weights.to(device))

    def transforms(self, rest_heads: torch.Tensor, rotations: torch.Tensor) -> torch.Tensor:
        """(B, J, 3) rest heads and (B, C, 3, 3) canonical-joint rotations -> every bone's
        (B, J, 3, 4) affine transform of rest points: its owner's (`canonical_transforms`)."""
        world_rot, shift = canonical_transforms(rest_heads[:, self.canonical_bones], rotations,
                                                self.canonical_parent)
        return torch.cat([world_rot, shift[..., None]], -1)[:, self.owner]

    def posed_heads(self, rest_heads: torch.Tensor, quats: torch.Tensor) -> torch.Tensor:
        """(B, J, 3) bone heads of (B, J, 3) rest heads posed by (B, C, 4) quaternions, the root
        left in place."""
        transforms = self.transforms(rest_heads, quat_to_matrix(quats))
        return (transforms[..., :3] @ rest_heads[..., None])[..., 0] + transforms[..., 3]

    def skin(self, rest_vertices: torch.Tensor, rest_heads: torch.Tensor, quats: torch.Tensor,
             on_ground: bool = True) -> torch.Tensor:
        """Linear blend skinning of (B, V, 3) rest bodies with (B, C, 4) poses: C transforms
        blended by the (V, C) collapsed weights (`blend`)."""
        world_rot, shift = canonical_transforms(rest_heads[:, self.canonical_bones],
                                                quat_to_matrix(quats), self.canonical_parent)
        posed = blend(self.canonical_weights.to(world_rot), world_rot, shift, rest_vertices)
        return place_on_ground(posed) if on_ground else posed


# The T-pose's chains: (upper, lower, end, side) for the arms, whose upper bone turns to
# horizontal along +X (the body's left in Anny's and glTF's axes) times `side`; (upper, lower,
# end) for the legs, whose knee straightens.
T_POSE_ARMS = (("upperarm01.L", "lowerarm01.L", "wrist.L", 1.0),
               ("upperarm01.R", "lowerarm01.R", "wrist.R", -1.0))
T_POSE_LEGS = (("upperleg01.L", "lowerleg01.L", "foot.L"),
               ("upperleg01.R", "lowerleg01.R", "foot.R"))


def t_pose(heads: torch.Tensor) -> torch.Tensor:
    """(B, C, 3) rest heads of the canonical joints, in axes whose +X is the body's left ->
    (B, C, 3, 3) local rotations of the T-pose: each upper arm turned by the smallest rotation
    to horizontal, straight out to its side; each forearm straightened onto it; each knee
    straightened, the thigh kept at rest; every other joint at rest (so the parents of these
    joints have no rotation and a local rotation here is a world one)."""
    index = CANONICAL_JOINTS.index
    rotations = torch.eye(3, dtype=heads.dtype).expand(*heads.shape[:2], 3, 3).clone()
    for upper, lower, end, side in T_POSE_ARMS:
        u, m, e = index(upper), index(lower), index(end)
        out = heads.new_tensor([side, 0.0, 0.0]).expand(len(heads), 3)
        turn = rotation_between(heads[:, m] - heads[:, u], out)
        forearm = (turn @ (heads[:, e] - heads[:, m])[..., None])[..., 0]
        rotations[:, u] = turn
        rotations[:, m] = turn.transpose(-1, -2) @ rotation_between(forearm, out) @ turn
    for upper, lower, end in T_POSE_LEGS:
        u, m, e = index(upper), index(lower), index(end)
        rotations[:, m] = rotation_between(heads[:, e] - heads[:, m], heads[:, m] - heads[:, u])
    return rotations


def canonical_tree(bone_names: list[str], parents) -> tuple[list[int], torch.Tensor]:
    """The canonical joints as a skeleton of their own. Only they rotate, so every other bone
    moves with its nearest canonical ancestor-or-self, its owner. Returns each canonical
    joint's canonical parent (-1 for the root; parents come first) and the (J,) owner of
    every bone, as canonical indices."""
    canonical = {bone_names.index(name): c for c, name in enumerate(CANONICAL_JOINTS)}
    owner = [0] * len(bone_names)
    canonical_parents = [-1] * len(canonical)
    for j, p in enumerate(int(p) for p in parents):  # parents first
        if j in canonical:
            canonical_parents[canonical[j]] = -1 if p < 0 else owner[p]
            owner[j] = canonical[j]
        else:
            owner[j] = owner[p] if p >= 0 else 0
    if canonical_parents.count(-1) != 1:
        raise ValueError("the canonical joints must have one root")
    return canonical_parents, torch.tensor(owner)


def canonical_transforms(heads: torch.Tensor, rotations: torch.Tensor,
                         canonical_parent: list[int]) -> tuple[torch.Tensor, torch.Tensor]:
    """Forward kinematics of the canonical joints, the one home of this math (JSON and GLB
    humans, the fit, the skin refit): (B, C, 3) rest heads and (B, C, 3, 3) local rotations ->
    world rotations (B, C, 3, 3) and shifts (B, C, 3), a rest point x of joint c's bones going
    to R_c x + s_c. Differentiable; the shifts are linear in the heads. In float64 without
    autograd on the CPU, a compiled kernel (`model.rotations.compiled64`: 0.06 ms against the
    torch ops' 1.0 for 64 bodies of 20 joints, a cost no level of detail shrinks)."""
    if compiled64(heads, rotations):
        world_rot = np.empty(rotations.shape[:2] + (3, 3))
        shift = np.empty(heads.shape[:2] + (3,))
        kernels.canonical_transforms(
            heads.detach().contiguous().numpy(),
            rotations.detach().expand(len(heads), -1, 3, 3).contiguous().numpy(),
            np.asarray(canonical_parent, dtype=np.int64), world_rot, shift)
        return torch.from_numpy(world_rot), torch.from_numpy(shift)
    world: list[torch.Tensor] = []
    posed: list[torch.Tensor] = []
    for c, p in enumerate(canonical_parent):  # parents first
        if p < 0:
            world.append(rotations[:, c].expand(len(heads), 3, 3))
            posed.append(heads[:, c])
        else:
            world.append(world[p] @ rotations[:, c])
            offset = (heads[:, c] - heads[:, p])[..., None]
            posed.append(posed[p] + (world[p] @ offset)[..., 0])
    world_rot = torch.stack(world, 1)
    return world_rot, torch.stack(posed, 1) - (world_rot @ heads[..., None])[..., 0]


def blend(weights: torch.Tensor, world_rot: torch.Tensor, shift: torch.Tensor,
          points: torch.Tensor) -> torch.Tensor:
    """Linear blend skinning: (P, C) weights of the (B, C, 3, 3) and (B, C, 3) transforms
    applied to (B, P, 3) rest points. A dense weight matrix times the transforms is far cheaper
    than gathering a matrix per influence."""
    transforms = torch.cat([world_rot, shift[..., None]], -1).flatten(2)  # (B, C, 12)
    blended = (weights @ transforms).unflatten(-1, (3, 4))  # (B, P, 3, 4)
    return (blended[..., :3] @ points[..., None])[..., 0] + blended[..., 3]


def place_on_ground(vertices: torch.Tensor) -> torch.Tensor:
    """Shift (B, V, 3) bodies vertically so that each one's lowest point is at z = 0."""
    lowest = vertices[..., 2].amin(dim=-1)
    return vertices - torch.stack([torch.zeros_like(lowest)] * 2 + [lowest], dim=-1)[:, None]


def fit_joint_regressor(vertices: np.ndarray, heads: np.ndarray, skin_weights: np.ndarray,
                        parents: np.ndarray, support_size: int = 512,
                        ridge: float = 1e-6, seed: int = 0) -> np.ndarray:
    """Least-squares (J, V) regressor from rest vertices to rest bone heads.

    Each bone head is an affine combination (weights summing to one, so it moves with the body) of
    up to `support_size` vertices drawn at random among those skinned to the bone, its parent or
    its children, as in SMPL's joint regressor. Drawn spread over the region, not the most
    weighted ones: those crowd into one band and leave the head's position underdetermined.
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    heads = np.asarray(heads, dtype=np.float64)
    bone_count = heads.shape[1]
    rng = np.random.default_rng(seed)
    regressor = np.zeros((bone_count, vertices.shape[1]), dtype=np.float32)
    for j in range(bone_count):
        related = [j] + ([parents[j]] if parents[j] >= 0 else [])
        related += list(np.flatnonzero(parents == j))
        candidates = np.flatnonzero(skin_weights[:, related].sum(1) > 0.05)
        support = rng.choice(candidates, size=min(support_size, len(candidates)), replace=False)
        if len(support) < 4:  # no skinned vertices near: fall back to the nearest vertices
            mean_head = heads[:, j].mean(0)
            support = np.argsort(np.linalg.norm(vertices.mean(0) - mean_head, axis=1))[:16]
        anchor = support[-1]
        # h - v_anchor = sum_k a_k (v_k - v_anchor), k over the other support vertices.
        design = (vertices[:, support[:-1]] - vertices[:, anchor, None]).transpose(0, 2, 1)
        design = design.reshape(-1, len(support) - 1)
        target = (heads[:, j] - vertices[:, anchor]).reshape(-1)
        gram = design.T @ design
        gram += ridge * np.trace(gram) / len(gram) * np.eye(len(gram))
        coefficients = np.linalg.solve(gram, design.T @ target)
        regressor[j, support[:-1]] = coefficients
        regressor[j, anchor] = 1.0 - coefficients.sum()
    return regressor
