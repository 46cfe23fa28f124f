"""Uploaded mesh files -> one triangle mesh as the file places it, and its template order.

glTF (GLB, embedded .gltf) is read here rather than through trimesh, which got four of the
issue's five glTF variants wrong or crashed on them: the scene graph's world transforms are
applied (and, for a skinned mesh, its skin's bind transforms), KHR_mesh_quantization and
normalised accessors are decoded, sparse accessors applied, and KHR_draco_mesh_compression
and EXT_meshopt_compression decoded with DracoPy and meshopt. Any other extension the file
requires is refused by name, never guessed at. OBJ, PLY and STL go through trimesh with
process=False, so the vertex order is kept.

`MeshFile.template_order` is the one place that maps a file back to the template's vertex
order: through a `_TEMPLATE_INDEX` vertex attribute (the service's own GLBs, whose seam-split
vertices share a template vertex), through STL's three corners per template face, or as
stored; the result is used only if the faces then equal the template's.
"""

import base64
import binascii
import io
import json
import struct
from dataclasses import dataclass

import numpy as np
import trimesh

FORMATS = {"glb": "glb", "gltf": "gltf", "obj": "obj", "ply": "ply", "stl": "stl"}
MEDIA_TYPES = {"model/gltf-binary": "glb", "model/gltf+json": "gltf", "model/obj": "obj",
               "text/plain": None, "application/octet-stream": None, "model/stl": "stl",
               "application/sla": "stl", "model/ply": "ply", "application/ply": "ply"}
TEMPLATE_INDEX = "_TEMPLATE_INDEX"

_COMPONENTS = {5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16, 5125: np.uint32,
               5126: np.float32}
_SIZES = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}
# Extensions that change no vertex position: a file may require them.
_HARMLESS_PREFIXES = ("KHR_materials_", "KHR_texture_", "EXT_texture_", "KHR_lights_",
                      "MSFT_texture_", "KHR_xmp")
_GLB_MAGIC, _CHUNK_JSON, _CHUNK_BIN = 0x46546C67, 0x4E4F534A, 0x004E4942


class MeshError(ValueError):
    """An upload that is no readable human mesh: `code` names the kind (invalid_mesh,
    unsupported_extension, unsupported_media_type); the message is for the client."""

    def __init__(self, code: str, message: str):
        super().__init__(message)
        self.code, self.message = code, message


def invalid(message: str) -> MeshError:
    return MeshError("invalid_mesh", message)


@dataclass(frozen=True)
class MeshLimits:
    """The most an upload may hold (DSPP_MAX_MESH_VERTICES, DSPP_MAX_MESH_FACES): checked
    against what the file declares before anything is decoded or allocated."""

    max_vertices: int = 2_000_000
    max_faces: int = 4_000_000


@dataclass
class MeshFile:
    """One triangle mesh in the file's own axes and units."""

    fmt: str
    vertices: np.ndarray  # (N, 3) float64
    faces: np.ndarray  # (F, 3) int64
    template_index: np.ndarray | None = None  # (N,) template vertex of each vertex, if stored
    posed: bool = False  # skinned by the file's skeleton: not the bind (rest) pose

    def template_order(self, template_faces: np.ndarray) -> np.ndarray | None:
        """(V, 3) vertices in the template's order when this mesh is the template (its faces,
        mapped to template vertices, are the template's faces up to their order and each
        face's starting corner, and vertices that share a template vertex coincide); else
        None."""
        vertex_count = int(template_faces.max()) + 1
        index = self.template_index
        if index is None and self.fmt == "stl" and len(self.vertices) == 3 * len(template_faces):
            index = template_faces.reshape(-1)  # STL: three corners per face, template order
        if index is None:
            if len(self.vertices) != vertex_count:
                return None
            index = np.arange(vertex_count)
        index = np.asarray(index, dtype=np.int64)
        if len(index) != len(self.vertices) or index.min() < 0 or index.max() >= vertex_count:
            return None
        if not same_faces(index[self.faces], template_faces):
            return None
        ordered = np.zeros((vertex_count, 3))
        ordered[index] = self.vertices
        if not np.allclose(ordered[index], self.vertices, atol=1e-6 * max(1.0, np.ptp(
                self.vertices))):
            return None  # split vertices of one template vertex lie apart
        return ordered


