"""Does a pose sink an arm or a leg into the body it is put on, and which outward turn at the
shoulder or hip clears it? Fast enough to run on every served human, measured on that human's own
body (issue 24; `clear_limbs`, served through `HumanModel.clear_of_bodies`).

The capsules of `model.plausibility` stand for a part's average thickness on the mean body, so
on a heavy body a hanging forearm passes them while it lies inside the belly: anny's own
detector (faces of one bone group crossing another's) found 47% of the heaviest third of served
humans with more than 0.5% of their faces crossing. Here each body's torso, thighs and upper
arms are described by their radius profiles: around the part's rest axis, in slices 2 cm high and 32
angular sectors, the largest distance of the part's vertices from the axis. Each slice moves
rigidly with the canonical joint that owns most of its vertices (the spine bends), and a sample
of the arm's surface points moves with its own joints. A point that comes to lie deeper than
DEPTH_M inside a profile is inside the part; a limb with MIN_POINTS such points is sunk.

Everything is per body and per pose (compiled kernels, `model.kernels` style), so a pose is
judged alike alone and in any batch.
"""

from dataclasses import dataclass
from functools import cached_property

import numba
import numpy as np
import torch

from model.plausibility import rotation_vectors
from model.rig import CANONICAL_JOINTS, Rig

_jit = numba.njit(cache=True, nogil=True)
JOINTS = len(CANONICAL_JOINTS)

SLICE_M = 0.02
MAX_SLICES = 48  # 0.96 m: the torso from the hips to the neck, of the tallest body
SECTORS = 32
DEPTH_M = 0.0
MIN_POINTS = 2
GROUP_POINTS = 64  # surface points sampled of each upper arm, forearm and leg
TORSO = ("root", "spine05", "spine03", "spine01")
LEG = ("upperleg01", "lowerleg01")
SHOULDER_CLEARANCE_M = 0.08  # arm points this close to the shoulder joint always touch the torso
# The joint each limb turns at when it is cleared of the body (`clear_limbs`)
LIMB_JOINTS = ("upperarm01.L", "upperleg01.L", "upperarm01.R", "upperleg01.R")
# The outward turns tried, in turn, at the joint of a limb that is sunk, degrees
CLEARING_TURNS = (5.0, 10.0, 15.0, 20.0, 25.0, 30.0)
OWNED = 0.8  # a vertex moves rigidly with its canonical joint when it carries this much weight


def _canonical(name: str) -> int:
    return CANONICAL_JOINTS.index(name)


