"""GLB (binary glTF 2.0) encoding of humans, shapes and morph sequences, in plain numpy.

Anny is Z-up, the body facing -Y, its left at +X; glTF is Y-up, a character facing +Z. Points
convert once, on export, with the proper rotation M = [[1, 0, 0], [0, 0, 1], [0, -1, 0]]:
(x, y, z) -> (x, z, -y); a quaternion (w, v) becomes (w, M v), stored (x, y, z, w) in glTF.

A `GlbTemplate` is built once per bundle and pre-encodes what every file of that topology shares
(triangle indices, JOINTS_0/1, WEIGHTS_0/1); a request encodes only its bodies' positions, normals,
skeleton nodes and inverse bind matrices. A human is one skinned mesh whose skin joints are its own
skeleton nodes: the mesh carries the rest body (the bind pose) and the nodes carry the pose, so an
engine shows the posed body and can re-animate it.
"""

import math
import struct
from dataclasses import dataclass, field

import numpy as np
import orjson
import scipy.sparse

from model.rig import CANONICAL_JOINTS

GENERATOR = "dspp-humans"
SPACING_M = 0.8  # distance between neighbours when a file holds several bodies, along +X
FPS = 10.0  # keyframes per second of a morph sequence
MAX_INFLUENCES = 8  # glTF takes joints in sets of 4; two sets keep 8 of anny's up to 9

ANNY_TO_GLTF = np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]], dtype=np.float32)

_MAGIC, _VERSION = 0x46546C67, 2
_CHUNK_JSON, _CHUNK_BIN = 0x4E4F534A, 0x004E4942
_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963
_UNSIGNED_BYTE, _UNSIGNED_SHORT, _UNSIGNED_INT, _FLOAT = 5121, 5123, 5125, 5126
_COMPONENT_TYPES = {np.dtype(np.uint8): _UNSIGNED_BYTE, np.dtype(np.uint16): _UNSIGNED_SHORT,
                    np.dtype(np.uint32): _UNSIGNED_INT, np.dtype(np.float32): _FLOAT}
_TYPES = {1: "SCALAR", 3: "VEC3", 4: "VEC4", 16: "MAT4"}
_MATERIAL = {"name": "skin", "pbrMetallicRoughness": {
    "baseColorFactor": [0.8, 0.62, 0.52, 1.0], "metallicFactor": 0.0, "roughnessFactor": 0.7}}


@dataclass
class HumanGeometry:
    """One body to encode, in Anny axes and metres.

    `pose_quats` are the (C, 4) canonical-joint rotations (w, x, y, z) in the order of
    `model.rig.CANONICAL_JOINTS`; None is the rest pose. `bone_heads` are the (J, 3) rest bone
    heads; shapes do not need them. `extras` (measurements, seed, ...) go into the node's extras.
    """

    rest_vertices: np.ndarray
    bone_heads: np.ndarray | None = None
    pose_quats: np.ndarray | None = None
    extras: dict = field(default_factory=dict)


def to_gltf_axes(points: np.ndarray) -> np.ndarray:
    """(..., 3) Anny-axes points -> float32 glTF axes: (x, y, z) -> (x, z, -y)."""
    points = _numpy(points)
    out = np.empty(points.shape, dtype=np.float32)
    out[..., 0] = points[..., 0]
    out[..., 1] = points[..., 2]
    out[..., 2] = -points[..., 1]
    return out


def quats_to_gltf(quats: np.ndarray) -> np.ndarray:
    """(..., 4) Anny-axes (w, x, y, z) -> normalised float64 glTF-axes (x, y, z, w), w >= 0."""
    q = np.asarray(_numpy(quats), dtype=np.float64)
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    if (norm < 1e-6).any():
        raise ValueError("pose_quats: a zero quaternion is no rotation")
    q = q / norm
    q = np.where(q[..., :1] < 0, -q, q)
    return np.stack([q[..., 1], q[..., 3], -q[..., 2], q[..., 0]], axis=-1)