def same_faces(faces: np.ndarray, template_faces: np.ndarray) -> bool:
    """Equal as sets of oriented triangles (any face order, any starting corner)."""
    if faces.shape != template_faces.shape:
        return False
    return np.array_equal(_canonical_faces(faces), _canonical_faces(template_faces))


def _canonical_faces(faces: np.ndarray) -> np.ndarray:
    faces = np.asarray(faces, dtype=np.int64)
    first = np.argmin(faces, axis=1)
    rolled = np.stack([faces[np.arange(len(faces)), (first + k) % 3] for k in range(3)], 1)
    return rolled[np.lexsort(rolled.T[::-1])]


def mesh_format(filename: str | None, content_type: str | None) -> str:
    suffix = (filename or "").rsplit(".", 1)[-1].lower() if filename and "." in filename else ""
    fmt = FORMATS.get(suffix) or MEDIA_TYPES.get((content_type or "").split(";")[0].lower())
    if fmt is None:
        raise MeshError("unsupported_media_type",
                       f"Cannot tell the mesh format of {filename or 'the upload'!r}: send a "
                       ".glb, .gltf (embedded), .obj, .ply or .stl file.")
    return fmt


def read_mesh(data: bytes, fmt: str, limits: MeshLimits = MeshLimits()) -> MeshFile:
    """The file's triangles, all meshes of its scene merged, in its own axes and units."""
    if fmt in ("glb", "gltf"):
        mesh = GltfReader(data, fmt).mesh()
    else:
        mesh = _read_with_trimesh(data, fmt)
    if len(mesh.faces) == 0:
        raise invalid(f"The {fmt.upper()} file holds no triangles.")
    if not np.isfinite(mesh.vertices).all():
        raise invalid("The mesh has NaN or infinite coordinates.")
    if mesh.faces.min() < 0 or mesh.faces.max() >= len(mesh.vertices):
        raise invalid("The mesh's faces index vertices it does not have.")
    return mesh


def _read_with_trimesh(data: bytes, fmt: str) -> MeshFile:
    try:
        loaded = trimesh.load(io.BytesIO(data), file_type=fmt, process=False, force=None)
    except Exception:  # noqa: BLE001 - trimesh raises many types on bad input; its text
        # ("'NoneType' object is not subscriptable") would tell a client nothing
        raise invalid(f"Not a readable {fmt.upper()} mesh.") from None
    if isinstance(loaded, trimesh.Scene):
        meshes = [m for m in loaded.geometry.values() if isinstance(m, trimesh.Trimesh)]
        if len(meshes) > 1:
            loaded = loaded.to_geometry()
        elif meshes:
            loaded = meshes[0]
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.vertices) == 0:
        raise invalid(f"The {fmt.upper()} file holds no triangle mesh.")
    return MeshFile(fmt, np.asarray(loaded.vertices, dtype=np.float64),
                    np.asarray(loaded.faces, dtype=np.int64))