@dataclass
class PartLayout:
    """Which template vertices make up the torso and thighs, and which arm points are tested;
    built once per template."""

    part_vertices: list[np.ndarray]  # per part (torso, thighs, upper arms): vertex indices
    part_owners: list[np.ndarray]  # per part: each vertex's canonical owner
    axes: np.ndarray  # (K, 2) canonical joints whose rest heads span each part's axis
    points: np.ndarray  # (P,) arm and leg vertex indices
    point_owners: np.ndarray  # (P,) canonical owner of each
    point_parts: np.ndarray  # (P, K) bool: the parts each point is tested against
    point_limbs: np.ndarray  # (P,) the limb of each point, an index into LIMB_JOINTS

    @cached_property
    def part_joints(self) -> np.ndarray:
        """(K, 4) the canonical joints owning each part's vertices, padded with -1."""
        joints = np.full((len(self.part_owners), 4), -1, dtype=np.int64)
        for k, owners in enumerate(self.part_owners):
            found = np.unique(owners)[:4]
            joints[k, :len(found)] = found
        return joints

    @classmethod
    def from_rig(cls, rig: Rig) -> "PartLayout":
        _, bone_owner = rig.canonical_tree()
        onehot = torch.nn.functional.one_hot(bone_owner, len(CANONICAL_JOINTS)).float()
        weight = (rig.skin_weights.cpu() @ onehot).numpy()  # (V, C) weight per canonical joint
        owner, purity = weight.argmax(1), weight.max(1)
        rigid = purity >= OWNED
        torso = np.flatnonzero(np.isin(owner, [_canonical(n) for n in TORSO]))
        parts, owners, axes = [torso], [owner[torso]], [[_canonical("root"),
                                                         _canonical("neck01")]]
        for joint, child in (("upperleg01", "lowerleg01"), ("upperarm01", "lowerarm01")):
            for side in ("L", "R"):
                found = np.flatnonzero(owner == _canonical(f"{joint}.{side}"))
                parts.append(found)
                owners.append(owner[found])
                axes.append([_canonical(f"{joint}.{side}"), _canonical(f"{child}.{side}")])
        # parts: 0 torso, 1-2 thighs, 3-4 upper arms. An arm into the torso, the thighs or the
        # other arm; a forearm into its own upper arm too; a leg into the other thigh.
        points, point_parts, point_limbs = [], [], []
        for side, other in (("L", 1), ("R", 0)):
            groups = ((("upperarm01",), [0, 1, 2, 3 + other]),
                      (("lowerarm01", "wrist"), [0, 1, 2, 3, 4]),
                      (LEG, [1 + other]))
            for names, tested_parts in groups:
                limb = LIMB_JOINTS.index(("upperleg01." if names == LEG else "upperarm01.")
                                         + side)
                found = np.flatnonzero(rigid & np.isin(owner, [_canonical(f"{n}.{side}")
                                                               for n in names]))
                points.append(found[::max(1, len(found) // GROUP_POINTS)][:GROUP_POINTS])
                mask = np.zeros((len(points[-1]), len(parts)), dtype=bool)
                mask[:, tested_parts] = True
                point_parts.append(mask)
                point_limbs.append(np.full(len(points[-1]), limb))
        points = np.concatenate(points)
        return cls(parts, owners, np.array(axes), points, owner[points],
                   np.concatenate(point_parts), np.concatenate(point_limbs))


@dataclass
class BodyProfiles:
    """The per-body arrays the kernel reads, for B bodies (float64)."""

    joint_heads: np.ndarray  # (B, C, 3) rest canonical joint heads
    points: np.ndarray  # (B, P, 3) rest arm points
    tested: np.ndarray  # (B, P) bool: not already touching at rest
    frames: np.ndarray  # (B, K, 4, 3) per part: origin, axis, first and second radial direction
    slices: np.ndarray  # (B, K, S) int64 canonical owner of each slice (-1: none)
    radii: np.ndarray  # (B, K, S, SECTORS) largest radius in each sector

    @cached_property
    def widest(self) -> np.ndarray:
        """(B, K, S) each slice's largest radius: a point beyond it is outside."""
        return np.ascontiguousarray(self.radii.max(-1))


def body_profiles(layout: PartLayout, canonical_heads: torch.Tensor, vertices: torch.Tensor,
                  parents: list[int]) -> BodyProfiles:
    """Profiles of (B, V, 3) rest bodies whose (B, C, 3) canonical joint heads are given."""
    heads = np.ascontiguousarray(canonical_heads.detach().cpu().numpy(), dtype=np.float64)
    verts = np.ascontiguousarray(vertices.detach().cpu().numpy(), dtype=np.float32)
    count = len(verts)
    parts = len(layout.axes)
    base = heads[:, layout.axes[:, 0]]  # (B, K, 3): every part's frame at once
    axis = heads[:, layout.axes[:, 1]] - base
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    side = _cross(axis, np.array([0.0, 1.0, 0.0]))
    side /= np.linalg.norm(side, axis=-1, keepdims=True)
    frames = np.stack([base, axis, side, _cross(axis, side)], 2)  # (B, K, 4, 3)
    slices = np.full((count, parts, MAX_SLICES), -1, dtype=np.int64)
    radii = np.zeros((count, parts, MAX_SLICES, SECTORS))
    for k, part in enumerate(layout.part_vertices):
        _profile(verts, part, layout.part_owners[k], frames[:, k], slices[:, k], radii[:, k])
    points = np.ascontiguousarray(verts[:, layout.points], dtype=np.float64)
    shoulder = heads[:, [_canonical("upperarm01.L"), _canonical("upperarm01.R")]]
    near = np.linalg.norm(points[:, :, None] - shoulder[:, None], axis=-1).min(-1)
    profiles = BodyProfiles(heads, points, near > SHOULDER_CLEARANCE_M, frames, slices, radii)
    rest = np.zeros((count, len(CANONICAL_JOINTS), 3, 3)) + np.eye(3)
    profiles.tested &= ~sunk_points(rest, layout, profiles, parents)  # touching at rest
    return profiles


def sunk_points(rotations: np.ndarray, layout: PartLayout, profiles: BodyProfiles,
                parents: list[int], depth: float = DEPTH_M, bodies: np.ndarray | None = None
                ) -> np.ndarray:
    """(B, P) tested arm and leg points deeper than `depth` inside the torso, a thigh or the
    other upper arm: pose b on body `bodies[b]` of the profiles (body b when None)."""
    bodies = np.arange(len(rotations)) if bodies is None else np.asarray(bodies, np.int64)
    inside = np.zeros((len(rotations), profiles.points.shape[1]), dtype=bool)
    _sunk(np.ascontiguousarray(rotations, dtype=np.float64), bodies,
          np.asarray(parents, np.int64), profiles.joint_heads, profiles.points,
          profiles.tested, layout.point_owners.astype(np.int64), layout.point_parts,
          layout.part_joints, profiles.frames, profiles.slices, profiles.radii, profiles.widest,
          depth, inside)
    return inside


def sunk_limbs(inside: np.ndarray, layout: PartLayout) -> np.ndarray:
    """(B, P) sunk points -> (B, len(LIMB_JOINTS)) how many of each limb's points are sunk."""
    return np.stack([inside[:, layout.point_limbs == limb].sum(1)
                     for limb in range(len(LIMB_JOINTS))], 1)


def outward_axes(canonical_heads: np.ndarray) -> np.ndarray:
    """(B, C, 3) rest canonical joint heads -> (B, len(LIMB_JOINTS), 3) the axis about which a
    positive turn at each limb's joint swings a hanging limb away from the body: side x up,
    `side` the horizontal direction from the other side's joint to this one (Anny axes, Z up)."""
    axes = []
    for joint in LIMB_JOINTS:
        other = joint[:-1] + ("R" if joint.endswith("L") else "L")
        side = canonical_heads[:, _canonical(joint)] - canonical_heads[:, _canonical(other)]
        side[:, 2] = 0.0
        side /= np.linalg.norm(side, axis=1, keepdims=True)
        axes.append(np.stack([side[:, 1], -side[:, 0], np.zeros(len(side))], 1))  # side x up
    return np.stack(axes, 1)


def _cross(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(..., 3) x (..., 3), without np.cross's per-call overhead (tens of microseconds)."""
    u, v = np.broadcast_arrays(u, v)
    return np.stack([u[..., 1] * v[..., 2] - u[..., 2] * v[..., 1],
                     u[..., 2] * v[..., 0] - u[..., 0] * v[..., 2],
                     u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]], -1)


def _turns(axes: np.ndarray, degrees: np.ndarray) -> np.ndarray:
    """(..., 3) unit axes and (...,) angles -> (..., 3, 3) rotation matrices (Rodrigues)."""
    angle = np.radians(degrees)[..., None, None]
    k = np.zeros(axes.shape[:-1] + (3, 3))
    k[..., 0, 1], k[..., 0, 2], k[..., 1, 2] = -axes[..., 2], axes[..., 1], -axes[..., 0]
    k = k - np.swapaxes(k, -1, -2)
    return np.eye(3) + np.sin(angle) * k + (1.0 - np.cos(angle)) * (k @ k)


def turned(rotations: np.ndarray, axes: np.ndarray, degrees: np.ndarray) -> np.ndarray:
    """(B, C, 3, 3) local rotations with each limb's joint turned further by (B, L) degrees
    about its (B, L, 3) outward axis, in its parent's frame (so the limb swings about the
    posed body's own axis)."""
    out = rotations.copy()
    joints = [_canonical(joint) for joint in LIMB_JOINTS]
    out[:, joints] = _turns(axes, degrees) @ rotations[:, joints]
    return out


def clear_limbs(rotations: np.ndarray, layout: PartLayout, profiles: BodyProfiles,
                parents: list[int], limits: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pose b on body b, each sunk limb turned outward at its shoulder or hip by the smallest of
    CLEARING_TURNS that clears it (or, if none does, the one that leaves the fewest of its
    points sunk), inside the (2, C, 3) rotation-vector `limits`. Returns the (B, C, 3, 3)
    rotations and the (B, len(LIMB_JOINTS)) turns in degrees. Row by row: a pose is cleared
    alike in any batch."""
    sunk = sunk_limbs(sunk_points(rotations, layout, profiles, parents), layout) >= MIN_POINTS
    degrees = np.zeros(sunk.shape)
    rows = np.flatnonzero(sunk.any(1))
    if len(rows) == 0:
        return rotations, degrees
    # every turn for every sunk limb of those rows at once: (rows, turns, limbs), turn 0 first
    turns = np.array((0.0, *CLEARING_TURNS))
    tried = np.where(sunk[rows, None, :], turns[None, :, None], 0.0)
    axes = outward_axes(profiles.joint_heads)
    candidates = turned(np.repeat(rotations[rows], len(turns), 0),
                        np.repeat(axes[rows], len(turns), 0), tried.reshape(-1, sunk.shape[1]))
    left = sunk_limbs(sunk_points(candidates, layout, profiles, parents,
                                  bodies=np.repeat(rows, len(turns))), layout)
    left = np.where(left >= MIN_POINTS, left, 0).reshape(tried.shape)  # cleared: 0
    joints = [_canonical(joint) for joint in LIMB_JOINTS]
    vectors = rotation_vectors(torch.from_numpy(candidates[:, joints])).numpy()
    inside = ((vectors >= limits[0, joints]) & (vectors <= limits[1, joints])).all(-1)
    allowed = inside.reshape(tried.shape) | (tried == 0)
    best = np.where(allowed, left, np.iinfo(left.dtype).max).argmin(1)  # the first fewest
    degrees[rows] = turns[best]
    return turned(rotations, axes, degrees), degrees


@_jit
def _profile(vertices, part, owners, frames, slices, radii):
    """Per body: the part's base (its lowest point along the axis), each slice's owner (the
    most common owner of its vertices) and each sector's largest radius."""
    sector_width = 2 * np.pi / radii.shape[2]
    votes = np.zeros((slices.shape[1], JOINTS), dtype=np.int64)
    for b in range(vertices.shape[0]):
        base = np.inf
        for v in part:
            t = 0.0
            for a in range(3):
                t += (vertices[b, v, a] - frames[b, 0, a]) * frames[b, 1, a]
            base = min(base, t)
        for a in range(3):
            frames[b, 0, a] += base * frames[b, 1, a]
        votes[:] = 0
        for n in range(part.shape[0]):
            v = part[n]
            t, x, y = 0.0, 0.0, 0.0
            for a in range(3):
                d = vertices[b, v, a] - frames[b, 0, a]
                t += d * frames[b, 1, a]
                x += d * frames[b, 2, a]
                y += d * frames[b, 3, a]
            s = min(int(t / SLICE_M), slices.shape[1] - 1)
            sector = min(int((np.arctan2(y, x) + np.pi) / sector_width), radii.shape[2] - 1)
            radii[b, s, sector] = max(radii[b, s, sector], np.sqrt(x * x + y * y))
            votes[s, owners[n]] += 1
        for s in range(slices.shape[1]):
            if votes[s].max() > 0:
                slices[b, s] = votes[s].argmax()


@_jit
def _sunk(rotations, bodies, parents, joint_heads, points, tested, point_owners, point_parts,
          part_joints, frames, slices, radii, widest, depth, inside):
    joints = rotations.shape[1]
    world = np.empty((joints, 3, 3))
    heads = np.empty((joints, 3))
    posed = np.empty(3)
    sector_width = 2 * np.pi / radii.shape[3]
    for row in range(rotations.shape[0]):
        b = bodies[row]
        for c in range(joints):
            p = parents[c]
            if p < 0:
                for a in range(3):
                    heads[c, a] = joint_heads[b, c, a]
                    for d in range(3):
                        world[c, a, d] = rotations[row, c, a, d]
                continue
            for a in range(3):
                heads[c, a] = heads[p, a]
                for d in range(3):
                    heads[c, a] += world[p, a, d] * (joint_heads[b, c, d] - joint_heads[b, p, d])
                    world[c, a, d] = (world[p, a, 0] * rotations[row, c, 0, d]
                                      + world[p, a, 1] * rotations[row, c, 1, d]
                                      + world[p, a, 2] * rotations[row, c, 2, d])
        for i in range(points.shape[1]):
            if not tested[b, i]:
                continue
            o = point_owners[i]
            for a in range(3):
                posed[a] = heads[o, a]
                for d in range(3):
                    posed[a] += world[o, a, d] * (points[b, i, d] - joint_heads[b, o, d])
            found = False
            for k in range(frames.shape[1]):
                if found:
                    break
                if not point_parts[i, k]:
                    continue
                for n in range(part_joints.shape[1]):
                    j = part_joints[k, n]
                    if j < 0:
                        break
                    # the point in the rest frame of joint j, relative to the part's base
                    t, x, y = 0.0, 0.0, 0.0
                    for a in range(3):
                        r = joint_heads[b, j, a] - frames[b, k, 0, a]
                        for d in range(3):
                            r += world[j, d, a] * (posed[d] - heads[j, d])
                        t += r * frames[b, k, 1, a]
                        x += r * frames[b, k, 2, a]
                        y += r * frames[b, k, 3, a]
                    s = int(np.floor(t / SLICE_M))
                    if s < 0 or s >= slices.shape[2] or slices[b, k, s] != j:
                        continue
                    r = np.sqrt(x * x + y * y)
                    if r >= widest[b, k, s] - depth:
                        continue
                    sector = min(int((np.arctan2(y, x) + np.pi) / sector_width),
                                 radii.shape[3] - 1)
                    if r < radii[b, k, s, sector] - depth:
                        found = True
                        break
            inside[row, i] = found
