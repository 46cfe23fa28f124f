"""Retargeting of any mocap skeleton onto the canonical joints of the Anny rig.

A source skeleton is a joint tree with rest offsets. For each mapped joint its world rotation in
the source is carried over, times a fixed correction K that says how the source joint's frame sits
on the body:

- world-aligned rest frames (DeepMimic, most BVH, ASF/AMC once its `axis` frames are folded in):
  zero rotations give the pose the offsets draw, and K is the rotation taking the Anny rest
  direction of the bone onto the source rest direction; so a T-pose source frame gives the Anny rig
  in a T-pose, whatever Anny's own rest pose. `check_rest` refuses a skeleton whose zero pose is
  degenerate (bones along one line, or of zero length), as when the frames are not world-aligned.
- any rest convention, given a reference frame that shows a known pose (`Reference`): K takes the
  source joint's world rotation at that frame back to the pose it shows, W_ref^-1 H A, where A is
  the bone's world rotation in that pose on Anny (T-pose, A-pose or Anny's rest) and H the
  character's heading at that frame. K does not depend on how the joint frames are chosen.

Unmapped canonical joints keep their rest orientation relative to their parent. The root keeps its
tilt and loses its heading.
"""

from dataclasses import dataclass, field

import numpy as np
import torch

from model.rig import CANONICAL_JOINTS, ROOT
from model.rotations import (
    axis_angle_to_quat,
    matrix_to_quat,
    quat_conj,
    quat_mul,
    quat_power,
    quat_to_axis_angle,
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


# Directions (Anny axes: left +X, up +Z, forward -Y) of the limb bones in the reference poses a
# mapping can name; bones not listed keep their Anny rest orientation in that pose.
_ARMS = ("upperarm01", "lowerarm01", "wrist")
_LEGS = ("upperleg01", "lowerleg01")
REFERENCE_POSES = {
    "anny": {},
    "t-pose": {**{f"{b}.{s}": (x, 0.0, 0.0) for b in _ARMS for s, x in (("L", 1.0), ("R", -1.0))},
               **{f"{b}.{s}": (0.0, 0.0, -1.0) for b in _LEGS for s in "LR"}},
    "a-pose": {**{f"{b}.{s}": (x, 0.0, -1.0) for b in _ARMS for s, x in (("L", 1.0), ("R", -1.0))},
               **{f"{b}.{s}": (0.0, 0.0, -1.0) for b in _LEGS for s in "LR"}},
}
# The limb bones a reference frame is checked on, and how far (degrees) each may point from the
# named pose. A true T-pose frame imports within 0.07 degrees; the defect of issue 24 was a frame
# 65-75 degrees off (arms down) taken on trust, which put 30-80 degree errors on every arm pose.
# The T-pose rest frame of the CMU BVH files of pack cmu-daz-bvh: forearms 18, hands 22 degrees.
REFERENCE_BONES = tuple(REFERENCE_POSES["t-pose"])
REFERENCE_BOUND_DEG = 25.0
REFERENCE_HINT = ('add a [reference] table to the mapping naming a frame and the pose it shows, '
                  'e.g. [reference] frame = 0, pose = "t-pose" (or "a-pose", "anny"; '
                  'clip = "NAME" takes the frame from one clip for all); see docs/bvh.md')


class RetargetError(ValueError):
    pass


@dataclass
class Reference:
    """A frame whose pose is known: `frame` of clip `clip` (each clip's own when None)."""

    pose: str = "t-pose"
    frame: int = 0
    clip: str | None = None

    def __post_init__(self):
        if self.pose not in REFERENCE_POSES:
            raise RetargetError(f"reference pose must be one of {sorted(REFERENCE_POSES)}, "
                                f"not {self.pose!r}")
        if isinstance(self.frame, bool) or not isinstance(self.frame, int) or self.frame < 0:
            raise RetargetError(f"reference frame must be a frame number >= 0, not {self.frame!r}")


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

    def positions(self, world: torch.Tensor) -> torch.Tensor:
        """(F, J, 3) joint positions (root at the origin) from (F, J, 3, 3) world rotations."""
        offsets = torch.as_tensor(self.offsets, dtype=world.dtype)
        heads = [None] * len(self.names)
        for j, p in enumerate(self.parents):
            heads[j] = (torch.zeros_like(world[:, j, :, 0]) if p < 0
                        else heads[p] + world[:, p] @ offsets[j])
        return torch.stack(heads, dim=1)


@dataclass
class Motion:
    """A parsed mocap clip: the skeleton, (F, J, 4) local quaternions (w, x, y, z) with
    world-aligned rest frames unless a `Reference` says otherwise, and timing."""

    skeleton: SourceSkeleton
    local_quats: torch.Tensor  # (F, J, 4) float64, joints in skeleton order
    frame_time: float  # seconds per frame
    root_positions: np.ndarray  # (F, 3) root position channels (zeros where absent)


def resample(quats: torch.Tensor, frame_time: float, fps: float) -> torch.Tensor:
    """(F, J, 4) frames `frame_time` seconds apart -> frames 1/fps apart, from the first frame to
    the last that the clip covers, each joint slerped between its two neighbours. An integer ratio
    (CMU's 120 fps to 30) keeps every k-th frame exactly."""
    duration = (len(quats) - 1) * frame_time
    count = int(np.floor(duration * fps + 1e-6)) + 1
    position = torch.arange(count, dtype=torch.float64) / fps / frame_time  # in source frames
    below = position.floor().long().clamp(0, len(quats) - 1)
    above = (below + 1).clamp(max=len(quats) - 1)
    fraction = (position - below).clamp(0.0, 1.0)
    exact = fraction < 1e-9
    if bool(exact.all()):
        return quats[below]
    p, q = quats[below].double(), quats[above].double()
    q = torch.where((p * q).sum(-1, keepdim=True) < 0, -q, q)  # the shorter arc
    step = quat_mul(quat_conj(p), q)  # the rotation from p to q, in p's frame
    t = fraction[:, None, None]
    rotvec = quat_to_axis_angle(step) * t
    out = quat_mul(p, axis_angle_to_quat(rotvec))
    out = torch.where(exact[:, None, None], p, out)
    return out.to(quats.dtype)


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
    With `reference` (the pose shown) and `reference_quats` ((J, 4) local source rotations of that
    frame) the corrections come from that frame, not from the rest offsets.
    """

    def __init__(self, skeleton: SourceSkeleton, mapping: dict[str, list[str]],
                 axes: np.ndarray, anny_bone_names: list[str], anny_parents: np.ndarray,
                 anny_rest_heads: np.ndarray, reference: "str | Reference | None" = None,
                 reference_quats: torch.Tensor | None = None):
        self.skeleton = skeleton
        self.axes = torch.as_tensor(axes, dtype=torch.float64)
        self._check_mapping(mapping)
        self.mapping = mapping
        self.canonical_parent = _canonical_parents(anny_bone_names, anny_parents)
        rest_heads = np.asarray(anny_rest_heads, dtype=np.float64)
        if reference is None:
            self.corrections = self._rest_corrections(anny_bone_names, rest_heads)
        else:
            if reference_quats is None:
                raise ValueError("a reference pose needs the reference frame's rotations")
            self.corrections = self._reference_corrections(
                anny_bone_names, rest_heads,
                reference if isinstance(reference, Reference) else Reference(reference),
                reference_quats)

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

    def _rest_corrections(self, bone_names, rest_heads) -> dict[str, torch.Tensor]:
        corrections = {}
        axes = self.axes.numpy()
        for source, targets in self.mapping.items():
            first, last = targets[0], targets[-1]
            direction = source_direction(self.skeleton, self.skeleton.names.index(source),
                                         set(self.mapping))
            if first == ROOT or direction is None or last not in CANONICAL_CHILD:
                corrections[source] = torch.eye(3, dtype=torch.float64)
                continue
            anny = rest_heads[bone_names.index(CANONICAL_CHILD[last])] - \
                rest_heads[bone_names.index(first)]
            corrections[source] = rotation_between(
                torch.as_tensor(anny, dtype=torch.float64),
                torch.as_tensor(axes @ direction, dtype=torch.float64))
        return corrections

    def _anny_direction(self, targets: list[str], bone_names, rest_heads) -> np.ndarray | None:
        first, last = targets[0], targets[-1]
        if last not in CANONICAL_CHILD:
            return None
        return rest_heads[bone_names.index(CANONICAL_CHILD[last])] - \
            rest_heads[bone_names.index(first)]

    def _reference_corrections(self, bone_names, rest_heads, reference: Reference,
                               reference_quats: torch.Tensor) -> dict[str, torch.Tensor]:
        """K = W_ref^-1 H A per mapped joint (all in Anny axes; see the module docstring)."""
        local = quat_to_matrix(reference_quats.to(torch.float64)[None])
        world = self.skeleton.global_rotations(local)  # (1, J, 3, 3)
        positions = (self.axes @ self.skeleton.positions(world)[0].T).T  # (J, 3) Anny axes
        world = (self.axes @ world @ self.axes.T)[0]
        heading = self._heading(positions)
        directions = REFERENCE_POSES[reference.pose]
        self._check_reference(positions, world, heading, reference, bone_names, rest_heads)
        corrections = {}
        for source, targets in self.mapping.items():
            pose = torch.eye(3, dtype=torch.float64)
            anny = self._anny_direction(targets, bone_names, rest_heads)
            if targets[0] in directions and anny is not None:
                target = torch.as_tensor(directions[targets[0]], dtype=torch.float64)
                pose = rotation_between(torch.as_tensor(anny), target)
            j = self.skeleton.names.index(source)
            corrections[source] = world[j].T @ heading @ pose
        return corrections

    def _check_reference(self, positions: torch.Tensor, world: torch.Tensor,
                         heading: torch.Tensor, reference: Reference, bone_names,
                         rest_heads) -> None:
        """Refuse a reference frame whose limbs point further than REFERENCE_BOUND_DEG from the
        named pose (heading removed), naming the worst bones and their angles."""
        directions = REFERENCE_POSES[reference.pose]
        off = []
        for source, targets in self.mapping.items():
            if targets[0] not in REFERENCE_BONES:
                continue
            j = self.skeleton.names.index(source)
            direction = self._posed_direction(j, positions, world)
            expected = (directions.get(targets[0]) if reference.pose != "anny"
                        else self._anny_direction(targets, bone_names, rest_heads))
            if direction is None or expected is None:
                continue
            found = (heading.T @ direction).numpy()
            expected = np.asarray(expected, dtype=np.float64)
            cosine = found @ expected / (np.linalg.norm(found) * np.linalg.norm(expected))
            angle = float(np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0))))
            if angle > REFERENCE_BOUND_DEG:
                off.append((angle, f"{targets[0]} ({source})"))
        if off:
            worst = ", ".join(f"{name} {angle:.0f}"
                              for angle, name in sorted(off, reverse=True)[:4])
            where = f"frame {reference.frame}" + (f" of clip {reference.clip!r}"
                                                  if reference.clip else "")
            raise RetargetError(
                f"the [reference] {where} does not show the {reference.pose}: {len(off)} limb "
                f"bones point more than {REFERENCE_BOUND_DEG:g} degrees from it (worst, in "
                f"degrees: {worst}); name a frame that shows the pose, or make one (docs/bvh.md, "
                f"'Making a reference frame')")

    def _posed_direction(self, j: int, positions: torch.Tensor,
                         world: torch.Tensor) -> torch.Tensor | None:
        """Where source bone j points in a posed frame (Anny axes): towards its first mapped
        child, else any child, else the nearest descendant away from it; a leaf along its End
        Site. From posed positions, so that it holds whatever the joints' rest frames are."""
        parents = self.skeleton.parents
        children = [c for c, p in enumerate(parents) if p == j]
        frontier = [c for c in children if self.skeleton.names[c] in self.mapping]
        frontier = frontier if self._moving(frontier, j, positions) else children
        while frontier:
            steps = self._moving(frontier, j, positions)
            if steps:  # the first mapped child; else the mean of the children (fingers)
                return steps[0] if frontier is not children else torch.stack(steps).mean(0)
            frontier = [d for c in frontier for d, p in enumerate(parents) if p == c]
        tip = self.skeleton.tips.get(self.skeleton.names[j])
        if children or tip is None or np.linalg.norm(tip) < 1e-6:
            return None
        return world[j] @ (self.axes @ torch.as_tensor(tip, dtype=torch.float64))

    @staticmethod
    def _moving(joints: list[int], j: int, positions: torch.Tensor) -> list[torch.Tensor]:
        """The steps from joint j to those of `joints` that do not sit on it."""
        steps = [positions[c] - positions[j] for c in joints]
        return [step for step in steps if float(step.norm()) > 1e-6]

    def _heading(self, positions: torch.Tensor) -> torch.Tensor:
        """The rotation about Z that turns Anny's left (+X) onto the character's left at the
        reference frame: from the mapped thighs (else upper arms); identity without either."""
        source_of = {t: s for s, ts in self.mapping.items() for t in ts}
        for left, right in (("upperleg01.L", "upperleg01.R"), ("upperarm01.L", "upperarm01.R")):
            if left in source_of and right in source_of:
                x, y, _ = (positions[self.skeleton.names.index(source_of[left])]
                           - positions[self.skeleton.names.index(source_of[right])]).tolist()
                if np.hypot(x, y) > 1e-9:
                    c, s = x / np.hypot(x, y), y / np.hypot(x, y)
                    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]],
                                        dtype=torch.float64)
        return torch.eye(3, dtype=torch.float64)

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


