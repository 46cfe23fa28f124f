"""Retargeting of any mocap skeleton onto the canonical joints of the Anny rig.

A source skeleton is a joint tree with rest offsets whose rest frames are world-aligned (true of
BVH and of DeepMimic files: zero channels / identity quaternions give the rest pose). For each
mapped joint, its world rotation in the source is carried over, corrected by the rotation that
takes the Anny rest direction of the bone onto the source rest direction; so a T-pose source frame
gives the Anny rig in a T-pose, whatever Anny's own rest pose. Unmapped canonical joints keep their
rest orientation relative to their parent. The root keeps its tilt and loses its heading.
"""

from dataclasses import dataclass, field

import numpy as np
import torch

from model.rig import CANONICAL_JOINTS, ROOT
from model.rotations import (
    matrix_to_quat,
    quat_power,
    quat_to_matrix,
    remove_heading,
    rotation_between,
)

# The next canonical joint (or anny bone) along each canonical bone, for its rest direction.
CANONICAL_CHILD = {
    "spine05": "spine03", "spine03": "spine01", "spine01": "neck01", "neck01": "head",
    "clavicle.L": "upperarm01.L", "upperarm01.L": "lowerarm01.L", "lowerarm01.L": "wrist.L",
    "wrist.L": "finger3-1.L", "clavicle.R": "upperarm01.R", "upperarm01.R": "lowerarm01.R",
    "lowerarm01.R": "wrist.R", "wrist.R": "finger3-1.R",
    "upperleg01.L": "lowerleg01.L", "lowerleg01.L": "foot.L", "foot.L": "toe3-1.L",
    "upperleg01.R": "lowerleg01.R", "lowerleg01.R": "foot.R", "foot.R": "toe3-1.R",
}

AXIS_VECTORS = {"x": (1, 0, 0), "y": (0, 1, 0), "z": (0, 0, 1)}


class RetargetError(ValueError):
    pass


@dataclass
class SourceSkeleton:
    """A mocap skeleton: joints parents-first, rest offsets from the parent, in source axes."""

    names: list[str]
    parents: list[int]
    offsets: np.ndarray  # (J, 3)
    tips: dict[str, np.ndarray] = field(default_factory=dict)  # end offsets of leaf joints

    def rest_positions(self) -> np.ndarray:
        positions = np.zeros((len(self.names), 3))
        for j, p in enumerate(self.parents):
            positions[j] = self.offsets[j] + (positions[p] if p >= 0 else 0.0)
        return positions

    def global_rotations(self, local: torch.Tensor) -> torch.Tensor:
        """(F, J, 3, 3) local rotations -> world rotations (a loop over joints, not frames)."""
        world = [None] * len(self.names)
        for j, p in enumerate(self.parents):
            world[j] = local[:, j] if p < 0 else world[p] @ local[:, j]
        return torch.stack(world, dim=1)


def axes_matrix(up: str, forward: str) -> np.ndarray:
    """Rotation from source axes to Anny's (Z-up, facing -Y, left +X), e.g. up='y', forward='z'."""
    def vector(spec: str) -> np.ndarray:
        spec = spec.strip().lower()
        sign = -1.0 if spec.startswith("-") else 1.0
        axis = spec.lstrip("+-")
        if axis not in AXIS_VECTORS:
            raise RetargetError(f"unknown axis {spec!r}; use x, y, z with an optional sign")
        return sign * np.array(AXIS_VECTORS[axis], dtype=float)

    up_vector, forward_vector = vector(up), vector(forward)
    if abs(up_vector @ forward_vector) > 0.5:
        raise RetargetError(f"up axis {up!r} and forward axis {forward!r} must differ")
    source = np.stack([up_vector, forward_vector, np.cross(up_vector, forward_vector)], axis=1)
    target = np.stack([[0, 0, 1.0], [0, -1.0, 0], [1.0, 0, 0]], axis=1)
    return target @ source.T