class GlbTemplate:
    """What every GLB of one template topology shares, encoded once.

    Of anny's up to 9 influences per vertex it keeps the largest 8 (JOINTS_0/WEIGHTS_0 and
    JOINTS_1/WEIGHTS_1), renormalised so that each vertex's float32 weights sum to one; unused
    slots get joint 0 and weight 0, as the validator asks.
    """

    def __init__(self, faces, skin_indices, skin_weights, bone_parents, bone_names):
        faces = _numpy(faces).astype(np.int64)
        skin_indices = _numpy(skin_indices).astype(np.int64)
        skin_weights = _numpy(skin_weights).astype(np.float64)
        self.bone_names = [str(name) for name in bone_names]
        self.parents = _numpy(bone_parents).astype(np.int64)
        self.vertex_count = len(skin_indices)
        self.bone_count = len(self.bone_names)
        self.face_count = len(faces)
        self.skin_indices, self.skin_weights = skin_indices, skin_weights
        self._check_skeleton()
        missing = [name for name in CANONICAL_JOINTS if name not in self.bone_names]
        if missing:
            raise ValueError(f"the template has no bone {missing[0]!r} of the canonical joints")
        self.canonical_bones = np.array([self.bone_names.index(n) for n in CANONICAL_JOINTS])
        self.root = int(np.flatnonzero(self.parents < 0)[0])
        self.children = [np.flatnonzero(self.parents == j).tolist() for j in range(self.bone_count)]
        self.corners = np.ascontiguousarray(faces.T)  # (3, F) for normals
        self.incidence = corner_incidence(self.corners, self.vertex_count)
        self.joints, self.weights = truncate_influences(skin_indices, skin_weights, self.bone_count)
        # The truncated weights as a sparse (V, J) matrix, for the ground height of a posed body.
        vertex, slot = np.nonzero(self.weights > 0)
        self.skin_matrix = scipy.sparse.csr_matrix(
            (self.weights[vertex, slot], (vertex, self.joints[vertex, slot])),
            shape=(self.vertex_count, self.bone_count))
        self._kinematics()
        index_dtype = np.uint16 if self.vertex_count < 2**16 else np.uint32
        joint_dtype = np.uint8 if self.bone_count <= 2**8 else np.uint16
        self.indices = np.ascontiguousarray(faces.reshape(-1).astype(index_dtype))
        self.joint_sets = [np.ascontiguousarray(self.joints[:, k:k + 4].astype(joint_dtype))
                           for k in range(0, MAX_INFLUENCES, 4)]
        self.weight_sets = [np.ascontiguousarray(self.weights[:, k:k + 4])
                            for k in range(0, MAX_INFLUENCES, 4)]
        self._rigs = None

    @classmethod
    def from_assets(cls, assets: dict, bone_names) -> "GlbTemplate":
        """From a bundle's assets (or a shape data set's template dict) and its bone names."""
        return cls(assets["faces"], assets["skin_indices"], assets["skin_weights"],
                   assets["bone_parents"], bone_names)

    @classmethod
    def from_bundle(cls, bundle) -> "GlbTemplate":
        return cls.from_assets(bundle.assets, bundle.manifest["bone_names"])

    def _check_skeleton(self):
        if len(self.parents) != self.bone_count:
            raise ValueError(f"{len(self.parents)} bone parents for {self.bone_count} bone names")
        if (self.parents < 0).sum() != 1:
            raise ValueError("the skeleton must have exactly one root bone")
        if (self.parents >= np.arange(self.bone_count)).any():
            raise ValueError("bones must be ordered parents first")

    def _kinematics(self):
        """What posing needs when only the canonical joints rotate: each bone turns with its
        nearest canonical ancestor-or-self (`turns_with`, C for none), the canonical joints'
        own hierarchy level by level, and the (J, J) path matrix (bone j sums the offsets of
        the bones from the root down to j)."""
        canonical = {int(bone): c for c, bone in enumerate(self.canonical_bones)}
        self.turns_with = np.full(self.bone_count, len(canonical))
        self.path = np.zeros((self.bone_count, self.bone_count))
        canonical_parent = np.full(len(canonical), -1)
        for j, p in enumerate(self.parents):  # parents first
            if p >= 0:
                self.path[j] = self.path[p]
                self.turns_with[j] = self.turns_with[p]
            self.path[j, j] = 1.0
            if j in canonical:
                canonical_parent[canonical[j]] = -1 if p < 0 else self.turns_with[p]
                self.turns_with[j] = canonical[j]
        depth = np.zeros(len(canonical), dtype=int)
        for c in np.argsort(self.canonical_bones):  # parents first
            parent = canonical_parent[c]
            depth[c] = 0 if parent in (-1, len(canonical)) else depth[parent] + 1
        self.canonical_levels = [(np.flatnonzero(depth == d), canonical_parent[depth == d])
                                 for d in range(1, depth.max() + 1)]
        self.canonical_roots = np.flatnonzero(depth == 0)

    def rigs(self):
        """`model.rig.Rig`s with the full and with the truncated weights (built on first use)."""
        if self._rigs is None:
            from model.rig import Rig

            self._rigs = (
                Rig.from_sparse_weights(self.bone_names, self.parents, self.skin_indices,
                                        self.skin_weights),
                Rig.from_sparse_weights(self.bone_names, self.parents, self.joints, self.weights))
        return self._rigs