def source_direction(skeleton: SourceSkeleton, index: int,
                     mapped: set[str]) -> np.ndarray | None:
    """Rest direction of a source bone: towards its first mapped child, or any child, with a
    non-zero offset; else its tip; None for a bone of zero length."""
    children = [j for j, p in enumerate(skeleton.parents) if p == index]
    for j in children:
        if skeleton.names[j] in mapped and np.linalg.norm(skeleton.offsets[j]) > 1e-6:
            return skeleton.offsets[j]
    moving = [skeleton.offsets[j] for j in children if np.linalg.norm(skeleton.offsets[j]) > 1e-6]
    if moving:  # a hand's fingers: their mean (the first, a thumb, points 70 degrees off)
        return np.mean(moving, axis=0)
    tip = skeleton.tips.get(skeleton.names[index])
    return None if tip is None or np.linalg.norm(tip) < 1e-6 else tip


SPINE_JOINTS = ("spine05", "spine03", "spine01", "neck01", "head")
COLLINEAR_DEG = 10.0  # mapped bones all within this of one line: a degenerate zero pose
UPRIGHT_DEG = 60.0  # the spine further than this from the up axis in the zero pose


def check_rest(skeleton: SourceSkeleton, mapping: dict[str, list[str]], up: np.ndarray) -> None:
    """Refuse a zero pose that cannot be a rest pose, saying which option fixes it.

    With world-aligned rest frames the offsets draw a standing character; a skeleton whose joint
    orientations live in the rotation channels instead draws every bone along its own local axis
    (all along +-X), often with zero-length head and hand ends. Three checks: a mapped bone of
    zero length, all mapped bones on one line, the spine not pointing up.
    """
    mapped = set(mapping)
    directions = {}
    zero = []
    for source, targets in mapping.items():
        if targets[0] == ROOT:
            continue
        direction = source_direction(skeleton, skeleton.names.index(source), mapped)
        if direction is None:
            zero.append(source)
        else:
            directions[source] = direction / np.linalg.norm(direction)
    if zero:
        raise RetargetError(f"mapped bones of zero length in the rest pose ({', '.join(zero)}): "
                            f"no rest direction to retarget from; {REFERENCE_HINT}")
    if len(directions) >= 3:
        stacked = np.stack(list(directions.values()))
        axis = np.linalg.svd(stacked)[2][0]
        off_line = np.linalg.norm(np.cross(stacked, axis), axis=1)
        if off_line.max() < np.sin(np.radians(COLLINEAR_DEG)):
            raise RetargetError(f"the zero pose is degenerate: all {len(directions)} mapped bones "
                                f"lie along one line (the joints' rest frames are not "
                                f"world-aligned); {REFERENCE_HINT}")
    spine = [directions[s] for s, ts in mapping.items() if ts[0] in SPINE_JOINTS
             and s in directions]
    if spine:
        mean = np.sum(spine, axis=0)
        cosine = mean @ up / max(np.linalg.norm(mean), 1e-12)
        if cosine < np.cos(np.radians(UPRIGHT_DEG)):
            angle = np.degrees(np.arccos(np.clip(cosine, -1, 1)))
            raise RetargetError(f"the zero pose is not upright: the mapped spine points "
                                f"{angle:.0f} degrees away from the up axis (check [axes] up; "
                                f"else the rest frames are not world-aligned and you should "
                                f"{REFERENCE_HINT})")


def _canonical_parents(bone_names: list[str], parents) -> dict[str, str | None]:
    """Nearest canonical ancestor of each canonical joint in the anny tree."""
    result = {}
    for joint in CANONICAL_JOINTS:
        p = int(parents[bone_names.index(joint)])
        while p >= 0 and bone_names[p] not in CANONICAL_JOINTS:
            p = int(parents[p])
        result[joint] = bone_names[p] if p >= 0 else None
    return result
