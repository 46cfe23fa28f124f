"""GLB (binary glTF 2.0) encoding of humans, shapes and morph sequences, in plain numpy.

Anny is Z-up, the body facing -Y, its left at +X; glTF is Y-up, a character facing +Z. Points
convert once, on export, with the proper rotation M = [[1, 0, 0], [0, 0, 1], [0, -1, 0]]:
(x, y, z) -> (x, z, -y); a quaternion (w, v) becomes (w, M v), stored (x, y, z, w) in glTF.

A `GlbTemplate` is built once per bundle and pre-encodes what every file of that topology shares
(triangle indices, texture coordinates, JOINTS/WEIGHTS); a request encodes only its bodies'
positions, normals, skeleton nodes and inverse bind matrices. A human is one skinned mesh whose
skin joints are its own skeleton nodes: the mesh carries the rest body (the bind pose) and the
nodes carry the pose, so an engine shows the posed body and can re-animate it.

Vertices: the template's UV seams are split (engines take one UV per vertex), so a GLB has more
vertices than the template (14,898 for Anny's 13,718). The first ones are the template's, in its
order; each seam copy follows, and the custom attribute `_TEMPLATE_INDEX` (FLOAT SCALAR: the glTF
spec forbids UNSIGNED_INT for custom attributes; floats are exact below 2^24) gives every vertex
its template index, in every variant (meshopt and Draco reorder the vertices).
"""

import math
import struct
from dataclasses import dataclass, field

import numpy as np
import orjson
import scipy.sparse
import torch

from model import bulk, kernels
from model.geometry import vertex_normals as _vertex_normals
from model.rig import CANONICAL_JOINTS, canonical_transforms, canonical_tree
from model.rotations import quat_to_matrix
from model.skinning import dense_weights, humanoid_map, humanoid_skeleton

GENERATOR = "dspp-humans"
SPACING_M = 0.8  # distance between neighbours of a morph-free file of rest shapes, along +X
# Crowds: the bodies' posed bounding boxes are kept this far apart along X (and Z between grid
# rows), so no two meshes come closer than 5 cm; the extra centimetre covers Draco's 14-bit
# positions (0.1 mm) and any float rounding.
CLEARANCE_M = 0.06
FPS = 10.0  # keyframes per second of a morph sequence
MAX_INFLUENCES = 8  # glTF takes joints in sets of 4; two sets keep 8 of anny's up to 9
TEMPLATE_INDEX = "_TEMPLATE_INDEX"

INFLUENCES = (4, 8)
SKELETONS = ("full", "humanoid")
LAYOUTS = ("row", "grid")
COMPRESSIONS = ("none", "quantize", "meshopt", "draco")

ANNY_TO_GLTF = np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]], dtype=np.float32)

_MAGIC, _VERSION = 0x46546C67, 2
_CHUNK_JSON, _CHUNK_BIN = 0x4E4F534A, 0x004E4942
_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963
_BYTE, _UNSIGNED_BYTE, _UNSIGNED_SHORT, _UNSIGNED_INT, _FLOAT = 5120, 5121, 5123, 5125, 5126
_COMPONENT_TYPES = {np.dtype(np.int8): _BYTE, np.dtype(np.uint8): _UNSIGNED_BYTE,
                    np.dtype(np.uint16): _UNSIGNED_SHORT, np.dtype(np.uint32): _UNSIGNED_INT,
                    np.dtype(np.float32): _FLOAT}
_TYPES = {1: "SCALAR", 2: "VEC2", 3: "VEC3", 4: "VEC4", 16: "MAT4"}
_MATERIAL = {"name": "skin", "pbrMetallicRoughness": {
    "baseColorFactor": [0.8, 0.62, 0.52, 1.0], "metallicFactor": 0.0, "roughnessFactor": 0.7}}
_QUANTIZATION, _MESHOPT, _DRACO = ("KHR_mesh_quantization", "EXT_meshopt_compression",
                                   "KHR_draco_mesh_compression")


@dataclass(frozen=True)
class GlbOptions:
    """How to write a file: skin influences (4 or 8), skeleton (`full`: the 104-bone rig;
    `humanoid`: only the humanoid bones, the others' weights merged into them), layout of several
    bodies (`row` along +X, `grid` of rows), compression (`none`, `quantize`:
    KHR_mesh_quantization, `meshopt`: quantized plus EXT_meshopt_compression, `draco`:
    KHR_draco_mesh_compression)."""

    influences: int = 8
    skeleton: str = "full"
    layout: str = "row"
    compress: str = "none"

    def __post_init__(self):
        for name, allowed in (("influences", INFLUENCES), ("skeleton", SKELETONS),
                              ("layout", LAYOUTS), ("compress", COMPRESSIONS)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name} must be one of {list(allowed)}, "
                                 f"got {getattr(self, name)!r}")


DEFAULT_OPTIONS = GlbOptions()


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
    flat = np.ascontiguousarray(points.reshape(-1, 3))
    return kernels.gltf_axes(flat, np.empty(flat.shape, np.float32)).reshape(points.shape)


def quats_to_gltf(quats: np.ndarray) -> np.ndarray:
    """(..., 4) Anny-axes (w, x, y, z) -> normalised float64 glTF-axes (x, y, z, w), w >= 0."""
    q = np.asarray(_numpy(quats), dtype=np.float64)
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    if (norm < 1e-6).any():
        raise ValueError("pose_quats: a zero quaternion is no rotation")
    q = q / norm
    q = np.where(q[..., :1] < 0, -q, q)
    return np.stack([q[..., 1], q[..., 3], -q[..., 2], q[..., 0]], axis=-1)


# ---- the template: vertices, skins --------------------------------------------------------

