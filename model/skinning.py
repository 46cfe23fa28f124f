"""Skins for engines: 4-influence weights re-fitted over poses, and the humanoid bone map.

Anny gives up to 9 influences per vertex; many engines (three.js, gltfpack, Unity by default)
skin with 4. Keeping the largest 4 and renormalising moves 1,846 vertices, by up to 14.5 mm at
the shoulder and neck. `refit_influences` instead picks, per vertex, the 4 of its bones and the
weights (non-negative, summing to one) that best reproduce the full-weight skinning over a set of
poses, in the least-squares sense.

`HUMANOID_BONES` maps Unity's HumanBodyBones names (with Mixamo's names beside them) to Anny rig
bones. Every canonical pose joint is a humanoid bone, and every other bone turns with its nearest
canonical ancestor, so merging each non-humanoid bone's weights into its nearest humanoid
ancestor-or-self gives the same posed body for every pose the service produces.
"""

import itertools

import numpy as np
import torch

from model.rig import CANONICAL_JOINTS, Rig
from model.rotations import quat_to_matrix

# (Unity HumanBodyBones, Mixamo, Anny bone). Spine's head coincides with Hips' (both at the
# pelvis in the Anny rig: spine05 turns about the root's head); it has to be spine05, a
# canonical joint, for the merged skin to pose exactly.
_CENTRE = [
    ("Hips", "mixamorig:Hips", "root"),
    ("Spine", "mixamorig:Spine", "spine05"),
    ("Chest", "mixamorig:Spine1", "spine03"),
    ("UpperChest", "mixamorig:Spine2", "spine01"),
    ("Neck", "mixamorig:Neck", "neck01"),
    ("Head", "mixamorig:Head", "head"),
]
_SIDE = [  # {S}: Left/Right (Unity, Mixamo), {s}: L/R (Anny)
    ("{S}Eye", "mixamorig:{S}Eye", "eye.{s}"),
    ("{S}Shoulder", "mixamorig:{S}Shoulder", "clavicle.{s}"),
    ("{S}UpperArm", "mixamorig:{S}Arm", "upperarm01.{s}"),
    ("{S}LowerArm", "mixamorig:{S}ForeArm", "lowerarm01.{s}"),
    ("{S}Hand", "mixamorig:{S}Hand", "wrist.{s}"),
    ("{S}UpperLeg", "mixamorig:{S}UpLeg", "upperleg01.{s}"),
    ("{S}LowerLeg", "mixamorig:{S}Leg", "lowerleg01.{s}"),
    ("{S}Foot", "mixamorig:{S}Foot", "foot.{s}"),
    ("{S}Toes", "mixamorig:{S}ToeBase", "toe3-1.{s}"),  # the middle toe carries all five
]
_FINGERS = [("Thumb", "Thumb", 1), ("Index", "Index", 2), ("Middle", "Middle", 3),
            ("Ring", "Ring", 4), ("Little", "Pinky", 5)]
_PHALANGES = ["Proximal", "Intermediate", "Distal"]


def _humanoid_bones() -> list[tuple[str, str, str]]:
    bones = list(_CENTRE)
    for side, s in (("Left", "L"), ("Right", "R")):
        bones += [tuple(x.format(S=side, s=s) for x in row) for row in _SIDE]
        for unity, mixamo, digit in _FINGERS:
            bones += [(f"{side}{unity}{phalanx}", f"mixamorig:{side}Hand{mixamo}{k}",
                       f"finger{digit}-{k}.{s}") for k, phalanx in enumerate(_PHALANGES, 1)]
    return bones


HUMANOID_BONES: list[tuple[str, str, str]] = _humanoid_bones()


def humanoid_map(bone_names: list[str]) -> list[dict]:
    """The humanoid bones the rig has: [{"humanoid", "mixamo", "bone"}], in rig order."""
    index = {name: j for j, name in enumerate(bone_names)}
    rows = [{"humanoid": unity, "mixamo": mixamo, "bone": bone}
            for unity, mixamo, bone in HUMANOID_BONES if bone in index]
    return sorted(rows, key=lambda row: index[row["bone"]])


