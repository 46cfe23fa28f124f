"""glTF 2.0 (GLB, embedded .gltf) -> one triangle mesh, read without trusting the file.

The document is validated first (service/meshes/gltf_document.py: types, ranges, list sizes;
orjson refuses JSON nested over 1,024 deep). Then every byte range is checked against the real
size of its buffer in Python integers before numpy touches it, and arrays are only made by
`np.frombuffer` over ranges known to lie inside the buffer: no strided view of unchecked
memory. Element counts are bounded by MeshLimits and by what the bytes can hold, and the
decoders (meshopt, Draco) are asked for at most that many elements, so a small upload cannot
make a large allocation.
"""

import base64
import binascii
import importlib
import struct
from functools import cache

import numpy as np
import orjson
from pydantic import ValidationError

from service.meshes import gltf_document as gd
from service.meshes.mesh import MeshError, MeshFile, MeshLimits, invalid

_COMPONENTS = {5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16, 5125: np.uint32,
               5126: np.float32}
_WIDTHS = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}
# Extensions that change no vertex position: a file may require them.
_HARMLESS_PREFIXES = ("KHR_materials_", "KHR_texture_", "EXT_texture_", "KHR_lights_",
                      "MSFT_texture_", "KHR_xmp")
_GLB_MAGIC, _CHUNK_JSON, _CHUNK_BIN = 0x46546C67, 0x4E4F534A, 0x004E4942
SKIN_BLOCK = 65_536  # vertices blended at once: (block, 4, 4) float64 is 8 MB
TEMPLATE_INDEX = "_TEMPLATE_INDEX"


def split_glb(data: bytes) -> tuple[bytes, bytes | None]:
    """The JSON and BIN chunks of a GLB container."""
    if len(data) < 20:
        raise invalid("Not a readable GLB file: too short for a GLB.")
    magic, version, length = struct.unpack_from("<III", data, 0)
    if magic != _GLB_MAGIC:
        raise invalid("Not a readable GLB file: no GLB header.")
    if version != 2:
        raise invalid(f"Not a readable GLB file: GLB version {version}; glTF 2.0 is read.")
    chunks, offset, end = {}, 12, min(length, len(data))
    while offset + 8 <= end:
        size, kind = struct.unpack_from("<II", data, offset)
        if offset + 8 + size > end:
            raise invalid(f"Not a readable GLB file: a chunk of {size} bytes runs past the end "
                          "of the file.")
        chunks.setdefault(kind, data[offset + 8:offset + 8 + size])
        offset += 8 + size + (-size % 4)
    if _CHUNK_JSON not in chunks:
        raise invalid("Not a readable GLB file: no JSON chunk.")
    return chunks[_CHUNK_JSON], chunks.get(_CHUNK_BIN)


def parse_document(text: bytes, fmt: str) -> gd.Document:
    try:
        raw = orjson.loads(text)
    except orjson.JSONDecodeError as error:
        raise invalid(f"Not a readable {fmt.upper()} file: its JSON does not parse "
                      f"({error.msg}).") from None
    if not isinstance(raw, dict):
        raise invalid(f"Not a readable {fmt.upper()} file: the JSON is no object.")
    return _validated(gd.Document, raw)


def _range(start: int, length: int, size: int, what: str) -> None:
    if start + length > size:
        raise invalid(f"{what} runs past the end of its buffer ({start} + {length} bytes of "
                      f"{size}).")