@dataclass
class VertexOrder:
    """glTF vertices over the template: `vertex` (N,) the template vertex of each, `texcoords`
    (N, 2) float32 glTF UVs (origin top left) or None, `indices` (3F,) the corners."""

    vertex: np.ndarray
    texcoords: np.ndarray | None
    indices: np.ndarray
    template_index: np.ndarray = field(init=False)
    kept: int = field(init=False)  # the first `kept` glTF vertices are template vertices 0, 1, ...

    def __post_init__(self):
        self.template_index = np.ascontiguousarray(self.vertex.astype(np.float32))
        moved = np.flatnonzero(self.vertex != np.arange(len(self.vertex)))
        self.kept = int(moved[0]) if len(moved) else len(self.vertex)

    def gather(self, values: np.ndarray) -> np.ndarray:
        """(V, ...) values per template vertex -> per glTF vertex, `values[vertex]`; the leading
        run in template order is copied whole (indexing every row took 0.18 ms a body, this 0.012)."""
        moved = np.take(values, self.vertex[self.kept:], axis=0)
        return np.concatenate([values[:self.kept], moved]) if self.kept else moved


def split_seams(faces: np.ndarray, uvs: np.ndarray, face_uvs: np.ndarray) -> VertexOrder:
    """One glTF vertex per distinct (template vertex, UV) pair of the faces' corners.

    Template vertex i stays vertex i (with the UV of its smallest UV index); the other pairs, seam
    copies, follow in (vertex, UV index) order. The UVs are flipped to glTF's top-left origin
    (Anny's are MakeHuman's OBJ UVs, origin bottom left).
    """
    vertex_count = int(faces.max()) + 1
    keys = faces.reshape(-1).astype(np.int64) * len(uvs) + face_uvs.reshape(-1)
    pairs, corner_pair = np.unique(keys, return_inverse=True)
    vertex, uv = pairs // len(uvs), pairs % len(uvs)
    first = np.r_[True, vertex[1:] != vertex[:-1]]
    if first.sum() != vertex_count:
        raise ValueError("the template has vertices in no face")
    glb_index = np.empty(len(pairs), dtype=np.int64)
    glb_index[first] = vertex[first]
    glb_index[~first] = vertex_count + np.arange((~first).sum())
    order = np.empty(len(pairs), dtype=np.int64)
    order[glb_index] = np.arange(len(pairs))
    texcoords = uvs[uv[order]].astype(np.float32)
    texcoords[:, 1] = 1.0 - texcoords[:, 1]
    return VertexOrder(vertex[order], texcoords, glb_index[corner_pair])


def _index_array(indices: np.ndarray, count: int) -> np.ndarray:
    return np.ascontiguousarray(indices.astype(np.uint16 if count < 2**16 else np.uint32))


@dataclass
class Skin:
    """One exported skeleton and its weights.

    `bones` (B,) are the rig bones exported as joints, `names` their node names, `parents`
    (B,) positions in `bones` (-1 for the root), `canonical` (C,) the position of each canonical
    joint; `joints`/`weights` (V, influences) per template vertex (joints index `bones`);
    `skin_matrix` (V, J) the same weights over the rig's bones, for posing in numpy.
    """

    bones: np.ndarray
    names: list[str]
    parents: np.ndarray
    canonical: np.ndarray
    joints: np.ndarray
    weights: np.ndarray
    skin_matrix: scipy.sparse.csr_matrix
    humanoid: list[dict]
    fit: str
    children: list[list[int]] = field(init=False)
    root: int = field(init=False)
    body_rigs: dict = field(init=False, default_factory=dict, repr=False)  # see `_body_rig`

    def __post_init__(self):
        self.children = [np.flatnonzero(self.parents == j).tolist() for j in range(len(self.bones))]
        self.root = int(np.flatnonzero(self.parents < 0)[0])


class GlbTemplate:
    """What every GLB of one template topology shares, encoded once.

    Skins: with 8 influences, the largest 8 of anny's up to 9 (JOINTS_0/WEIGHTS_0 and
    JOINTS_1/WEIGHTS_1), renormalised; with 4, the bundle's re-fitted 4-influence weights
    (`skin4_*` assets, see `model.skinning.refit_influences`) or, for older bundles, the largest
    4 renormalised. float32 weights sum to one per vertex; unused slots get joint 0 and weight 0,
    as the validator asks.
    """

    def __init__(self, faces, skin_indices, skin_weights, bone_parents, bone_names, uvs=None,
                 face_uvs=None, skin4=None):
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
        self.faces = np.ascontiguousarray(faces, dtype=np.int32)  # (F, 3) for normals
        self.dense_weights = dense_weights(skin_indices, skin_weights, self.bone_count)
        self.dense_weights /= self.dense_weights.sum(1, keepdims=True)
        self.skin4 = None if skin4 is None else dense_weights(
            _numpy(skin4[0]).astype(np.int64), _numpy(skin4[1]), self.bone_count)
        self.joints, self.weights = truncate_influences(skin_indices, skin_weights, self.bone_count)
        self.canonical_parent, owner = canonical_tree(self.bone_names, self.parents)
        self.owner = owner.numpy()  # (J,) each bone's canonical joint (model/rig.py)
        self.humanoid_bones = humanoid_map(self.bone_names)
        if uvs is not None and face_uvs is not None:
            self.order = split_seams(faces, _numpy(uvs), _numpy(face_uvs).astype(np.int64))
        else:
            self.order = VertexOrder(np.arange(self.vertex_count), None, faces.reshape(-1))
        self.glb_vertex_count = len(self.order.vertex)
        self.indices = _index_array(self.order.indices, self.glb_vertex_count)
        self._skins, self._orders, self._shared, self._rigs = {}, {}, {}, None
        self.default_skin = self.skin(8, "full")
        self.skin_matrix = self.default_skin.skin_matrix

    @classmethod
    def from_assets(cls, assets: dict, bone_names) -> "GlbTemplate":
        """From a bundle's assets (or a shape data set's template dict) and its bone names."""
        skin4 = ((assets["skin4_indices"], assets["skin4_weights"])
                 if "skin4_indices" in assets else None)
        return cls(assets["faces"], assets["skin_indices"], assets["skin_weights"],
                   assets["bone_parents"], bone_names, assets.get("uvs"), assets.get("face_uvs"),
                   skin4)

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

    def skin(self, influences: int = 8, skeleton: str = "full") -> Skin:
        """The skin for these options, built on first use."""
        key = (influences, skeleton)
        if key not in self._skins:
            self._skins[key] = self._build_skin(influences, skeleton)
        return self._skins[key]

    def _build_skin(self, influences: int, skeleton: str) -> Skin:
        fit = "largest"
        if influences == 4 and self.skin4 is not None:
            dense, fit = self.skin4, "refit"
        else:
            dense = self.dense_weights
        bones_rig, weights = _largest(dense, influences)
        rig_dense = np.zeros_like(dense)
        np.put_along_axis(rig_dense, bones_rig, weights, axis=1)
        vertex, slot = np.nonzero(weights > 0)
        skin_matrix = scipy.sparse.csr_matrix(
            (weights[vertex, slot], (vertex, bones_rig[vertex, slot])),
            shape=(self.vertex_count, self.bone_count))
        if skeleton == "humanoid":
            kept, parents, merge_into, names = humanoid_skeleton(self.bone_names, self.parents)
            merged = np.zeros((self.vertex_count, len(kept)))
            np.add.at(merged.T, merge_into, rig_dense.T)  # every bone's column onto its keeper
            bones = kept
            joints, weights = _float32_slots(*_largest(merged, influences))
            rows = {row["bone"]: row for row in self.humanoid_bones}
            humanoid = [{**rows[self.bone_names[j]], "node": names[k]} for k, j in enumerate(kept)]
        else:
            bones, parents, names = np.arange(self.bone_count), self.parents, self.bone_names
            joints, weights = _float32_slots(bones_rig, weights)
            humanoid = [{**row, "node": row["bone"]} for row in self.humanoid_bones]
        position = {int(j): k for k, j in enumerate(bones)}
        canonical = np.array([position[int(j)] for j in self.canonical_bones])
        return Skin(np.asarray(bones), list(names), np.asarray(parents), canonical, joints,
                    weights, skin_matrix, humanoid, fit)

    def vertex_order(self, compress: str = "none") -> VertexOrder:
        """The glTF vertices: template-first, or reordered for meshopt's codecs (vertex cache
        and fetch order: the attribute and index streams then compress by about 2x more)."""
        if compress != "meshopt":
            return self.order
        if "meshopt" not in self._orders:
            import meshopt

            indices, remap, unique = meshopt.reorder_mesh(
                self.order.indices.astype(np.uint32), triangles=True, optsize=False)
            source = np.argsort(remap)[:unique]  # the old vertex at each new place
            base = self.order
            self._orders["meshopt"] = VertexOrder(
                base.vertex[source], None if base.texcoords is None else base.texcoords[source],
                indices.astype(np.int64))
        return self._orders["meshopt"]

    def rigs(self):
        """`model.rig.Rig`s with the full and with the truncated weights (built on first use)."""
        if self._rigs is None:
            from model.rig import Rig

            self._rigs = (
                Rig.from_sparse_weights(self.bone_names, self.parents, self.skin_indices,
                                        self.skin_weights),
                Rig.from_sparse_weights(self.bone_names, self.parents, self.joints, self.weights))
        return self._rigs