def truncate_influences(indices: np.ndarray, weights: np.ndarray, bone_count: int,
                        keep: int = MAX_INFLUENCES) -> tuple[np.ndarray, np.ndarray]:
    """The `keep` largest influences per vertex: (V, keep) joints and float32 weights.

    Duplicated bones are merged first. The float32 rounding residual of the renormalised weights
    is added to the largest one, so that each row sums to one to float32 precision.
    """
    dense = np.zeros((len(indices), bone_count))
    np.add.at(dense, (np.arange(len(indices))[:, None], indices), weights)
    joints = np.argsort(-dense, axis=1, kind="stable")[:, :keep]
    kept = np.take_along_axis(dense, joints, axis=1)
    kept = kept / kept.sum(1, keepdims=True)
    joints = np.where(kept > 0, joints, 0)
    kept = kept.astype(np.float32)
    residual = 1.0 - kept.sum(1, dtype=np.float64)
    kept[:, 0] += residual.astype(np.float32)
    return joints, kept


def truncation_error_mm(template: GlbTemplate, rest_vertices, bone_heads, pose_quats) -> dict:
    """The skinning error of keeping 8 of the up to 9 influences per vertex.

    Poses (B, V, 3) rest bodies with (B, J, 3) rest heads and (B, C, 4) poses (or one body
    without the batch axis) through `model.rig.Rig` with the full and with the truncated
    weights; returns the max and mean vertex distance in mm.
    """
    import torch

    full, truncated = template.rigs()
    tensors = [torch.as_tensor(np.asarray(_numpy(a), dtype=np.float32))
               for a in (rest_vertices, bone_heads, pose_quats)]
    if tensors[0].dim() == 2:
        tensors = [t[None] for t in tensors]
    with torch.no_grad():
        reference = full.skin(*tensors, on_ground=False)
        kept = truncated.skin(*tensors, on_ground=False)
    distance_mm = (reference - kept).norm(dim=-1) * 1000.0
    return {"max_mm": float(distance_mm.max()), "mean_mm": float(distance_mm.mean())}


# ---- per-body geometry ----------------------------------------------------------------------

def corner_incidence(corners: np.ndarray, vertex_count: int) -> scipy.sparse.csr_matrix:
    """The (V, F) float64 matrix with a 1 where a vertex is a corner of a face."""
    faces = np.tile(np.arange(corners.shape[1]), 3)
    ones = np.ones(corners.size)
    return scipy.sparse.csr_matrix((ones, (corners.reshape(-1), faces)),
                                   shape=(vertex_count, corners.shape[1]))


def vertex_normals(vertices: np.ndarray, template: GlbTemplate) -> np.ndarray:
    """Area-weighted unit vertex normals (V, 3) float32; +Y where a vertex has no area.

    Per-coordinate (3, F) planes of face normals, summed onto the vertices by the sparse
    incidence matrix in float64 (in face order, as np.bincount did: the same bits, faster).
    Normalised in float64, so that the float32 normals are unit to ~1e-7.
    """
    planes = np.take(np.ascontiguousarray(vertices.T), template.corners, axis=1)  # (3, 3, F)
    u, w = planes[:, 1] - planes[:, 0], planes[:, 2] - planes[:, 0]
    faces = (u[1] * w[2] - u[2] * w[1], u[2] * w[0] - u[0] * w[2], u[0] * w[1] - u[1] * w[0])
    count = template.vertex_count
    sums = [template.incidence @ n.astype(np.float64) for n in faces]
    length = np.sqrt(sums[0] * sums[0] + sums[1] * sums[1] + sums[2] * sums[2])
    area = length > 1e-30
    inverse = np.divide(1.0, length, out=np.zeros_like(length), where=area)
    normals = np.empty((count, 3), dtype=np.float32)
    for c in range(3):
        normals[:, c] = sums[c] * inverse
    if not area.all():
        normals[~area] = (0.0, 1.0, 0.0)
    return normals