class GltfReader:
    """A validated glTF document and its buffers; `mesh()` merges every triangle primitive of
    the default scene, placed by its world transform."""

    def __init__(self, data: bytes, fmt: str, limits: MeshLimits):
        self.fmt, self.limits, self.upload_bytes = fmt, limits, len(data)
        self.notes: list[str] = []
        text, self.binary = split_glb(data) if fmt == "glb" else (data, None)
        self.doc = parse_document(text, fmt)
        self._check_extensions()
        self._buffers: dict[int, bytes] = {}

    def _check_extensions(self) -> None:
        supported = {"KHR_mesh_quantization"}
        supported |= {"KHR_draco_mesh_compression"} if _available("DracoPy") else set()
        supported |= {"EXT_meshopt_compression"} if _available("meshopt") else set()
        for name in self.doc.extensionsRequired:
            if name in supported or name.startswith(_HARMLESS_PREFIXES):
                continue
            raise MeshError("unsupported_extension", (
                f"The file requires the glTF extension {name[:80]}, which this service cannot "
                "decode; export without it (plain or KHR_mesh_quantization"
                + (", Draco" if _available("DracoPy") else "")
                + (", meshopt" if _available("meshopt") else "") + " are read)."))

    def _item(self, kind: str, index: int):
        items = getattr(self.doc, kind)
        if not 0 <= index < len(items):
            raise invalid(f"The file refers to {kind[:-1]} {index}, which it does not have.")
        return items[index]

    # --- buffers and accessors ---------------------------------------------------------------

    def buffer(self, index: int) -> bytes:
        if index not in self._buffers:
            uri = self._item("buffers", index).uri
            if uri is None:
                if self.binary is None:
                    raise invalid(f"Buffer {index} has no data: send a GLB or an embedded glTF.")
                data = self.binary
            elif uri.startswith("data:"):
                try:
                    data = base64.b64decode(uri.split(",", 1)[1], validate=False)
                except (IndexError, binascii.Error):
                    raise invalid(f"Buffer {index} has a malformed data URI.") from None
            else:
                raise invalid(f"Buffer {index} refers to an external file ({uri[:60]!r}): "
                              "send a GLB or a glTF with embedded buffers.")
            self._buffers[index] = data
        return self._buffers[index]

    def view(self, index: int, most_bytes: int) -> tuple[memoryview, int | None]:
        """A buffer view's bytes (decoded when meshopt-compressed, to at most `most_bytes`)
        and its byte stride."""
        spec = self._item("bufferViews", index)
        if "EXT_meshopt_compression" in spec.extensions:
            meshopt = _validated(gd.MeshoptView, spec.extensions["EXT_meshopt_compression"],
                                 f"bufferViews.{index}.extensions.EXT_meshopt_compression")
            return self._meshopt_view(meshopt, index, most_bytes), meshopt.byteStride
        data = self.buffer(spec.buffer)
        _range(spec.byteOffset, spec.byteLength, len(data), f"Buffer view {index}")
        return memoryview(data)[spec.byteOffset:spec.byteOffset + spec.byteLength], \
            spec.byteStride

    def _meshopt_view(self, spec: gd.MeshoptView, index: int, most_bytes: int) -> memoryview:
        import meshopt

        data = self.buffer(spec.buffer)
        _range(spec.byteOffset, spec.byteLength, len(data), f"Buffer view {index}'s meshopt data")
        if spec.count * spec.byteStride > most_bytes:
            raise invalid(f"Buffer view {index} decodes to {spec.count} x {spec.byteStride} "
                          f"bytes, more than its accessor may hold ({most_bytes}).")
        compressed = bytes(data[spec.byteOffset:spec.byteOffset + spec.byteLength])
        try:
            decoded = meshopt.decode_gltf_buffer(compressed, spec.count, spec.byteStride,
                                                 spec.mode, spec.filter)
        except (ValueError, RuntimeError) as error:
            raise invalid(f"The meshopt-compressed buffer view {index} does not decode "
                          f"({error}).") from None
        return memoryview(np.ascontiguousarray(decoded).tobytes())

    def accessor(self, index: int, most: int) -> np.ndarray:
        """(count, components) values, dequantised when normalised; float64 or int64. At most
        `most` elements, and no more than the upload's bytes could store."""
        spec = self._item("accessors", index)
        dtype = np.dtype(_COMPONENTS[spec.componentType]).newbyteorder("<")
        width = _WIDTHS[spec.type]
        element = dtype.itemsize * width
        if spec.count > most:
            raise invalid(f"Accessor {index} has {spec.count} elements; at most {most} are "
                          "read here.")
        if spec.bufferView is None:
            if spec.count * element > self.upload_bytes:
                raise invalid(f"Accessor {index} has no buffer view and {spec.count} elements: "
                              "more than the upload's bytes could hold.")
            values = np.zeros((spec.count, width), dtype=dtype)
        else:
            # an interleaved meshopt stream may be wider than the element, within reason
            data, stride = self.view(spec.bufferView, 4 * spec.count * element + 256)
            values = _elements(data, spec.byteOffset, stride, dtype, width, spec.count,
                               f"Accessor {index}")
        if spec.sparse is not None:
            self._apply_sparse(values, spec, index)
        if spec.normalized and dtype.kind in "iu":
            top = float(np.iinfo(dtype).max)
            return np.maximum(values.astype(np.float64) / top, -1.0)
        return values.astype(np.float64 if dtype.kind == "f" else np.int64)

    def _apply_sparse(self, values: np.ndarray, spec: gd.Accessor, index: int) -> None:
        sparse = spec.sparse
        if sparse.count > spec.count:
            raise invalid(f"Accessor {index}'s sparse count {sparse.count} is over its count "
                          f"{spec.count}.")
        where_type = np.dtype(_COMPONENTS[sparse.indices.componentType]).newbyteorder("<")
        data, _ = self.view(sparse.indices.bufferView, sparse.count * 4 + 256)
        where = _elements(data, sparse.indices.byteOffset, None, where_type, 1, sparse.count,
                          f"Accessor {index}'s sparse indices")[:, 0].astype(np.int64)
        if where.max() >= spec.count:
            raise invalid(f"Accessor {index}'s sparse indices run past its count.")
        data, _ = self.view(sparse.values.bufferView, values.nbytes + 256)
        values[where] = _elements(data, sparse.values.byteOffset, None, values.dtype,
                                  values.shape[1], sparse.count, f"Accessor {index}'s sparse "
                                  "values")

    # --- the scene ---------------------------------------------------------------------------

    def world_matrices(self) -> list[np.ndarray]:
        """Each node's world transform, parents before children, without recursion (a chain of
        nodes may be as long as the file allows)."""
        nodes = self.doc.nodes
        parent: dict[int, int] = {}
        for i, node in enumerate(nodes):
            for child in node.children:
                if child >= len(nodes):
                    raise invalid(f"Node {i} has a child {child} the file does not have.")
                if child in parent or child == i:
                    raise invalid(f"Node {child} has two parents, or is its own: the node "
                                  "hierarchy is no tree.")
                parent[child] = i
        world: list[np.ndarray | None] = [None] * len(nodes)
        for start in range(len(nodes)):
            chain, i = [], start
            while world[i] is None:
                chain.append(i)
                if i not in parent:
                    break
                i = parent[i]
                if len(chain) > len(nodes):
                    raise invalid("The file's node hierarchy has a cycle.")
            for j in reversed(chain):
                local = _local_matrix(nodes[j])
                world[j] = local if j not in parent else world[parent[j]] @ local
        return world

    def scene_nodes(self) -> list[int]:
        """The nodes of the default scene (every node when there is no scene)."""
        nodes = self.doc.nodes
        if not self.doc.scenes:
            return list(range(len(nodes)))
        roots = self._item("scenes", self.doc.scene or 0).nodes
        seen, order, stack = set(), [], list(roots)
        while stack:
            i = stack.pop()
            if i >= len(nodes) or i in seen:
                continue
            seen.add(i)
            order.append(i)
            stack.extend(nodes[i].children)
        return order

    def mesh(self) -> MeshFile:
        with np.errstate(all="ignore"):  # overflow to inf is refused by read_mesh's check
            world = self.world_matrices()
            parts, faces, indices, vertices, triangles = [], [], [], 0, 0
            for i in self.scene_nodes():
                node = self.doc.nodes[i]
                if node.mesh is None:
                    continue
                for primitive in self._item("meshes", node.mesh).primitives:
                    read = self._primitive(primitive, vertices, triangles)
                    if read is None:
                        continue
                    positions, corners, template_index, attributes, quantised = read
                    if node.skin is not None:
                        positions = self._skinned(node, positions, attributes, quantised, world)
                    else:
                        positions = _apply(world[i], positions)
                    parts.append(positions)
                    faces.append(corners + vertices)
                    indices.append(template_index)
                    vertices += len(positions)
                    triangles += len(corners)
        if not parts:
            raise invalid(f"The {self.fmt.upper()} file holds no triangle mesh.")
        template_index = indices[0] if len(parts) == 1 else None
        return MeshFile(self.fmt, np.concatenate(parts), np.concatenate(faces), template_index,
                        "skinned" in self.notes or "t_bind" in self.notes)

    def _room(self, vertices: int, triangles: int) -> tuple[int, int]:
        """The vertices and triangle corners the primitives still read may hold."""
        return (self.limits.max_vertices - vertices,
                3 * (self.limits.max_faces - triangles) + 2)  # a strip's two extra corners

    def _primitive(self, primitive: gd.Primitive, vertices: int, triangles: int):
        """Positions, (F, 3) triangles, the template index, an attribute reader of one
        primitive, and whether its positions are quantised; None for points and lines."""
        if primitive.mode not in (4, 5, 6):
            return None
        vertex_room, corner_room = self._room(vertices, triangles)
        draco = primitive.extensions.get("KHR_draco_mesh_compression")
        if draco is not None and _available("DracoPy"):
            return self._draco_primitive(primitive, draco, vertex_room, corner_room)
        attributes = primitive.attributes
        if "POSITION" not in attributes:
            raise invalid("A mesh primitive has no POSITION attribute.")
        position_spec = self._item("accessors", attributes["POSITION"])
        if position_spec.type != "VEC3":
            raise invalid(f"Accessor {attributes['POSITION']} (POSITION) is "
                          f"{position_spec.type}, not VEC3.")
        positions = self._vertex_attribute(attributes["POSITION"], vertex_room, "POSITION")
        count = len(positions)
        if primitive.indices is not None:
            index_spec = self._item("accessors", primitive.indices)
            if index_spec.type != "SCALAR" or index_spec.componentType not in (5121, 5123, 5125):
                raise invalid(f"Accessor {primitive.indices} (indices) is not unsigned integer "
                              "scalars.")
            if index_spec.count > corner_room:
                raise invalid(f"Accessor {primitive.indices} (indices) has count "
                              f"{index_spec.count}: the mesh would have more than the "
                              f"{self.limits.max_faces} triangles read here.")
            corners = self.accessor(primitive.indices, corner_room)[:, 0]
        else:
            if count > corner_room:
                raise invalid(f"The mesh would have more than the {self.limits.max_faces} "
                              "triangles read here.")
            corners = np.arange(count)

        def attribute(name: str) -> np.ndarray | None:
            if name not in attributes:
                return None
            values = self._vertex_attribute(attributes[name], count, name)
            if len(values) != count:
                raise invalid(f"The {name} attribute has {len(values)} values for {count} "
                              "vertices.")
            return values

        template_index = attribute(TEMPLATE_INDEX)
        if template_index is not None:
            template_index = template_index[:, 0].astype(np.int64)
        return (positions, _triangles(corners, primitive.mode), template_index, attribute,
                position_spec.componentType != 5126)

    def _vertex_attribute(self, index: int, most: int, name: str) -> np.ndarray:
        count = self._item("accessors", index).count
        if count > most:
            raise invalid(f"Accessor {index} ({name}) has count {count}: the mesh would have "
                          f"more than the {self.limits.max_vertices} vertices read here.")
        return self.accessor(index, most)

    def _draco_primitive(self, primitive: gd.Primitive, spec, vertex_room: int,
                         corner_room: int):
        import DracoPy

        spec = _validated(gd.DracoPrimitive, spec, "extensions.KHR_draco_mesh_compression")
        data, _ = self.view(spec.bufferView, 0)
        data = bytes(data)
        points, faces = draco_counts(data)
        if points > vertex_room or 3 * faces > corner_room:
            raise invalid(f"A Draco-compressed primitive holds {points} vertices and {faces} "
                          f"triangles; at most {self.limits.max_vertices} and "
                          f"{self.limits.max_faces} are read here.")
        try:
            decoded = DracoPy.decode(data)
        except Exception as error:  # noqa: BLE001 - DracoPy raises its own types
            raise invalid(f"A Draco-compressed primitive does not decode ({error}).") from None
        positions = np.asarray(decoded.points, dtype=np.float64).reshape(-1, 3)
        triangles = np.asarray(decoded.faces, dtype=np.int64).reshape(-1, 3)
        if len(positions) > vertex_room:
            raise invalid(f"The mesh has more than {self.limits.max_vertices} vertices.")

        def attribute(name: str) -> np.ndarray | None:
            if name not in spec.attributes or name not in primitive.attributes:
                return None
            found = decoded.get_attribute_by_unique_id(spec.attributes[name])
            if found is None:
                return None
            values = np.asarray(found["data"])
            values = values.reshape(len(values), -1)
            if len(values) != len(positions):
                raise invalid(f"The Draco {name} attribute has {len(values)} values for "
                              f"{len(positions)} vertices.")
            if (self._item("accessors", primitive.attributes[name]).normalized
                    and values.dtype.kind in "iu"):
                return values / float(np.iinfo(values.dtype).max)
            return values.astype(np.float64)

        template_index = attribute(TEMPLATE_INDEX)
        if template_index is not None:
            template_index = template_index[:, 0].astype(np.int64)
        self.notes.append("draco")
        return positions, triangles, template_index, attribute, False

    def _skinned(self, node: gd.Node, positions: np.ndarray, attribute, quantised: bool,
                 world: list[np.ndarray]) -> np.ndarray:
        """A skinned primitive's positions in the bind pose.

        glTF ignores a skinned mesh node's own transform; the skin's joints place it. When
        every joint's world matrix times its inverse bind matrix is the same matrix (the file
        is in its bind pose, as a quantiser or a parent scale may leave it), that matrix
        places the mesh. A posed skeleton with float positions: the positions as stored are
        the bind pose (the service's own GLBs carry the rest body so, unless their skin's extras
        say `"bind": "t"`: then the body is posed, and fitted as such). A posed skeleton with
        quantised positions (whose dequantisation lives in the inverse bind matrices): the
        body as an engine shows it, skinned by the file's own skeleton.
        """
        skin = self._item("skins", node.skin)
        extras = (skin.model_extra or {}).get("extras")
        if isinstance(extras, dict) and extras.get("bind") == "t":  # the service's bind=t
            self.notes.append("t_bind")  # the stored body is T-posed: no rest body
        joints = skin.joints
        if max(joints) >= len(world):
            raise invalid("A skin names a joint node the file does not have.")
        if skin.inverseBindMatrices is not None:
            spec = self._item("accessors", skin.inverseBindMatrices)
            if spec.type != "MAT4":
                raise invalid(f"Accessor {skin.inverseBindMatrices} (inverse bind matrices) is "
                              "not MAT4.")
            inverse_bind = self.accessor(skin.inverseBindMatrices, len(joints)).reshape(-1, 4, 4)
            inverse_bind = inverse_bind.transpose(0, 2, 1)  # column-major
        else:
            inverse_bind = np.tile(np.eye(4), (len(joints), 1, 1))
        if len(inverse_bind) != len(joints):
            raise invalid("A skin's inverse bind matrices do not match its joints.")
        transforms = np.stack([world[j] for j in joints]) @ inverse_bind  # (J, 4, 4)
        spread = np.abs(transforms - transforms[:1]).max()
        if spread < 1e-5 * max(1.0, np.abs(transforms[0]).max()):
            return _apply(transforms[0], positions)
        if not quantised:
            return positions
        sets = []
        for set_index in range(4):
            ids, weights = attribute(f"JOINTS_{set_index}"), attribute(f"WEIGHTS_{set_index}")
            if ids is None or weights is None:
                break
            if ids.shape[1] != 4 or weights.shape[1] != 4:
                raise invalid(f"JOINTS_{set_index} and WEIGHTS_{set_index} are not VEC4.")
            ids = ids.astype(np.int64)
            if ids.min() < 0 or ids.max() >= len(joints):
                raise invalid("A vertex is skinned to a joint its skin does not have.")
            sets.append((ids, weights))
        self.notes.append("skinned")
        return _skin(positions, transforms, sets)