class GltfReader:
    """A glTF 2.0 document and its buffers; `mesh()` merges every triangle primitive of the
    default scene, placed by its world transform."""

    def __init__(self, data: bytes, fmt: str):
        self.fmt = fmt
        self.notes: list[str] = []
        try:
            self.doc, self.binary = (_split_glb(data) if fmt == "glb"
                                     else (json.loads(data), None))
        except (ValueError, UnicodeDecodeError, struct.error) as error:
            raise invalid(f"Not a readable {fmt.upper()} file: {error}.") from None
        if not isinstance(self.doc, dict):
            raise invalid(f"Not a readable {fmt.upper()} file: the JSON is no object.")
        self._check_extensions()
        self._buffers: dict[int, bytes] = {}

    def _check_extensions(self) -> None:
        supported = {"KHR_mesh_quantization"}
        supported |= {"KHR_draco_mesh_compression"} if _draco() else set()
        supported |= {"EXT_meshopt_compression"} if _meshopt() else set()
        for name in self.doc.get("extensionsRequired", []):
            if name in supported or str(name).startswith(_HARMLESS_PREFIXES):
                continue
            raise MeshError("unsupported_extension", (
                f"The file requires the glTF extension {name}, which this service cannot "
                "decode; export without it (plain or KHR_mesh_quantization"
                + (", Draco" if _draco() else "") + (", meshopt" if _meshopt() else "")
                + " are read)."))

    # --- buffers and accessors ---------------------------------------------------------------

    def buffer(self, index: int) -> bytes:
        if index not in self._buffers:
            spec = self._item("buffers", index)
            uri = spec.get("uri")
            if uri is None:
                if self.binary is None:
                    raise invalid(f"Buffer {index} has no data: send a GLB or an embedded glTF.")
                data = self.binary
            elif isinstance(uri, str) and uri.startswith("data:"):
                try:
                    data = base64.b64decode(uri.split(",", 1)[1], validate=False)
                except (IndexError, binascii.Error):
                    raise invalid(f"Buffer {index} has a malformed data URI.") from None
            else:
                raise invalid(f"Buffer {index} refers to an external file ({str(uri)[:60]!r}): "
                              "send a GLB or a glTF with embedded buffers.")
            self._buffers[index] = data
        return self._buffers[index]

    def view(self, index: int) -> tuple[bytes, int | None]:
        """A buffer view's bytes (decoded when meshopt-compressed) and its byte stride."""
        spec = self._item("bufferViews", index)
        meshopt = spec.get("extensions", {}).get("EXT_meshopt_compression")
        if meshopt is not None:
            return self._meshopt_view(meshopt), meshopt.get("byteStride")
        data = self.buffer(spec.get("buffer", 0))
        start, length = spec.get("byteOffset", 0), spec.get("byteLength", 0)
        if start + length > len(data):
            raise invalid(f"Buffer view {index} runs past the end of its buffer.")
        return data[start:start + length], spec.get("byteStride")

    def _meshopt_view(self, spec: dict) -> bytes:
        import meshopt

        data = self.buffer(spec.get("buffer", 0))
        start, length = spec.get("byteOffset", 0), spec.get("byteLength", 0)
        try:
            decoded = meshopt.decode_gltf_buffer(
                data[start:start + length], int(spec["count"]), int(spec["byteStride"]),
                spec["mode"], spec.get("filter", "NONE"))
        except (KeyError, ValueError, RuntimeError) as error:
            raise invalid(f"A meshopt-compressed buffer view does not decode ({error}).") from None
        return np.ascontiguousarray(decoded).tobytes()

    def accessor(self, index: int) -> np.ndarray:
        """(count, components) values, dequantised when normalised; float64 or int64."""
        spec = self._item("accessors", index)
        try:
            dtype = np.dtype(_COMPONENTS[spec["componentType"]]).newbyteorder("<")
            width, count = _SIZES[spec["type"]], int(spec["count"])
        except KeyError as error:
            raise invalid(f"Accessor {index} has an unknown type or component ({error}).") from None
        values = np.zeros((count, width), dtype=dtype)
        if "bufferView" in spec:
            data, stride = self.view(spec["bufferView"])
            values = _strided(data, spec.get("byteOffset", 0), stride, dtype, width, count, index)
        values = values.copy()
        sparse = spec.get("sparse")
        if sparse:
            changed = int(sparse.get("count", 0))
            where = self._sparse_part(sparse["indices"], 1, changed)[:, 0].astype(np.int64)
            if changed and (where.min() < 0 or where.max() >= count):
                raise invalid(f"Accessor {index}'s sparse indices run past its count.")
            values[where] = self._sparse_part(sparse["values"], width, changed, dtype=dtype)
        if spec.get("normalized") and dtype.kind in "iu":
            top = float(np.iinfo(dtype).max)
            return np.maximum(values.astype(np.float64) / top, -1.0)
        return values.astype(np.float64 if dtype.kind == "f" else np.int64)

    def _sparse_part(self, spec, width, count, dtype=None):
        dtype = dtype if dtype is not None else np.dtype(_COMPONENTS[spec["componentType"]])
        data, _ = self.view(spec["bufferView"])
        return _strided(data, spec.get("byteOffset", 0), None, dtype, width, count, -1)

    def _item(self, kind: str, index) -> dict:
        items = self.doc.get(kind, [])
        if not isinstance(index, int) or not 0 <= index < len(items):
            raise invalid(f"The file refers to {kind[:-1]} {index}, which it does not have.")
        return items[index]

    # --- the scene ---------------------------------------------------------------------------

    def world_matrices(self) -> list[np.ndarray]:
        nodes = self.doc.get("nodes", [])
        parent = {}
        for i, node in enumerate(nodes):
            for child in node.get("children", []):
                parent[child] = i
        world: list[np.ndarray | None] = [None] * len(nodes)

        def resolve(i: int, depth: int = 0) -> np.ndarray:
            if world[i] is None:
                if depth > len(nodes):
                    raise invalid("The file's node hierarchy has a cycle.")
                local = _local_matrix(nodes[i])
                world[i] = local if i not in parent else resolve(parent[i], depth + 1) @ local
            return world[i]

        return [resolve(i) for i in range(len(nodes))]

    def scene_nodes(self) -> list[int]:
        """The nodes of the default scene (every node when there is no scene)."""
        nodes = self.doc.get("nodes", [])
        scenes = self.doc.get("scenes", [])
        if not scenes:
            return list(range(len(nodes)))
        roots = self._item("scenes", self.doc.get("scene", 0)).get("nodes", [])
        seen, stack = [], list(roots)
        while stack:
            i = stack.pop()
            if not isinstance(i, int) or not 0 <= i < len(nodes) or i in seen:
                continue
            seen.append(i)
            stack.extend(nodes[i].get("children", []))
        return seen

    def mesh(self) -> MeshFile:
        world = self.world_matrices()
        parts, faces, indices, offset = [], [], [], 0
        for i in self.scene_nodes():
            node = self.doc["nodes"][i]
            if "mesh" not in node:
                continue
            for primitive in self._item("meshes", node["mesh"]).get("primitives", []):
                positions, corners, template_index, attributes, quantised = \
                    self._primitive(primitive)
                if corners is None:
                    continue
                if "skin" in node:
                    positions = self._skinned(node, positions, attributes, quantised)
                else:
                    positions = _apply(world[i], positions)
                parts.append(positions)
                faces.append(corners + offset)
                indices.append(template_index)
                offset += len(positions)
        if not parts:
            raise invalid(f"The {self.fmt.upper()} file holds no triangle mesh.")
        template_index = None
        if len(parts) == 1 and indices[0] is not None:
            template_index = indices[0]
        return MeshFile(self.fmt, np.concatenate(parts), np.concatenate(faces), template_index,
                        "skinned" in self.notes)

    def _primitive(self, primitive: dict):
        """Positions, (F, 3) triangles (None for points and lines), the template index, an
        attribute reader of one primitive, and whether its positions are quantised."""
        mode = primitive.get("mode", 4)
        if mode not in (4, 5, 6):
            return None, None, None, None, False
        draco = primitive.get("extensions", {}).get("KHR_draco_mesh_compression")
        if draco is not None and _draco():
            return self._draco_primitive(primitive, draco, mode)
        attributes = primitive.get("attributes", {})
        if "POSITION" not in attributes:
            raise invalid("A mesh primitive has no POSITION attribute.")
        positions = self.accessor(attributes["POSITION"])[:, :3]
        quantised = self._item("accessors", attributes["POSITION"]).get("componentType") != 5126
        if "indices" in primitive:
            corners = self.accessor(primitive["indices"])[:, 0]
        else:
            corners = np.arange(len(positions))
        template_index = (self.accessor(attributes[TEMPLATE_INDEX])[:, 0].astype(np.int64)
                          if TEMPLATE_INDEX in attributes else None)
        return (positions, _triangles(corners, mode), template_index,
                lambda name: self.accessor(attributes[name]) if name in attributes else None,
                quantised)

    def _draco_primitive(self, primitive: dict, spec: dict, mode: int):
        import DracoPy

        data, _ = self.view(spec["bufferView"])
        try:
            decoded = DracoPy.decode(data)
        except Exception as error:  # noqa: BLE001 - DracoPy raises its own types
            raise invalid(f"A Draco-compressed primitive does not decode ({error}).") from None
        ids = spec.get("attributes", {})

        def attribute(name):
            if name not in ids:
                return None
            found = decoded.get_attribute_by_unique_id(ids[name])
            if found is None:
                return None
            values = np.asarray(found["data"])
            values = values.reshape(len(values), -1)
            accessor = self.doc["accessors"][primitive["attributes"][name]]
            if accessor.get("normalized") and values.dtype.kind in "iu":
                return values / float(np.iinfo(values.dtype).max)
            return values.astype(np.float64)

        positions = np.asarray(decoded.points, dtype=np.float64).reshape(-1, 3)
        faces = np.asarray(decoded.faces, dtype=np.int64).reshape(-1, 3)
        template_index = attribute(TEMPLATE_INDEX)
        if template_index is not None:
            template_index = template_index[:, 0].astype(np.int64)
        self.notes.append("draco")
        return positions, faces, template_index, attribute, False

    def _skinned(self, node: dict, positions: np.ndarray, attribute,
                 quantised: bool) -> np.ndarray:
        """A skinned primitive's positions in the bind pose.

        glTF ignores a skinned mesh node's own transform; the skin's joints place it. When
        every joint's world matrix times its inverse bind matrix is the same matrix (the file
        is in its bind pose, as a quantiser or a parent scale may leave it), that matrix
        places the mesh. A posed skeleton with float positions: the positions as stored are
        the bind pose (the service's own GLBs carry the rest body so). A posed skeleton with
        quantised positions (whose dequantisation lives in the inverse bind matrices): the
        body as an engine shows it, skinned by the file's own skeleton.
        """
        skin = self._item("skins", node["skin"])
        joints = skin.get("joints", [])
        world = self.world_matrices()
        if "inverseBindMatrices" in skin:
            inverse_bind = self.accessor(skin["inverseBindMatrices"]).reshape(-1, 4, 4)
            inverse_bind = inverse_bind.transpose(0, 2, 1)  # column-major
        else:
            inverse_bind = np.tile(np.eye(4), (len(joints), 1, 1))
        if len(inverse_bind) != len(joints) or not joints:
            raise invalid("A skin's inverse bind matrices do not match its joints.")
        joint_world = np.stack([world[self._index("nodes", j)] for j in joints])
        transforms = joint_world @ inverse_bind  # (J, 4, 4)
        spread = np.abs(transforms - transforms[:1]).max()
        if spread < 1e-5 * max(1.0, np.abs(transforms[0]).max()):
            return _apply(transforms[0], positions)
        if not quantised:
            return positions
        blended = np.zeros((len(positions), 4, 4))
        for set_index in range(4):
            ids, weights = attribute(f"JOINTS_{set_index}"), attribute(f"WEIGHTS_{set_index}")
            if ids is None or weights is None:
                break
            ids = ids.astype(np.int64)
            if ids.max() >= len(joints):
                raise invalid("A vertex is skinned to a joint its skin does not have.")
            blended += np.einsum("vk,vkij->vij", weights, transforms[ids])
        self.notes.append("skinned")
        return _apply_each(blended, positions)

    def _index(self, kind: str, index) -> int:
        self._item(kind, index)
        return index