def humanoid_skeleton(bone_names: list[str], parents: np.ndarray):
    """The humanoid sub-skeleton: (kept, kept_parents, merge_into, names).

    `kept` are the rig indices of the humanoid bones (parents first), `kept_parents` index into
    `kept` (-1 for Hips), `merge_into[j]` is the position in `kept` of bone j's nearest humanoid
    ancestor-or-self, and `names` the bones' HumanBodyBones names.
    """
    parents = np.asarray(parents)
    rows = humanoid_map(bone_names)
    humanoid = {bone_names.index(row["bone"]): row["humanoid"] for row in rows}
    canonical = [bone_names.index(n) if n in bone_names else -1 for n in CANONICAL_JOINTS]
    if not all(j in humanoid for j in canonical):
        raise ValueError("the rig's canonical joints are not all humanoid bones")
    kept = np.array(sorted(humanoid))
    position = {int(j): k for k, j in enumerate(kept)}
    merge_into = np.empty(len(bone_names), dtype=np.int64)
    for j, p in enumerate(parents):  # parents first
        merge_into[j] = position[j] if j in position else merge_into[p]
    kept_parents = np.array([-1 if parents[j] < 0 else merge_into[parents[j]] for j in kept])
    return kept, kept_parents, merge_into, [humanoid[int(j)] for j in kept]


def dense_weights(indices: np.ndarray, weights: np.ndarray, bone_count: int) -> np.ndarray:
    """(V, K) sparse influences -> (V, J) float64 dense weights, duplicates summed."""
    dense = np.zeros((len(indices), bone_count))
    np.add.at(dense, (np.arange(len(indices))[:, None], np.asarray(indices)),
              np.asarray(weights, dtype=np.float64))
    return dense


def truncate(dense: np.ndarray, keep: int) -> tuple[np.ndarray, np.ndarray]:
    """The `keep` largest of (V, J) dense weights, renormalised: (V, keep) bones, float64."""
    bones = np.argsort(-dense, axis=1, kind="stable")[:, :keep]
    kept = np.take_along_axis(dense, bones, axis=1)
    return bones, kept / kept.sum(1, keepdims=True)


def _transforms(rig: Rig, heads: np.ndarray, quats: np.ndarray) -> np.ndarray:
    """(P, J, 3, 4) float64 skinning transforms of one body's rest heads in P poses."""
    with torch.no_grad():
        t = rig.transforms(torch.as_tensor(heads, dtype=torch.float64)[None].expand(
            len(quats), -1, -1), quat_to_matrix(torch.as_tensor(quats, dtype=torch.float64)))
    return t.numpy()