def draco_counts(data: bytes) -> tuple[int, int]:
    """(points, faces) from a Draco mesh bitstream's header, read before decoding: the
    decoder allocates whatever the header says (a 3 kB grid declares two million triangles)."""
    if len(data) < 11 or data[:5] != b"DRACO":
        raise invalid("A Draco-compressed primitive has no Draco header.")
    major, minor, encoder, method = data[5], data[6], data[7], data[8]
    flags = int.from_bytes(data[9:11], "little")
    if encoder != 1:
        raise invalid("A Draco-compressed primitive is not a triangle mesh.")
    if (major, minor) < (2, 2) or major > 2:
        raise invalid(f"Draco bitstream version {major}.{minor} is not read; 2.2 is (every "
                      "Draco encoder since 2018 writes it).")
    if flags & 0x8000:
        raise invalid("A Draco bitstream with metadata is not read: encode without it.")
    offset = 11
    if method == 0:  # sequential: faces, points
        faces, offset = _varint(data, offset)
        points, _ = _varint(data, offset)
    elif method == 1:  # edgebreaker: traversal type, vertices, faces
        points, offset = _varint(data, offset + 1)
        faces, _ = _varint(data, offset)
    else:
        raise invalid(f"Unknown Draco encoding method {method}.")
    return points, faces