def _split_glb(data: bytes) -> tuple[dict, bytes | None]:
    if len(data) < 20:
        raise ValueError("too short for a GLB")
    magic, version, length = struct.unpack_from("<III", data, 0)
    if magic != _GLB_MAGIC:
        raise ValueError("no GLB header")
    if version != 2:
        raise ValueError(f"GLB version {version}; glTF 2.0 is read")
    chunks, offset = {}, 12
    while offset + 8 <= min(length, len(data)):
        size, kind = struct.unpack_from("<II", data, offset)
        chunks.setdefault(kind, data[offset + 8:offset + 8 + size])
        offset += 8 + size + (-size % 4)
    if _CHUNK_JSON not in chunks:
        raise ValueError("no JSON chunk")
    return json.loads(chunks[_CHUNK_JSON]), chunks.get(_CHUNK_BIN)


def _strided(data: bytes, offset: int, stride: int | None, dtype: np.dtype, width: int,
             count: int, index: int) -> np.ndarray:
    element = dtype.itemsize * width
    stride = stride or element
    if count and offset + stride * (count - 1) + element > len(data):
        raise invalid(f"Accessor {index} runs past the end of its buffer view.")
    raw = np.frombuffer(data, dtype=np.uint8, count=len(data) - offset, offset=offset)
    if count == 0:
        return np.zeros((0, width), dtype=dtype)
    rows = np.lib.stride_tricks.as_strided(raw, shape=(count, element), strides=(stride, 1))
    return np.ascontiguousarray(rows).view(dtype).reshape(count, width)