def _largest(dense: np.ndarray, keep: int) -> tuple[np.ndarray, np.ndarray]:
    """The `keep` largest of (V, J) dense weights per row, renormalised (float64)."""
    bones = np.argsort(-dense, axis=1, kind="stable")[:, :keep]
    kept = np.take_along_axis(dense, bones, axis=1)
    return bones, kept / kept.sum(1, keepdims=True)


def _float32_slots(bones: np.ndarray, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """float32 weights whose rows sum to one to float32 precision (the rounding residual goes to
    the largest), joint 0 in unused slots."""
    joints = np.where(weights > 0, bones, 0)
    kept = weights.astype(np.float32)
    residual = 1.0 - kept.sum(1, dtype=np.float64)
    kept[:, 0] += residual.astype(np.float32)
    return joints, kept


def truncate_influences(indices: np.ndarray, weights: np.ndarray, bone_count: int,
                        keep: int = MAX_INFLUENCES) -> tuple[np.ndarray, np.ndarray]:
    """The `keep` largest influences per vertex: (V, keep) joints and float32 weights.

    Duplicated bones are merged first. The float32 rounding residual of the renormalised weights
    is added to the largest one, so that each row sums to one to float32 precision.
    """
    return _float32_slots(*_largest(dense_weights(indices, weights, bone_count), keep))


def truncation_error_mm(template: GlbTemplate, rest_vertices, bone_heads, pose_quats,
                        influences: int = 8) -> dict:
    """The skinning error of the file's weights (`influences` 8 or 4) against anny's full ones.

    Poses (B, V, 3) rest bodies with (B, J, 3) rest heads and (B, C, 4) poses (or one body
    without the batch axis) through `model.rig.Rig` with the full and with the file's weights;
    returns the max and mean vertex distance in mm.
    """
    import torch

    from model.rig import Rig

    full = template.rigs()[0]
    skin = template.skin(influences, "full")
    kept = Rig.from_sparse_weights(template.bone_names, template.parents, skin.bones[skin.joints],
                                   skin.weights)
    tensors = [torch.as_tensor(np.asarray(_numpy(a), dtype=np.float32))
               for a in (rest_vertices, bone_heads, pose_quats)]
    if tensors[0].dim() == 2:
        tensors = [t[None] for t in tensors]
    with torch.no_grad():
        reference = full.skin(*tensors, on_ground=False)
        posed = kept.skin(*tensors, on_ground=False)
    distance_mm = (reference - posed).norm(dim=-1) * 1000.0
    return {"max_mm": float(distance_mm.max()), "mean_mm": float(distance_mm.mean())}


# ---- per-body geometry ----------------------------------------------------------------------

def vertex_normals(vertices: np.ndarray, template: GlbTemplate) -> np.ndarray:
    """Unit vertex normals, float32, of (V, 3) or (B, V, 3) glTF-axes bodies of the template
    topology (seam copies share their vertex's normal); +Y where a vertex has no area; a body
    of a batch has the bits it has alone (`model.geometry.vertex_normals`)."""
    return _vertex_normals(vertices, template.faces)


def quat_matrices(q: np.ndarray) -> np.ndarray:
    """(N, 4) unit quaternions (x, y, z, w), float64 -> (N, 3, 3) rotation matrices
    (`model.rotations.quat_to_matrix`)."""
    wxyz = np.ascontiguousarray(np.asarray(q, dtype=np.float64)[..., [3, 0, 1, 2]])
    return quat_to_matrix(torch.from_numpy(wxyz)).numpy()


def posed_vertices(template: GlbTemplate, vertices: np.ndarray, heads: np.ndarray,
                   rotations: np.ndarray, skin_matrix=None) -> np.ndarray:
    """The skinned body (V, 3) float64, glTF axes, root left in place, with the file's weights
    (`skin_matrix`, default the 8 largest). `rotations` are the (C, 3, 3) local rotations of the
    canonical joints (every other bone keeps its rest orientation relative to its parent).
    Leading batch axes (B, V, 3), (B, J, 3), (B, C, 3, 3) pose a batch at once."""
    single = np.ndim(vertices) == 2
    if single:
        vertices, heads, rotations = vertices[None], heads[None], rotations[None]
    affine = bone_transforms(template, np.asarray(heads, dtype=np.float64),
                             np.asarray(rotations, dtype=np.float64))
    out = np.empty(np.shape(vertices))
    skin_vertices(template.skin_matrix if skin_matrix is None else skin_matrix, vertices, affine,
                  out)
    return out[0] if single else out


def skin_vertices(weights: scipy.sparse.csr_matrix, vertices: np.ndarray, affine: np.ndarray,
                  out: np.ndarray) -> np.ndarray:
    """(B, V, 3) rest vertices blended by the sparse (V, J) weights of the (B, J, 12) bone
    transforms into `out` (B, V, 3) float64 (`model.kernels.skin_points`, ~2.5 influences a
    vertex)."""
    return kernels.skin_points(np.ascontiguousarray(vertices, dtype=np.float32), weights.indptr,
                               weights.indices, weights.data, affine, out)


def bone_transforms(template: GlbTemplate, heads: np.ndarray, rotations: np.ndarray
                    ) -> np.ndarray:
    """Forward kinematics of a batch in float64 (`model.rig.canonical_transforms`): (B, J, 3)
    rest heads and (B, C, 3, 3) canonical-joint rotations -> every bone's (3, 4) transform
    x -> R_j x + s_j, row-major (B, J, 12)."""
    heads = torch.from_numpy(np.ascontiguousarray(heads, dtype=np.float64))
    world_rot, shift = canonical_transforms(
        heads[:, template.canonical_bones],
        torch.from_numpy(np.ascontiguousarray(rotations, dtype=np.float64)),
        template.canonical_parent)
    affine = torch.cat([world_rot, shift[..., None]], -1)[:, template.owner]
    return affine.reshape(len(heads), template.bone_count, 12).numpy()


def posed_lowest_y(template: GlbTemplate, vertices: np.ndarray, heads: np.ndarray,
                   rotations: np.ndarray) -> float:
    """The lowest y of the skinned body (glTF axes, root left in place), 8 largest weights."""
    return float(posed_vertices(template, vertices, heads, rotations)[:, 1].min())


def layout_offsets(bounds: np.ndarray, layout: str = "row",
                   clearance: float = CLEARANCE_M) -> np.ndarray:
    """(n, 2) X and Z offsets placing bodies by their (n, 4) footprints [x_min, x_max, z_min,
    z_max] so that no two boxes come closer than `clearance`: `row`, side by side along +X;
    `grid`, rows of ceil(sqrt(n)) bodies, each row behind the previous one (-Z). Centred on the
    origin. Boxes apart by `clearance` along an axis keep the meshes inside them that far apart.
    """
    count = len(bounds)
    per_row = count if layout == "row" else math.ceil(math.sqrt(count))
    offsets = np.zeros((count, 2))
    front = 0.0
    for start in range(0, count, per_row):
        row = slice(start, min(start + per_row, count))
        widths = bounds[row, 1] - bounds[row, 0]
        left = np.r_[0.0, np.cumsum(widths[:-1] + clearance)]
        offsets[row, 0] = left - bounds[row, 0] - (left[-1] + widths[-1]) / 2.0  # centred
        if layout == "grid":  # the row's front at z = front, the next row behind its back
            offsets[row, 1] = front - bounds[row, 3].max()
            front = bounds[row, 2].min() + offsets[start, 1] - clearance
    if layout == "grid":
        offsets[:, 1] -= (front + clearance) / 2.0  # centre the rows on z = 0
    return offsets


# ---- quantization (KHR_mesh_quantization) -------------------------------------------------

def quantize_positions(positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) float positions -> (N, 4) uint16 (padded to 8 bytes, as attributes align to 4)
    and the (4, 4) dequantization matrix D (one scale for all axes, so normals stay normal):
    position = D @ (q, 1). 16 bits over a 2 m body: 0.03 mm steps."""
    planes = np.ascontiguousarray(positions.T)  # reducing axis 0 of (N, 3): 0.78 ms, this 0.03
    low, high = planes.min(1), planes.max(1)
    if not (low.all() and high.all()):  # a zero bound: keep the sign that axis 0's order gives
        low, high = positions.min(0), positions.max(0)
    low = low.astype(np.float64)
    extent = float((high - low).max()) or 1.0
    scale = extent / 65535.0
    quantized = np.zeros((len(positions), 4), dtype=np.uint16)
    quantized[:, :3] = np.clip(np.rint((positions - low) / scale), 0, 65535)
    dequantize = np.diag([scale, scale, scale, 1.0])
    dequantize[:3, 3] = low
    return quantized, dequantize


def quantize_normals(normals: np.ndarray) -> np.ndarray:
    """(N, 3) unit normals -> (N, 4) int8 normalized (padded to 4 bytes); 8 bits: < 0.5 degree."""
    quantized = np.zeros((len(normals), 4), dtype=np.int8)
    quantized[:, :3] = np.clip(np.rint(normals * 127.0), -127, 127)
    return quantized


def quantize_weights(weights: np.ndarray, dtype=np.uint8) -> np.ndarray:
    """(N, K) weights summing to one -> normalized unsigned integers (`dtype` uint8 or uint16)
    whose rows sum to exactly the type's maximum (largest remainders round up), as the
    validator asks of normalized weights."""
    top = np.iinfo(dtype).max
    scaled = weights.astype(np.float64) * top
    low = np.floor(scaled)
    deficit = (top - low.sum(1)).astype(np.int64)
    rank = np.argsort(np.argsort(-(scaled - low), axis=1, kind="stable"), axis=1)
    return (low + (rank < deficit[:, None])).astype(dtype)


# ---- the GLB container ----------------------------------------------------------------------

class _Builder:
    """Collects bufferViews and accessors over one buffer, every view 4-byte aligned.

    With `meshopt`, vertex attribute and index views are stored EXT_meshopt_compression-encoded
    (ATTRIBUTES and TRIANGLES modes) and point into a fallback buffer that holds no data.
    """

    def __init__(self, meshopt: bool = False):
        self.chunks, self.length = [], 0
        self.views, self.accessors = [], []
        self.meshopt, self.fallback_length = meshopt, 0
        self.extensions: set[str] = set()

    def _append(self, data) -> int:
        offset = self.length
        self.chunks.append(data)
        self.length += len(data)
        if self.length % 4:
            self.chunks.append(b"\0" * (-self.length % 4))
            self.length += -self.length % 4
        return offset

    def raw_view(self, data: bytes) -> int:
        """A view over already-encoded bytes (a Draco stream)."""
        self.views.append({"buffer": 0, "byteOffset": self._append(data), "byteLength": len(data)})
        return len(self.views) - 1

    def view(self, array: np.ndarray, target: int | None = None, stride: int | None = None,
             filter: str | None = None) -> int:
        array = np.ascontiguousarray(array)
        data = memoryview(array).cast("B")
        if self.meshopt and target is not None:
            import meshopt

            if target == _ARRAY_BUFFER:
                rows = array.reshape(len(array), -1)
                encoded = meshopt.encode_gltf_buffer(rows, "ATTRIBUTES")
                mode, stride = "ATTRIBUTES", rows.nbytes // len(rows)
            else:
                encoded = meshopt.encode_gltf_buffer(array.astype(np.uint32), "TRIANGLES")
                mode, stride = "TRIANGLES", array.itemsize
            view = {"buffer": 1, "byteOffset": self.fallback_length, "byteLength": data.nbytes,
                    "target": target, "extensions": {_MESHOPT: {
                        "buffer": 0, "byteOffset": self._append(encoded),
                        "byteLength": len(encoded), "byteStride": stride, "count": len(array),
                        "mode": mode}}}
            if filter is not None:
                view["extensions"][_MESHOPT]["filter"] = filter
            if target == _ARRAY_BUFFER:
                view["byteStride"] = stride
            self.fallback_length += data.nbytes + (-data.nbytes % 4)
            self.extensions.add(_MESHOPT)
        else:
            view = {"buffer": 0, "byteOffset": self._append(data), "byteLength": data.nbytes}
            if target is not None:
                view["target"] = target
            if stride is not None:
                view["byteStride"] = stride
        self.views.append(view)
        return len(self.views) - 1

    def accessor(self, array: np.ndarray, target: int | None = None, bounds: bool = False,
                 view: int | None = None, width: int | None = None,
                 normalized: bool = False, filter: str | None = None) -> int:
        """An accessor over `array` (N, k) or (N,), in a new view unless one is given; `width`
        below k reads the first `width` components of padded rows (the view's byteStride)."""
        stored = math.prod(array.shape[1:])
        width = width or stored
        if view is None:
            view = self.view(array, target, array.itemsize * stored if width != stored else None,
                             filter)
        accessor = {"bufferView": view, "componentType": _COMPONENT_TYPES[array.dtype],
                    "count": len(array), "type": _TYPES[width]}
        if normalized:
            accessor["normalized"] = True
        if bounds:  # per component, over contiguous planes: reducing axis 0 of (N, 3) is slow
            planes = np.ascontiguousarray(array.reshape(len(array), stored).T[:width])
            accessor["min"] = planes.min(1).tolist()
            accessor["max"] = planes.max(1).tolist()
        self.accessors.append(accessor)
        return len(self.accessors) - 1

    def plain_accessor(self, dtype, count: int, width: int, normalized: bool = False,
                       bounds: np.ndarray | None = None) -> int:
        """An accessor without a bufferView (its data comes from a Draco stream)."""
        accessor = {"componentType": _COMPONENT_TYPES[np.dtype(dtype)], "count": count,
                    "type": _TYPES[width]}
        if normalized:
            accessor["normalized"] = True
        if bounds is not None:
            accessor["min"], accessor["max"] = bounds[0].tolist(), bounds[1].tolist()
        self.accessors.append(accessor)
        return len(self.accessors) - 1

    def glb(self, gltf: dict) -> bytes:
        buffers = [{"byteLength": self.length}]
        if self.fallback_length:
            buffers.append({"byteLength": self.fallback_length,
                            "extensions": {_MESHOPT: {"fallback": True}}})
        gltf = {"asset": {"version": "2.0", "generator": GENERATOR}, **gltf,
                "buffers": buffers, "bufferViews": self.views, "accessors": self.accessors}
        if self.extensions:
            gltf["extensionsUsed"] = gltf["extensionsRequired"] = sorted(self.extensions)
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


# ---- primitives ---------------------------------------------------------------------------

class _Primitives:
    """Writes the mesh primitives of one file: the per-template attributes once (unless Draco,
    which stores every primitive whole), positions and normals per body."""

    def __init__(self, template: GlbTemplate, builder: _Builder, order: VertexOrder,
                 compress: str, skin: Skin | None):
        self.template, self.builder, self.order = template, builder, order
        self.compress, self.skin = compress, skin
        self.quantized = compress in ("quantize", "meshopt")
        if self.quantized:
            builder.extensions.add(_QUANTIZATION)
        if compress == "draco":
            builder.extensions.add(_DRACO)
            self.shared = None
            return
        attributes, indices = self._shared_arrays()
        self.shared = {
            "attributes": {name: builder.accessor(array, _ARRAY_BUFFER, normalized=normalized)
                           for name, array, normalized in attributes},
            "indices": builder.accessor(indices, _ELEMENT_ARRAY_BUFFER)}

    def _shared_arrays(self) -> tuple[list[tuple[str, np.ndarray, bool]], np.ndarray]:
        """The per-template attributes, as (name, contiguous array, normalized), and the
        indices, built once per template and options."""
        key = ("shared", id(self.skin), id(self.order), self.quantized)
        cache = self.template._shared
        if key not in cache:
            order, attributes = self.order, []
            if order.texcoords is not None:
                if self.quantized:
                    uv = np.rint(np.clip(order.texcoords, 0, 1) * 65535).astype(np.uint16)
                    attributes.append(("TEXCOORD_0", uv, True))
                else:
                    attributes.append(("TEXCOORD_0", order.texcoords, False))
            attributes.append((TEMPLATE_INDEX, order.template_index, False))
            if self.skin is not None:
                joints, weights = self._skin_arrays()
                for k in range(0, joints.shape[1], 4):
                    attributes.append((f"JOINTS_{k // 4}",
                                       np.ascontiguousarray(joints[:, k:k + 4]), False))
                    attributes.append((f"WEIGHTS_{k // 4}",
                                       np.ascontiguousarray(weights[:, k:k + 4]), True))
            cache[key] = attributes, _index_array(order.indices, len(order.vertex))
        return cache[key]

    def _skin_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """JOINTS and WEIGHTS per glTF vertex, built once per template and options. Weights
        are normalized unsigned integers (core glTF): 8 bits when quantized or Draco, else 16
        (steps of 1.5e-5; float32 weights took 477 kB of a 1.1 MB human, uint16 238 kB)."""
        skin, vertex = self.skin, self.order.vertex
        small = self.quantized or self.compress == "draco"
        key = (id(skin), id(self.order), small)
        cache = self.template._shared
        if key not in cache:
            joint_dtype = np.uint8 if len(skin.bones) <= 2**8 else np.uint16
            joints, weights = skin.joints[vertex], skin.weights[vertex]
            weights = quantize_weights(weights, np.uint8 if small else np.uint16)
            joints = np.where(weights > 0, joints, 0)
            cache[key] = joints.astype(joint_dtype), weights
        return cache[key]

    def add(self, rest: np.ndarray, normals: np.ndarray) -> tuple[dict, np.ndarray | None]:
        """The primitive of one body from its (V, 3) glTF-axes rest vertices and normals (in
        template order), and the dequantization matrix its positions need (None if float)."""
        positions, normals = self.order.gather(rest), self.order.gather(normals)
        if self.compress == "draco":
            return self._draco(positions, normals), None
        builder = self.builder
        dequantize = None
        if self.quantized:
            quantized, dequantize = quantize_positions(positions)
            position = builder.accessor(quantized, _ARRAY_BUFFER, bounds=True, width=3)
            if self.compress == "meshopt":  # octahedral 8-bit normals: 44 -> 30 kB a body
                import meshopt

                padded = np.zeros((len(normals), 4), dtype=np.float32)
                padded[:, :3] = normals
                octahedral = meshopt.encode_filter_oct(padded, 4, 8).view(np.int8)
                normal = builder.accessor(octahedral, _ARRAY_BUFFER, width=3, normalized=True,
                                          filter="OCTAHEDRAL")
            else:
                normal = builder.accessor(quantize_normals(normals), _ARRAY_BUFFER, width=3,
                                          normalized=True)
        else:
            position = builder.accessor(positions, _ARRAY_BUFFER, bounds=True)
            normal = builder.accessor(normals, _ARRAY_BUFFER)
        attributes = {"POSITION": position, "NORMAL": normal, **self.shared["attributes"]}
        return {"attributes": attributes, "indices": self.shared["indices"],
                "material": 0}, dequantize

    def _draco(self, positions: np.ndarray, normals: np.ndarray) -> dict:
        """One KHR_draco_mesh_compression primitive (DracoPy: 14-bit positions, 10-bit normals,
        12-bit UVs, as gltf-transform's defaults; joints and uint8 weights and the template
        index losslessly). Draco reorders and may split vertices; the accessors take the decoded
        count, and the template index follows every vertex."""
        import DracoPy

        generic = {TEMPLATE_INDEX: self.order.template_index[:, None]}
        if self.skin is not None:
            joints, weights = self._skin_arrays()
            for k in range(0, joints.shape[1], 4):
                generic[f"JOINTS_{k // 4}"] = np.ascontiguousarray(joints[:, k:k + 4])
                generic[f"WEIGHTS_{k // 4}"] = np.ascontiguousarray(weights[:, k:k + 4])
        names = list(generic)
        data = DracoPy.encode(
            positions, self.order.indices.reshape(-1, 3).astype(np.uint32),
            quantization_bits=14, compression_level=7, normals=normals.astype(np.float64),
            normal_quantization_bits=10,
            tex_coord=None if self.order.texcoords is None else
            self.order.texcoords.astype(np.float64),
            tex_coord_quantization_bits=12,
            generic_attributes={k: generic[name] for k, name in enumerate(names)})
        decoded = DracoPy.decode(data)
        count = len(decoded.points)
        builder = self.builder
        ids, attributes = {}, {}
        kinds = {0: "POSITION", 1: "NORMAL", 3: "TEXCOORD_0"}
        for attribute in decoded.attributes:
            uid = attribute["unique_id"]
            name = kinds.get(attribute["attribute_type"]) if attribute["attribute_type"] != 4 \
                else names[uid]
            ids[name] = uid
            values = attribute["data"]
            if name == "POSITION":
                bounds = np.stack([values.min(0), values.max(0)]).astype(np.float32)
                attributes[name] = builder.plain_accessor(np.float32, count, 3, bounds=bounds)
            elif name.startswith("JOINTS_"):
                attributes[name] = builder.plain_accessor(generic[name].dtype, count, 4)
            elif name.startswith("WEIGHTS_"):
                attributes[name] = builder.plain_accessor(np.uint8, count, 4, normalized=True)
            else:
                attributes[name] = builder.plain_accessor(np.float32, count, values.shape[1])
        indices = builder.plain_accessor(np.uint16 if count < 2**16 else np.uint32,
                                         3 * len(decoded.faces), 1)
        return {"attributes": attributes, "indices": indices, "material": 0,
                "extensions": {_DRACO: {"bufferView": builder.raw_view(data),
                                        "attributes": ids}}}


# ---- files ----------------------------------------------------------------------------------

def _stack(bodies: list[HumanGeometry], name: str, shape: tuple) -> np.ndarray:
    """One (B, ...) float array of the bodies' `name` arrays, each checked against `shape`."""
    if any(getattr(body, name) is None for body in bodies):
        raise ValueError("a human needs its rest bone heads")
    what = "vertices" if name == "rest_vertices" else name
    return np.stack([_check(getattr(body, name), shape, what) for body in bodies])


def _poses(template: GlbTemplate, skin: Skin, bodies: list[HumanGeometry]):
    """For the whole batch: glTF-axes rest vertices (B, V, 3), heads (B, J, 3), per-exported-
    bone quaternions (B, bones, 4), and the posed bodies' footprints (B, 4) and lowest y (B,).

    The bones' transforms are computed for the batch at once, the footprints body by body
    (`posed_footprints`)."""
    rest = to_gltf_axes(_stack(bodies, "rest_vertices", (template.vertex_count, 3)))
    heads = to_gltf_axes(_stack(bodies, "bone_heads", (template.bone_count, 3))).astype(np.float64)
    quats = np.zeros((len(bodies), len(skin.bones), 4))
    quats[..., 3] = 1.0
    with_pose = [i for i, body in enumerate(bodies) if body.pose_quats is not None]
    if with_pose:
        poses = np.stack([_check(bodies[i].pose_quats, (len(CANONICAL_JOINTS), 4), "pose_quats")
                          for i in with_pose])
        quats[np.ix_(with_pose, skin.canonical)] = quats_to_gltf(poses)
    rotations = quat_matrices(quats[:, skin.canonical].reshape(-1, 4)).reshape(
        len(bodies), -1, 3, 3)
    footprints, lowest = posed_footprints(skin.skin_matrix, rest,
                                          bone_transforms(template, heads, rotations))
    return rest, heads, quats, footprints, lowest


def posed_footprints(weights: scipy.sparse.csr_matrix, vertices: np.ndarray, affine: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray]:
    """The footprints (B, 4) and lowest y (B,) of the bodies `skin_vertices` poses (same
    arguments), with its bits and those of `_footprint`, without writing the posed vertices
    (`model.kernels.posed_footprints`; alternated medians, one run: 0.36 against 0.59 ms a body
    at batch 64, 0.39 against 0.67 alone; a whole human GLB encode 2.90 against 3.13 ms, count=64
    110 against 128 ms). A body the kernel marks (a zero bound or a NaN coordinate) is posed and
    reduced as before."""
    vertices = np.ascontiguousarray(vertices, dtype=np.float32)
    affine = np.ascontiguousarray(affine, dtype=np.float64)
    footprints, lowest = np.empty((len(vertices), 4)), np.empty(len(vertices))
    unsure = np.empty(len(vertices), np.bool_)
    bulk.run(lambda start, stop: kernels.posed_footprints(
        vertices[start:stop], weights.indptr, weights.indices, weights.data, affine[start:stop],
        footprints[start:stop], lowest[start:stop], unsure[start:stop]), len(vertices))
    if unsure.any():
        posed = np.empty((1,) + vertices.shape[1:])
        for i in np.flatnonzero(unsure):
            skin_vertices(weights, vertices[i:i + 1], affine[i:i + 1], posed)
            footprints[i], lowest[i] = _footprint(posed[0])
    return footprints, lowest


def _footprint(body: np.ndarray) -> tuple[np.ndarray, float]:
    """[x_min, x_max, z_min, z_max] and the lowest y of one (V, 3) body, reduced over
    contiguous planes (twice as fast as over strided columns)."""
    planes = np.ascontiguousarray(body.T)
    low, high = planes.min(1), planes.max(1)
    if not (low.all() and high.all()):  # a zero bound: keep the sign the strided order gives
        return _footprints(body[None])[0], body[:, 1].min()
    return np.array([low[0], high[0], low[2], high[2]]), low[1]


def _footprints(points: np.ndarray) -> np.ndarray:
    """(B, 4) [x_min, x_max, z_min, z_max] of (B, V, 3) bodies."""
    x, z = points[..., 0], points[..., 2]
    return np.stack([x.min(1), x.max(1), z.min(1), z.max(1)], axis=1)


def encode_humans(template: GlbTemplate, bodies: list[HumanGeometry],
                  options: GlbOptions = DEFAULT_OPTIONS) -> bytes:
    """Posed, rigged humans in one scene, each standing on y = 0, placed by their posed
    footprints (`options.layout`) so that no two come closer than 5 cm.

    Each human is two scene root nodes: its skinned mesh (extras on it) and a `human_i_rig`
    node holding the root of its own skeleton and the body's place (so Blender makes one
    armature per body). With several bodies, node names get an `h{i}_` prefix. The per-template
    arrays (indices, UVs, template index, joints, weights) are shared by all humans of the file.
    Rest vertices, bone heads and rotations are converted for all bodies at once; the
    footprints and normals are kernels that walk the bodies one by one, a bulk batch split
    over the cores (`model.bulk`).
    """
    _check_count(bodies)
    skin = template.skin(options.influences, options.skeleton)
    order = template.vertex_order(options.compress)
    rest, heads, quats, footprints, lowest = _poses(template, skin, bodies)
    offsets = layout_offsets(footprints, options.layout)
    placements = _tuples(np.stack([offsets[:, 0], -lowest, offsets[:, 1]], axis=1))
    # the skeletons' numbers for the whole batch at once, one conversion to lists each
    bone_heads = heads[:, skin.bones]
    translations = bone_heads - bone_heads[:, np.maximum(skin.parents, 0)]
    translations[:, skin.root] = bone_heads[:, skin.root]
    translations, rotations = _tuples(translations), _tuples(quats[:, skin.canonical])
    builder = _Builder(meshopt=options.compress == "meshopt")
    primitives = _Primitives(template, builder, order, options.compress, skin)
    nodes, meshes, skins, scene = [], [], [], []
    normals = vertex_normals(rest, template)  # the batch at once: split over the cores
    for i, body in enumerate(bodies):
        primitive, dequantize = primitives.add(rest[i], normals[i])
        rig = _body_rig(skin, f"h{i}_" if len(bodies) > 1 else "", len(nodes))
        nodes.append({"name": f"human_{i}_rig", "translation": placements[i],
                      "children": rig.holder_children})
        nodes += _skeleton_nodes(skin, rig, translations[i],
                                 None if body.pose_quats is None else rotations[i])
        skins.append({"joints": rig.joints, "skeleton": rig.joints[skin.root],
                      "inverseBindMatrices": builder.accessor(
                          _inverse_binds(bone_heads[i], dequantize)),
                      "extras": {"humanoid_bones": rig.humanoid, "weights": skin.fit}})
        meshes.append({"name": f"human_{i}", "primitives": [primitive]})
        nodes.append({"name": f"human_{i}", "mesh": i, "skin": i, "extras": body.extras})
        scene += [rig.holder, len(nodes) - 1]
    return builder.glb({"scene": 0, "scenes": [{"nodes": scene}], "nodes": nodes,
                        "meshes": meshes, "skins": skins, "materials": [_MATERIAL]})


def _tuples(array: np.ndarray) -> list:
    """(..., n) array -> nested lists of n-tuples of Python numbers. Tuples, not lists: the
    garbage collector stops tracking tuples of numbers, and dicts holding only such values, so
    a file's thousands of nodes do not bring on full collections of the loaded service's heap
    (with lists: 6 in 30 count=64 encodes, none with tuples; one gc.collect() of those 400,000
    objects took 174 ms)."""
    row = np.dtype([(str(k), array.dtype) for k in range(array.shape[-1])])
    return np.ascontiguousarray(array).view(row)[..., 0].tolist()


@dataclass
class _BodyRig:
    """What one body's rig nodes share with the same body of every other file: its holder node
    index, the node names and humanoid rows (with the body's prefix), the joints' node indices,
    and (bone, children's node indices) for every bone with children. Tuples: see `_tuples`."""

    holder: int
    holder_children: tuple[int]
    names: list[str]
    humanoid: list[dict]
    joints: tuple[int, ...]
    children: list[tuple[int, tuple[int, ...]]]


def _body_rig(skin: Skin, prefix: str, holder: int) -> _BodyRig:
    """The `_BodyRig` of the body whose holder node is `holder`, cached on the skin (a file of
    n bodies reuses those of the files before it)."""
    key = (prefix, holder)
    if key not in skin.body_rigs:
        base = holder + 1  # the body's bones follow its holder node
        skin.body_rigs[key] = _BodyRig(
            holder, (base + skin.root,), [prefix + name for name in skin.names],
            [{**row, "node": prefix + row["node"]} for row in skin.humanoid],
            tuple(range(base, base + len(skin.bones))),
            [(j, tuple(base + c for c in children)) for j, children in enumerate(skin.children)
             if children])
    return skin.body_rigs[key]


def _skeleton_nodes(skin: Skin, rig: _BodyRig, translations: list, rotations: list | None
                    ) -> list[dict]:
    """One body's bone nodes; `rotations` are the canonical joints' (None: the rest pose)."""
    nodes = [{"name": name, "translation": translation}
             for name, translation in zip(rig.names, translations)]
    if rotations is not None:
        for j, rotation in zip(skin.canonical.tolist(), rotations):
            nodes[j]["rotation"] = rotation
    for j, children in rig.children:
        nodes[j]["children"] = children
    return nodes


def _inverse_binds(heads: np.ndarray, dequantize: np.ndarray | None) -> np.ndarray:
    """(bones, 16) float32 column-major inverse bind matrices of bones at rest `heads`: a
    translation by -head, after the dequantization of quantized positions if any."""
    inverse_bind = np.tile(np.eye(4, dtype=np.float64), (len(heads), 1, 1))
    inverse_bind[:, :3, 3] = -heads
    if dequantize is not None:  # quantized positions: the skin applies their dequantization
        inverse_bind = inverse_bind @ dequantize
    return inverse_bind.transpose(0, 2, 1).reshape(-1, 16).astype(np.float32)  # columns


def encode_shapes(template: GlbTemplate, bodies: list[HumanGeometry],
                  options: GlbOptions = DEFAULT_OPTIONS) -> bytes:
    """Rest-pose bodies (no skin), each on y = 0 through its node's translation, placed by
    their footprints as humans are; the mesh keeps the rest vertices in glTF axes."""
    _check_count(bodies)
    order = template.vertex_order(options.compress)
    rests = to_gltf_axes(_stack(bodies, "rest_vertices", (template.vertex_count, 3)))
    footprints, lowest = zip(*map(_footprint, rests))
    offsets = layout_offsets(np.stack(footprints), options.layout)
    builder = _Builder(meshopt=options.compress == "meshopt")
    primitives = _Primitives(template, builder, order, options.compress, None)
    nodes, meshes = [], []
    normals = vertex_normals(rests, template)
    for body, rest, normal, low, (x_offset, z_offset) in zip(bodies, rests, normals, lowest,
                                                              offsets):
        primitive, dequantize = primitives.add(rest, normal)
        name = f"shape_{len(meshes)}"
        meshes.append({"name": name, "primitives": [primitive]})
        node = {"name": name, "mesh": len(meshes) - 1, "extras": body.extras,
                "translation": [float(x_offset), -float(low), float(z_offset)]}
        if dequantize is not None:
            node["translation"] = (np.array(node["translation"]) + dequantize[:3, 3]).tolist()
            node["scale"] = [float(dequantize[0, 0])] * 3
        nodes.append(node)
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
    vertex = template.order.vertex
    frames, normals = frames[:, vertex], normals[:, vertex]
    builder = _Builder()
    attributes = {"POSITION": builder.accessor(frames[0], _ARRAY_BUFFER, bounds=True),
                  "NORMAL": builder.accessor(normals[0], _ARRAY_BUFFER)}
    if template.order.texcoords is not None:
        attributes["TEXCOORD_0"] = builder.accessor(template.order.texcoords, _ARRAY_BUFFER)
    attributes[TEMPLATE_INDEX] = builder.accessor(template.order.template_index, _ARRAY_BUFFER)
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