def _varint(data: bytes, offset: int) -> tuple[int, int]:
    value, shift = 0, 0
    while offset < len(data) and shift < 64:
        byte = data[offset]
        value |= (byte & 0x7F) << shift
        offset += 1
        if not byte & 0x80:
            return value, offset
        shift += 7
    raise invalid("A Draco-compressed primitive's header is cut short.")


def _validated(model, raw, *where: str):
    """`raw` as the pydantic model; its first problem as a MeshError naming the field's path
    (`where` leads to `raw` in the document)."""
    try:
        return model.model_validate(raw)
    except ValidationError as error:
        first = error.errors()[0]
        field = ".".join(str(part) for part in (*where, *first["loc"]))
        raise invalid(f"The glTF field {field} is invalid: {first['msg']}.") from None


def _elements(data: memoryview, offset: int, stride: int | None, dtype: np.dtype, width: int,
              count: int, what: str) -> np.ndarray:
    """(count, width) values from `data`, `stride` bytes apart from `offset`, copied out
    through np.frombuffer over a range that lies inside `data`."""
    element = dtype.itemsize * width
    stride = stride or element
    if stride < element:
        raise invalid(f"{what}: byte stride {stride} is less than its element's {element} "
                      "bytes.")
    if offset % dtype.itemsize or stride % dtype.itemsize:
        raise invalid(f"{what}: byte offset {offset} or stride {stride} is not a multiple of "
                      f"its component's {dtype.itemsize} bytes.")
    needed = stride * (count - 1) + element
    if offset + needed > len(data):
        raise invalid(f"{what} runs past the end of its buffer view ({offset} + {needed} bytes "
                      f"of {len(data)}).")
    if stride == element:
        return np.frombuffer(data, dtype=dtype, count=count * width,
                             offset=offset).reshape(count, width).copy()
    rows = np.zeros(count * stride, dtype=np.uint8)
    rows[:needed] = np.frombuffer(data, dtype=np.uint8, count=needed, offset=offset)
    return np.ascontiguousarray(rows.reshape(count, stride)[:, :element]).view(dtype).reshape(
        count, width)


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