def _triangles(corners: np.ndarray, mode: int) -> np.ndarray:
    corners = np.asarray(corners, dtype=np.int64)
    if mode == 4:
        return corners[: len(corners) // 3 * 3].reshape(-1, 3)
    if len(corners) < 3:
        return np.zeros((0, 3), dtype=np.int64)
    k = np.arange(len(corners) - 2)
    if mode == 5:  # strip: every other triangle flipped to keep the winding
        even = (k % 2) == 0
        return np.stack([corners[k], np.where(even, corners[k + 1], corners[k + 2]),
                         np.where(even, corners[k + 2], corners[k + 1])], 1)
    return np.stack([np.full_like(k, corners[0]), corners[k + 1], corners[k + 2]], 1)  # fan


def _local_matrix(node: dict) -> np.ndarray:
    if "matrix" in node:
        matrix = np.asarray(node["matrix"], dtype=np.float64)
        if matrix.shape != (16,) or not np.isfinite(matrix).all():
            raise invalid("A node's matrix is not 16 finite numbers.")
        return matrix.reshape(4, 4).T  # column-major
    x, y, z, w = np.asarray(node.get("rotation", [0, 0, 0, 1]), dtype=np.float64)
    norm = np.sqrt(x * x + y * y + z * z + w * w) or 1.0
    x, y, z, w = x / norm, y / norm, z / norm, w / norm
    rotation = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                         [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                         [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    matrix = np.eye(4)
    matrix[:3, :3] = rotation * np.asarray(node.get("scale", [1, 1, 1]), dtype=np.float64)
    matrix[:3, 3] = node.get("translation", [0, 0, 0])
    if not np.isfinite(matrix).all():
        raise invalid("A node's transform is not finite.")
    return matrix


def _apply(matrix: np.ndarray, points: np.ndarray) -> np.ndarray:
    return points @ matrix[:3, :3].T + matrix[:3, 3]


def _apply_each(matrices: np.ndarray, points: np.ndarray) -> np.ndarray:
    return np.einsum("vij,vj->vi", matrices[:, :3, :3], points) + matrices[:, :3, 3]


def _draco() -> bool:
    try:
        import DracoPy  # noqa: F401
    except ImportError:
        return False
    return True


def _meshopt() -> bool:
    try:
        import meshopt  # noqa: F401
    except ImportError:
        return False
    return True
