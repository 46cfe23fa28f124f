"""Is a pose plausible? Inside the rotation limits learned from the training poses, and free of
capsule self-penetration on the mean body: the two checks of the evaluation (`model.realism`), made
cheap enough to run on every sample the prior hands out, which redraws the poses that fail.

The check works on the canonical joints alone (20 transforms, not one per bone): every other bone
keeps its rest orientation relative to its parent, so a capsule's end moves rigidly with its
nearest canonical ancestor-or-self (`Rig.canonical_tree`).
"""

import math
from collections.abc import Callable

import numpy as np
import torch

from model import kernels, realism
from model.rig import Rig
from model.rotations import matrix_to_quat, quat_to_axis_angle

# The learned limits: the training poses' range of each rotation-vector component, widened by this
# margin (the evaluation's `beyond limits` uses the same).
LIMIT_MARGIN_RAD = math.radians(5.0)
# Redraws of a sample that fails the check; after them the last draw is kept. On the default
# bundle the worst category (acrobatics) fails 25% of first draws, so 8 redraws leave about 4e-6.
REDRAWS = 8

Samples = torch.Tensor | tuple[torch.Tensor, ...]


def rotation_vectors(rotations: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) rotation matrices -> (..., 3) rotation vectors (axis times angle)."""
    return quat_to_axis_angle(matrix_to_quat(rotations))


def learned_limits(rotations: torch.Tensor) -> torch.Tensor:
    """(2, C, 3): the low and high rotation-vector limits of (N, C, 3, 3) training poses."""
    low, high = realism.rotation_limits(rotation_vectors(rotations), LIMIT_MARGIN_RAD)
    return torch.stack([low, high])


class PlausibilityCheck:
    """Rotation limits and capsule self-penetration of (B, C, 3, 3) poses on one body."""

    def __init__(self, limits: torch.Tensor, rig: Rig, rest_heads: torch.Tensor,
                 rest_vertices: torch.Tensor):
        """`limits`: (2, C, 3) from `learned_limits`; `rest_heads` (J, 3) and `rest_vertices`
        (V, 3): the body the capsules are measured on (the mean body)."""
        self.low, self.high = limits.float()
        parents, owner = rig.canonical_tree()
        self.parents = parents
        self.joint_heads = rest_heads[rig.canonical_bones].float()  # (C, 3)

        capsules = realism.build_capsules(rig.bone_names, rest_heads, rest_vertices)
        used = sorted({b for start, stop in capsules.ends for b in (*start, *stop)})
        self.end_heads = rest_heads[used].float()  # (U, 3)
        self.end_owner = owner[used]
        column = {b: u for u, b in enumerate(used)}

        def pairs_of(ends) -> torch.Tensor:
            """(K, 2) the one or two bones averaged at each end (one bone: twice)."""
            if any(len(bones) > 2 for bones in ends):
                raise ValueError("a capsule end averages at most two bones")
            return torch.tensor([[column[bones[0]], column[bones[-1]]] for bones in ends])

        self.starts = pairs_of([start for start, _ in capsules.ends])
        self.stops = pairs_of([stop for _, stop in capsules.ends])
        self.pairs = capsules.pairs
        i, j = capsules.pairs.unbind(1)
        self.contact = (1.0 - realism.DEPTH) * (capsules.radii[i] + capsules.radii[j])

        self._arrays = self._kernel_arrays()

    def _kernel_arrays(self) -> tuple[np.ndarray, ...]:
        """The skeleton and capsules as `model.kernels.pose_checks` takes them (float64)."""
        joint_heads = self.joint_heads.double()
        offsets = torch.stack([torch.zeros(3, dtype=torch.float64) if p < 0 else
                               joint_heads[c] - joint_heads[p] for c, p in enumerate(self.parents)])
        root = joint_heads[self.parents.index(-1)]
        end_offsets = self.end_heads.double() - joint_heads[self.end_owner]
        arrays = (self.low, self.high, torch.tensor(self.parents), offsets, root, self.end_owner,
                  end_offsets, self.starts, self.stops, self.pairs, self.contact)
        return tuple(np.ascontiguousarray(a.numpy(), dtype=np.float64 if a.is_floating_point()
                                          else np.int64) for a in arrays)

    def checks(self, rotations: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B,) beyond the limits and (B,) penetrating, pose by pose (a compiled kernel: a pose
        is checked alike alone and in any batch)."""
        count = len(rotations)
        beyond, penetrating = np.empty(count, dtype=bool), np.empty(count, dtype=bool)
        kernels.pose_checks(np.ascontiguousarray(rotations.detach().cpu().numpy(), np.float32),
                            *self._arrays, beyond, penetrating)
        return torch.from_numpy(beyond), torch.from_numpy(penetrating)

    def beyond_limits(self, rotations: torch.Tensor) -> torch.Tensor:
        """(B,) True where a joint's rotation vector leaves the learned box."""
        return self.checks(rotations)[0]

    def penetrating(self, rotations: torch.Tensor) -> torch.Tensor:
        """(B,) True where two capsules that do not meet at a joint overlap by more than
        `realism.DEPTH` of their radii."""
        return self.checks(rotations)[1]

    def implausible(self, rotations: torch.Tensor) -> torch.Tensor:
        """(B,) True where a pose is beyond the limits or penetrates itself."""
        beyond, penetrating = self.checks(rotations)
        return beyond | penetrating


def redraw_implausible(draw: Callable[[torch.Tensor, int], Samples],
                       implausible: Callable[[Samples], torch.Tensor], count: int,
                       redraws: int = REDRAWS) -> Samples:
    """`count` samples, each the first of its draws that passes the check.

    `draw(rows, attempt)` returns the samples of those rows at that attempt (0 first, then 1, 2,
    ...; each row's attempts must not depend on the other rows, so that a sample is the same
    whatever it is drawn with): a tensor, or a tuple of tensors whose rows go together (a code and
    what it decodes to); `implausible(samples)` flags the ones to redraw. After `redraws` redraws
    the last draw is kept."""
    samples = draw(torch.arange(count), 0)
    failing = implausible(samples).nonzero()[:, 0]
    for attempt in range(1, redraws + 1):
        if len(failing) == 0:
            break
        fresh = draw(failing, attempt)
        if isinstance(samples, tuple):
            for part, fresh_part in zip(samples, fresh, strict=True):
                part[failing] = fresh_part
        else:
            samples[failing] = fresh
        failing = failing[implausible(fresh)]
    return samples


def bundle_check(bundle) -> PlausibilityCheck | None:
    """The check a bundle's pose samples pass, on its mean body; None for a bundle saved
    without learned limits (trained before the check existed: its samples go unchecked)."""
    if "pose_limits" not in bundle.assets:
        return None
    net = bundle.model
    vertices = net.shape_ae.mean.detach().cpu().unflatten(0, (-1, 3))
    heads = bundle.regress_bone_heads(vertices[None])[0]
    return PlausibilityCheck(bundle.assets["pose_limits"].cpu(), bundle.rig(), heads, vertices)