def _local_matrix(node: gd.Node) -> np.ndarray:
    if node.matrix is not None:
        return np.asarray(node.matrix, dtype=np.float64).reshape(4, 4).T  # column-major
    x, y, z, w = node.rotation
    norm = np.sqrt(x * x + y * y + z * z + w * w)
    if not np.isfinite(norm) or norm == 0:
        norm = 1.0
    x, y, z, w = x / norm, y / norm, z / norm, w / norm
    rotation = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                         [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                         [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    matrix = np.eye(4)
    matrix[:3, :3] = rotation * np.asarray(node.scale, dtype=np.float64)
    matrix[:3, 3] = node.translation
    return matrix


def _apply(matrix: np.ndarray, points: np.ndarray) -> np.ndarray:
    return points @ matrix[:3, :3].T + matrix[:3, 3]


def _skin(positions: np.ndarray, transforms: np.ndarray, sets: list) -> np.ndarray:
    """Linear blend skinning in blocks of vertices, so that the (V, 4, 4) blend never exists
    whole (2 M vertices would be 256 MB)."""
    posed = np.empty_like(positions)
    for start in range(0, len(positions), SKIN_BLOCK):
        block = slice(start, start + SKIN_BLOCK)
        blended = np.zeros((len(positions[block]), 4, 4))
        for ids, weights in sets:
            for k in range(4):
                blended += weights[block, k, None, None] * transforms[ids[block, k]]
        posed[block] = (np.einsum("vij,vj->vi", blended[:, :3, :3], positions[block])
                        + blended[:, :3, 3])
    return posed


@cache
def _available(module: str) -> bool:
    """Whether an optional decoder (DracoPy, meshopt) imports here; asked once."""
    try:
        importlib.import_module(module)
    except ImportError:
        return False
    return True