def refit_influences(rest_vertices: np.ndarray, rest_heads: np.ndarray, bone_names: list[str],
                     parents: np.ndarray, skin_indices: np.ndarray, skin_weights: np.ndarray,
                     poses: np.ndarray, keep: int = 4,
                     chunk: int = 128) -> tuple[np.ndarray, np.ndarray]:
    """Per-vertex `keep` bones and weights that best reproduce full-weight skinning over poses.

    `rest_vertices` (V, 3) and `rest_heads` (J, 3) are one body (the template), `poses` (P, C, 4)
    canonical-joint quaternions. For each vertex with more than `keep` influences, every subset
    of `keep` of its bones is solved in closed form (least squares with the weights summing to
    one; the squared error over all poses is a quadratic in the weights, so one (K, K) Gram
    matrix per vertex serves all subsets); subsets with a negative weight are rejected, and the
    renormalised largest `keep` stay a candidate. Returns (V, keep) int64 bones and float64
    weights; vertices with `keep` or fewer influences keep their own weights exactly.
    """
    bone_count = len(bone_names)
    dense = dense_weights(skin_indices, skin_weights, bone_count)
    dense /= dense.sum(1, keepdims=True)
    bones, weights = truncate(dense, keep)
    influence_count = (dense > 0).sum(1)
    many = np.flatnonzero(influence_count > keep)
    if len(many) == 0:
        return bones, weights
    slots = int(influence_count.max())
    cols, full = truncate(dense[many], slots)  # (n, K) each vertex's bones, largest first
    full = full * (np.take_along_axis(dense[many], cols, 1) > 0)
    valid = full > 0
    rig = Rig.from_sparse_weights(bone_names, parents, skin_indices, skin_weights)
    points = np.concatenate([rest_vertices[many], np.ones((len(many), 1))], axis=1)  # (n, 4)
    gram = np.zeros((len(many), slots, slots))
    cross = np.zeros((len(many), slots))
    for start in range(0, len(poses), chunk):
        transforms = _transforms(rig, rest_heads, poses[start:start + chunk])  # (P, J, 3, 4)
        # moved[p, v, k] = T[p, cols[v, k]] x_v: vertex v carried by its k-th bone
        moved = np.einsum("pvkij,vj->pvki", transforms[:, cols], points)
        target = np.einsum("pvki,vk->pvi", moved, full)
        gram += np.einsum("pvki,pvli->vkl", moved, moved)
        cross += np.einsum("pvki,pvi->vk", moved, target)
    subsets = np.array(list(itertools.combinations(range(slots), keep)))  # (S, keep)
    g = gram[:, subsets[:, :, None], subsets[:, None, :]]  # (n, S, keep, keep)
    r = np.take_along_axis(cross[:, None, :], subsets[None], 2)  # (n, S, keep)
    # KKT system of min w'Gw - 2r'w subject to sum(w) = 1, with a tiny ridge for the
    # near-collinear columns of bones that barely move relative to each other.
    kkt = np.zeros(g.shape[:2] + (keep + 1, keep + 1))
    scale = np.trace(g, axis1=2, axis2=3)[..., None, None] / keep
    kkt[..., :keep, :keep] = g + 1e-9 * scale * np.eye(keep)
    kkt[..., :keep, keep] = kkt[..., keep, :keep] = 1.0
    rhs = np.concatenate([r, np.ones(r.shape[:2] + (1,))], axis=2)
    solution = np.linalg.solve(kkt, rhs[..., None])[..., :keep, 0]  # (n, S, keep)
    error = (np.einsum("nsk,nskl,nsl->ns", solution, g, solution)
             - 2 * np.einsum("nsk,nsk->ns", solution, r))
    feasible = (solution >= 0).all(2) & np.take_along_axis(
        valid[:, None, :], subsets[None], 2).all(2)
    truncated = full[:, :keep] / full[:, :keep].sum(1, keepdims=True)  # subset 0: the largest
    truncated_error = (np.einsum("nk,nkl,nl->n", truncated, g[:, 0], truncated)
                       - 2 * np.einsum("nk,nk->n", truncated, r[:, 0]))
    error = np.where(feasible, error, np.inf)
    best = error.argmin(1)
    better = error[np.arange(len(many)), best] < truncated_error
    chosen = subsets[best]
    fitted = np.where(better[:, None], solution[np.arange(len(many)), best], truncated)
    chosen = np.where(better[:, None], chosen, subsets[0])
    bones[many] = np.take_along_axis(cols, chosen, 1)
    weights[many] = fitted / fitted.sum(1, keepdims=True)
    order = np.argsort(-weights, axis=1, kind="stable")  # largest first, as truncation gives
    return np.take_along_axis(bones, order, 1), np.take_along_axis(weights, order, 1)


def skinning_error_mm(rig_reference: Rig, rig_test: Rig, rest_vertices: np.ndarray,
                      rest_heads: np.ndarray, poses: np.ndarray, chunk: int = 256) -> dict:
    """Max and mean vertex distance (mm) between two skins of (B, V, 3) bodies over poses.

    Each body is posed in every pose (B * P posed bodies, in chunks of poses)."""
    worst, total, count = 0.0, 0.0, 0
    rest = torch.as_tensor(np.asarray(rest_vertices, dtype=np.float32))
    heads = torch.as_tensor(np.asarray(rest_heads, dtype=np.float32))
    for b in range(len(rest)):
        for start in range(0, len(poses), chunk):
            quats = torch.as_tensor(np.asarray(poses[start:start + chunk], dtype=np.float32))
            body = rest[b].expand(len(quats), -1, -1)
            head = heads[b].expand(len(quats), -1, -1)
            with torch.no_grad():
                distance = (rig_reference.skin(body, head, quats, on_ground=False)
                            - rig_test.skin(body, head, quats, on_ground=False)).norm(dim=-1)
            worst = max(worst, float(distance.max()))
            total += float(distance.sum())
            count += distance.numel()
    return {"max_mm": worst * 1000.0, "mean_mm": total / count * 1000.0}