class Retargeter:
    """Maps source joint rotations onto the canonical joints of the Anny rig.

    `mapping` sends a source joint name to one canonical joint, or to a chain of them (the source
    rotation is then shared equally along the chain, e.g. one chest joint over three spine bones).
    """

    def __init__(self, skeleton: SourceSkeleton, mapping: dict[str, list[str]],
                 axes: np.ndarray, anny_bone_names: list[str], anny_parents: np.ndarray,
                 anny_rest_heads: np.ndarray):
        self.skeleton = skeleton
        self.axes = torch.as_tensor(axes, dtype=torch.float64)
        self._check_mapping(mapping)
        self.mapping = mapping
        self.canonical_parent = _canonical_parents(anny_bone_names, anny_parents)
        self.corrections = self._rest_corrections(anny_bone_names, np.asarray(anny_rest_heads))

    def _check_mapping(self, mapping):
        sources = set(self.skeleton.names)
        seen = set()
        for source, targets in mapping.items():
            if source not in sources:
                raise RetargetError(f"mapping names source joint {source!r}, which the skeleton "
                                    f"does not have; it has {sorted(sources)}")
            for target in targets:
                if target not in CANONICAL_JOINTS:
                    raise RetargetError(f"mapping sends {source!r} to unknown joint {target!r}; "
                                        f"canonical joints are {CANONICAL_JOINTS}")
                if target in seen:
                    raise RetargetError(f"canonical joint {target!r} is mapped twice")
                seen.add(target)
        if ROOT not in seen:
            raise RetargetError("the mapping must send one source joint to 'root'")

    def _source_direction(self, index: int) -> np.ndarray | None:
        """Rest direction of a source bone: towards its first mapped child, or its tip."""
        children = [j for j, p in enumerate(self.skeleton.parents) if p == index]
        mapped = [j for j in children if self.skeleton.names[j] in self.mapping]
        for j in mapped + children:
            if np.linalg.norm(self.skeleton.offsets[j]) > 1e-6:
                return self.skeleton.offsets[j]
        tip = self.skeleton.tips.get(self.skeleton.names[index])
        return None if tip is None or np.linalg.norm(tip) < 1e-6 else tip

    def _rest_corrections(self, bone_names, rest_heads) -> dict[str, torch.Tensor]:
        corrections = {}
        axes = self.axes.numpy()
        for source, targets in self.mapping.items():
            first, last = targets[0], targets[-1]
            direction = self._source_direction(self.skeleton.names.index(source))
            if first == ROOT or direction is None or last not in CANONICAL_CHILD:
                corrections[source] = torch.eye(3, dtype=torch.float64)
                continue
            anny = rest_heads[bone_names.index(CANONICAL_CHILD[last])] - \
                rest_heads[bone_names.index(first)]
            corrections[source] = rotation_between(
                torch.as_tensor(anny, dtype=torch.float64),
                torch.as_tensor(axes @ direction, dtype=torch.float64))
        return corrections

    def __call__(self, local_quats: torch.Tensor) -> torch.Tensor:
        """(F, J_source, 4) local source quaternions -> (F, C, 4) canonical pose quaternions."""
        local = quat_to_matrix(local_quats.to(torch.float64))
        world = self.skeleton.global_rotations(local)
        world = self.axes @ world @ self.axes.T
        frames = world.shape[0]
        eye = torch.eye(3, dtype=torch.float64).expand(frames, 3, 3)
        anny_world: dict[str, torch.Tensor] = {}
        local_out: dict[str, torch.Tensor] = {}
        source_of = {t: s for s, ts in self.mapping.items() for t in ts}
        for joint in CANONICAL_JOINTS:
            parent = self.canonical_parent[joint]
            parent_world = anny_world[parent] if parent else eye
            source = source_of.get(joint)
            if source is None:
                rotation = eye
            else:
                chain = self.mapping[source]
                target_world = world[:, self.skeleton.names.index(source)] @ \
                    self.corrections[source]
                if joint == chain[0]:
                    rotation = parent_world.transpose(-1, -2) @ target_world
                    if len(chain) > 1:
                        share = quat_power(matrix_to_quat(rotation), 1.0 / len(chain))
                        rotation = quat_to_matrix(share)
                else:  # further down a chain: the same share as the chain's first joint
                    rotation = local_out[chain[0]]
            local_out[joint] = rotation
            anny_world[joint] = parent_world @ rotation
        quats = matrix_to_quat(torch.stack([local_out[j] for j in CANONICAL_JOINTS], dim=1))
        quats[:, 0] = remove_heading(quats[:, 0])
        return quats.float()


def _canonical_parents(bone_names: list[str], parents) -> dict[str, str | None]:
    """Nearest canonical ancestor of each canonical joint in the anny tree."""
    result = {}
    for joint in CANONICAL_JOINTS:
        p = int(parents[bone_names.index(joint)])
        while p >= 0 and bone_names[p] not in CANONICAL_JOINTS:
            p = int(parents[p])
        result[joint] = bone_names[p] if p >= 0 else None
    return result