def quat_matrices(q: np.ndarray) -> np.ndarray:
    """(N, 4) unit quaternions (x, y, z, w) -> (N, 3, 3) rotation matrices."""
    x, y, z, w = q.T
    return np.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
        2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
        2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
    ], axis=1).reshape(-1, 3, 3)


def posed_lowest_y(template: GlbTemplate, vertices: np.ndarray, heads: np.ndarray,
                   rotations: np.ndarray) -> float:
    """The lowest y of the skinned body (glTF axes, root left in place), with the truncated
    weights the engines use. `rotations` are the (C, 3, 3) local rotations of the canonical
    joints (every other bone keeps its rest orientation relative to its parent).

    Forward kinematics over the canonical joints only, then each vertex's blended vertical row
    (x, y, z, 1) through the sparse (V, J) weights: ~2.5 influences per vertex, in C.
    """
    world = np.empty((len(rotations) + 1, 3, 3))
    world[-1] = np.eye(3)
    world[template.canonical_roots] = rotations[template.canonical_roots]
    for joints, parents in template.canonical_levels:
        world[joints] = world[parents] @ rotations[joints]
    bone_world = world[template.turns_with]  # (J, 3, 3)
    steps = np.einsum("jab,jb->ja", bone_world[np.maximum(template.parents, 0)],
                      heads - heads[np.maximum(template.parents, 0)])
    steps[template.root] = heads[template.root]
    posed = template.path @ steps
    vertical = np.empty((template.bone_count, 4), dtype=np.float32)  # y = row . (x, y, z, 1)
    vertical[:, :3] = bone_world[:, 1]
    vertical[:, 3] = posed[:, 1] - np.einsum("ji,ji->j", bone_world[:, 1], heads)
    rows = template.skin_matrix @ vertical  # (V, 4)
    heights = (rows[:, 0] * vertices[:, 0] + rows[:, 1] * vertices[:, 1]
               + rows[:, 2] * vertices[:, 2] + rows[:, 3])
    return float(heights.min())


# ---- the GLB container ----------------------------------------------------------------------

class _Builder:
    """Collects bufferViews and accessors over one buffer, every view 4-byte aligned."""

    def __init__(self):
        self.chunks, self.length = [], 0
        self.views, self.accessors = [], []

    def view(self, array: np.ndarray, target: int | None = None) -> int:
        data = memoryview(np.ascontiguousarray(array)).cast("B")
        view = {"buffer": 0, "byteOffset": self.length, "byteLength": data.nbytes}
        if target is not None:
            view["target"] = target
        self.views.append(view)
        self.chunks.append(data)
        self.length += data.nbytes
        if self.length % 4:
            self.chunks.append(b"\0" * (-self.length % 4))
            self.length += -self.length % 4
        return len(self.views) - 1

    def accessor(self, array: np.ndarray, target: int | None = None, bounds: bool = False,
                 view: int | None = None) -> int:
        """An accessor over `array` (N, width) or (N,), in a new view unless one is given."""
        width = math.prod(array.shape[1:])
        accessor = {"bufferView": self.view(array, target) if view is None else view,
                    "componentType": _COMPONENT_TYPES[array.dtype], "count": len(array),
                    "type": _TYPES[width]}
        if bounds:  # per component, over contiguous planes: reducing axis 0 of (N, 3) is slow
            planes = np.ascontiguousarray(array.reshape(len(array), width).T)
            accessor["min"] = planes.min(1).tolist()
            accessor["max"] = planes.max(1).tolist()
        self.accessors.append(accessor)
        return len(self.accessors) - 1

    def glb(self, gltf: dict) -> bytes:
        gltf = {"asset": {"version": "2.0", "generator": GENERATOR}, **gltf,
                "buffers": [{"byteLength": self.length}],
                "bufferViews": self.views, "accessors": self.accessors}
        # orjson: twenty times faster than json.dumps on the 104 skeleton nodes
        text = orjson.dumps(gltf, default=_json_default, option=orjson.OPT_SERIALIZE_NUMPY)
        text += b" " * (-len(text) % 4)
        total = 12 + 8 + len(text) + 8 + self.length
        return b"".join([struct.pack("<III", _MAGIC, _VERSION, total),
                         struct.pack("<II", len(text), _CHUNK_JSON), text,
                         struct.pack("<II", self.length, _CHUNK_BIN), *self.chunks])


def _json_default(value):
    if hasattr(value, "tolist"):  # torch tensors (orjson writes numpy values itself)
        return value.tolist()
    raise TypeError(f"extras value of type {type(value).__name__} is not JSON serialisable")


