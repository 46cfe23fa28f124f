"""The template: what every GLB of one topology shares, built once per bundle (`GlbTemplate`):
the UV-seam vertex order, the skins (4 or 8 influences, full or humanoid skeleton), the
request options (`GlbOptions`) and one body's input (`HumanGeometry`); Anny -> glTF axes."""

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse

from model import kernels
from model.rig import CANONICAL_JOINTS, canonical_tree
from model.skinning import dense_weights, humanoid_map, humanoid_skeleton
from service.gltf.container import _numpy

MAX_INFLUENCES = 8  # glTF takes joints in sets of 4; two sets keep 8 of anny's up to 9


TEMPLATE_INDEX = "_TEMPLATE_INDEX"


INFLUENCES = (4, 8)


SKELETONS = ("full", "humanoid")


LAYOUTS = ("row", "grid", "scatter")


COMPRESSIONS = ("none", "quantize", "meshopt", "draco")


LODS = (0, 1, 2, 3, "all")


BINDS = ("a", "t")


BONE_AXES = ("world", "limb")


ANNY_TO_GLTF = np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]], dtype=np.float32)


@dataclass(frozen=True)
class GlbOptions:
    """How to write a file: skin influences (4 or 8), skeleton (`full`: the 104-bone rig;
    `humanoid`: only the humanoid bones, the others' weights merged into them), layout of several
    bodies (`row` along +X, `grid` of rows, `scatter`: random places and headings from the
    bodies' seeds), compression (`none`, `quantize`:
    KHR_mesh_quantization, `meshopt`: quantized plus EXT_meshopt_compression, `draco`:
    KHR_draco_mesh_compression), level of detail (`lod` 0 to 3: 100, 50, 23 and 10% of the
    triangles, `service.gltf.lod`; `all`: every level in one file, linked by MSFT_lod), the
    bind pose of rigged files (`a`: Anny's rest, arms 48 degrees down; `t`: arms horizontal,
    forearms and knees straight) and their bone frames (`world`: the world's axes; `limb`: each
    bone's +Y along its limb), `service.gltf.bind`."""

    influences: int = 4  # what three.js and most engines read; 8 on request
    skeleton: str = "full"
    layout: str = "row"
    compress: str = "none"
    lod: int | str = 0
    bind: str = "a"
    bone_axes: str = "world"

    def __post_init__(self):
        for name, allowed in (("influences", INFLUENCES), ("skeleton", SKELETONS),
                              ("layout", LAYOUTS), ("compress", COMPRESSIONS), ("lod", LODS),
                              ("bind", BINDS), ("bone_axes", BONE_AXES)):
            value = getattr(self, name)
            if value not in allowed or isinstance(value, bool):  # to Python, True == 1
                raise ValueError(f"{name} must be one of {list(allowed)}, "
                                 f"got {value!r}")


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


@dataclass
class VertexOrder:
    """glTF vertices over the template: `vertex` (N,) the row of each (a template vertex, or a
    level of detail's kept vertex), `texcoords` (N, 2) float32 glTF UVs (origin top left) or
    None, `indices` (3F,) the corners. `source` (U,) is the template vertex of each row, for a
    level of detail whose bodies keep U of the template's vertices; None: the rows are the
    template's vertices.
    `template_vertex` (N,) is the template vertex of each glTF vertex; `first_copy` (U,) the
    first glTF vertex of each row and `copy_of` (N,) that of each glTF vertex's row (itself, or
    the vertex a seam copy copies)."""

    vertex: np.ndarray
    texcoords: np.ndarray | None
    indices: np.ndarray
    source: np.ndarray | None = None
    template_vertex: np.ndarray = field(init=False)
    template_index: np.ndarray = field(init=False)
    first_copy: np.ndarray = field(init=False)
    copy_of: np.ndarray = field(init=False)

    def __post_init__(self):
        self.template_vertex = self.vertex if self.source is None else self.source[self.vertex]
        self.template_index = np.ascontiguousarray(self.template_vertex.astype(np.float32))
        rows, self.first_copy = np.unique(self.vertex, return_index=True)
        if not np.array_equal(rows, np.arange(len(rows))):
            raise ValueError("a vertex order must use every row")
        self.copy_of = self.first_copy[self.vertex]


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
        self.lods = {}  # the levels of detail 1 to 3 (`service.gltf.lod.build_lods`)
        self.full_level = None  # level 0 (`service.gltf.lod.full_level`)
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
            self._orders["meshopt"] = meshopt_order(self.order)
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


def meshopt_order(base: VertexOrder) -> VertexOrder:
    """`base` reordered for meshopt's codecs (vertex cache, then fetch order)."""
    import meshopt

    indices, remap, unique = meshopt.reorder_mesh(
        base.indices.astype(np.uint32), triangles=True, optsize=False)
    source = np.argsort(remap)[:unique]  # the old vertex at each new place
    return VertexOrder(base.vertex[source],
                       None if base.texcoords is None else base.texcoords[source],
                       indices.astype(np.int64), base.source)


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