def _numpy(value) -> np.ndarray:
    if hasattr(value, "detach"):  # a torch tensor, wherever it lives
        value = value.detach().cpu().numpy()
    return np.asarray(value)


def _check(array, shape: tuple, what: str) -> np.ndarray:
    array = _numpy(array)
    if array.shape != shape:
        if what == "vertices" and array.ndim >= 2:
            raise ValueError(f"{what}: the template has {shape[-2]} vertices, got "
                             f"{array.shape[-2]} (shape {list(array.shape)})")
        raise ValueError(f"{what}: expected shape {list(shape)}, got {list(array.shape)}")
    if not np.isfinite(array).all():
        raise ValueError(f"{what}: NaN or infinite values")
    return array


def _check_count(bodies):
    if len(bodies) == 0:
        raise ValueError("nothing to encode: no bodies given")


def _offsets(count: int) -> np.ndarray:
    """X positions of `count` bodies side by side, centred on x = 0."""
    return (np.arange(count) - (count - 1) / 2.0) * SPACING_M


# ---- files ----------------------------------------------------------------------------------

def encode_humans(template: GlbTemplate, bodies: list[HumanGeometry]) -> bytes:
    """Posed, rigged humans side by side in one scene, each standing on y = 0.

    Each human is a scene root node holding its skinned mesh (extras on it) plus the root of its
    own skeleton; the indices, joints and weights views are shared by all humans of the file.
    """
    _check_count(bodies)
    builder = _Builder()
    shared = _shared_skin_attributes(template, builder)
    nodes, meshes, skins, scene = [], [], [], []
    for body, x_offset in zip(bodies, _offsets(len(bodies))):
        _add_human(template, builder, shared, body, x_offset, nodes, meshes, skins, scene)
    return builder.glb({"scene": 0, "scenes": [{"nodes": scene}], "nodes": nodes,
                        "meshes": meshes, "skins": skins, "materials": [_MATERIAL]})


def _shared_skin_attributes(template: GlbTemplate, builder: _Builder) -> dict:
    attributes = {}
    for k, (joints, weights) in enumerate(zip(template.joint_sets, template.weight_sets)):
        attributes[f"JOINTS_{k}"] = builder.accessor(joints, _ARRAY_BUFFER)
        attributes[f"WEIGHTS_{k}"] = builder.accessor(weights, _ARRAY_BUFFER)
    return {"attributes": attributes,
            "indices": builder.accessor(template.indices, _ELEMENT_ARRAY_BUFFER)}


def _add_human(template, builder, shared, body, x_offset, nodes, meshes, skins, scene):
    count, bones = template.vertex_count, template.bone_count
    rest = to_gltf_axes(_check(body.rest_vertices, (count, 3), "vertices"))
    if body.bone_heads is None:
        raise ValueError("a human needs its rest bone heads")
    heads = to_gltf_axes(_check(body.bone_heads, (bones, 3), "bone_heads")).astype(np.float64)
    quats = np.zeros((bones, 4))
    quats[:, 3] = 1.0
    if body.pose_quats is not None:
        pose = _check(body.pose_quats, (len(CANONICAL_JOINTS), 4), "pose_quats")
        quats[template.canonical_bones] = quats_to_gltf(pose)
    lowest = posed_lowest_y(template, rest, heads, quat_matrices(quats[template.canonical_bones]))

    base = len(nodes)
    translations = heads - heads[np.maximum(template.parents, 0)]
    translations[template.root] = heads[template.root] + (x_offset, -lowest, 0.0)
    posed = np.zeros(bones, dtype=bool)
    if body.pose_quats is not None:
        posed[template.canonical_bones] = True
    for j, name in enumerate(template.bone_names):
        node = {"name": name, "translation": translations[j].tolist()}
        if posed[j]:
            node["rotation"] = quats[j].tolist()
        if template.children[j]:
            node["children"] = [base + c for c in template.children[j]]
        nodes.append(node)

    inverse_bind = np.tile(np.eye(4, dtype=np.float32).reshape(16), (bones, 1))
    inverse_bind[:, 12:15] = -heads  # column-major: the translation is the last column
    skins.append({"joints": list(range(base, base + bones)),
                  "skeleton": base + template.root,
                  "inverseBindMatrices": builder.accessor(inverse_bind)})
    attributes = {"POSITION": builder.accessor(rest, _ARRAY_BUFFER, bounds=True),
                  "NORMAL": builder.accessor(vertex_normals(rest, template), _ARRAY_BUFFER),
                  **shared["attributes"]}
    name = f"human_{len(meshes)}"
    meshes.append({"name": name, "primitives": [
        {"attributes": attributes, "indices": shared["indices"], "material": 0}]})
    nodes.append({"name": name, "mesh": len(meshes) - 1, "skin": len(skins) - 1,
                  "extras": body.extras})
    scene += [base + template.root, len(nodes) - 1]


def encode_shapes(template: GlbTemplate, bodies: list[HumanGeometry]) -> bytes:
    """Rest-pose bodies (no skin) side by side, each on y = 0 through its node's translation;
    the mesh keeps the rest vertices in glTF axes."""
    _check_count(bodies)
    builder = _Builder()
    indices = builder.accessor(template.indices, _ELEMENT_ARRAY_BUFFER)
    nodes, meshes = [], []
    for body, x_offset in zip(bodies, _offsets(len(bodies))):
        rest = to_gltf_axes(_check(body.rest_vertices, (template.vertex_count, 3), "vertices"))
        attributes = {"POSITION": builder.accessor(rest, _ARRAY_BUFFER, bounds=True),
                      "NORMAL": builder.accessor(vertex_normals(rest, template), _ARRAY_BUFFER)}
        lowest = builder.accessors[attributes["POSITION"]]["min"][1]
        name = f"shape_{len(meshes)}"
        meshes.append({"name": name, "primitives": [
            {"attributes": attributes, "indices": indices, "material": 0}]})
        nodes.append({"name": name, "mesh": len(meshes) - 1, "extras": body.extras,
                      "translation": [float(x_offset), -lowest, 0.0]})
    return builder.glb({"scene": 0, "scenes": [{"nodes": list(range(len(nodes)))}],
                        "nodes": nodes, "meshes": meshes, "materials": [_MATERIAL]})


def encode_morph_sequence(template: GlbTemplate, frames, extras: dict | None = None,
                          fps: float = FPS) -> bytes:
    """A sequence of (S, V, 3) bodies (Anny axes, rest or posed) as one mesh with morph targets.

    Each frame is put on the ground. The base mesh is frame 0 and target k - 1 holds the
    displacement (POSITION and NORMAL) of frame k; a LINEAR animation of the node's weights
    plays the frames at `fps` (keyframe k: weight 1 on frame k's target, 0 elsewhere; keyframe 0
    all zero), so that between keyframes the body blends linearly from one frame to the next.
    """
    frames = _numpy(frames)
    if frames.ndim != 3 or len(frames) < 2:
        raise ValueError(f"frames: expected (S >= 2, V, 3), got shape {list(frames.shape)}")
    frames = to_gltf_axes(_check(frames, (len(frames), template.vertex_count, 3), "vertices"))
    frames[..., 1] -= frames[..., 1].min(axis=1, keepdims=True)
    normals = np.stack([vertex_normals(frame, template) for frame in frames])
    builder = _Builder()
    attributes = {"POSITION": builder.accessor(frames[0], _ARRAY_BUFFER, bounds=True),
                  "NORMAL": builder.accessor(normals[0], _ARRAY_BUFFER)}
    targets = [{"POSITION": builder.accessor(frames[k] - frames[0], _ARRAY_BUFFER, bounds=True),
                "NORMAL": builder.accessor(normals[k] - normals[0], _ARRAY_BUFFER)}
               for k in range(1, len(frames))]
    names = [f"frame_{k}" for k in range(1, len(frames))]
    times = (np.arange(len(frames)) / fps).astype(np.float32)
    weights = np.eye(len(frames), len(targets), k=-1, dtype=np.float32).reshape(-1)
    sampler = {"input": builder.accessor(times, bounds=True), "output": builder.accessor(weights),
               "interpolation": "LINEAR"}
    mesh = {"name": "sequence", "weights": [0.0] * len(targets), "extras": {"targetNames": names},
            "primitives": [{"attributes": attributes, "targets": targets, "material": 0,
                            "indices": builder.accessor(template.indices, _ELEMENT_ARRAY_BUFFER)}]}
    animation = {"name": "sequence", "samplers": [sampler],
                 "channels": [{"sampler": 0, "target": {"node": 0, "path": "weights"}}]}
    node = {"name": "sequence", "mesh": 0, "extras": {**(extras or {}), "fps": fps}}
    return builder.glb({"scene": 0, "scenes": [{"nodes": [0]}], "nodes": [node],
                        "meshes": [mesh], "animations": [animation], "materials": [_MATERIAL]})
