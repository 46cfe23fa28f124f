"""The GLB container: buffer views, accessors and the binary file (`_Builder`), the extensions
it names, and the checks of the arrays that go into it."""

import math
import struct

import numpy as np
import orjson

from model import kernels

GENERATOR = "dspp-humans"


_MAGIC, _VERSION = 0x46546C67, 2


_CHUNK_JSON, _CHUNK_BIN = 0x4E4F534A, 0x004E4942


_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963


_BYTE, _UNSIGNED_BYTE, _UNSIGNED_SHORT, _UNSIGNED_INT, _FLOAT = 5120, 5121, 5123, 5125, 5126


_COMPONENT_TYPES = {np.dtype(np.int8): _BYTE, np.dtype(np.uint8): _UNSIGNED_BYTE,
                    np.dtype(np.uint16): _UNSIGNED_SHORT, np.dtype(np.uint32): _UNSIGNED_INT,
                    np.dtype(np.float32): _FLOAT}


_TYPES = {1: "SCALAR", 2: "VEC2", 3: "VEC3", 4: "VEC4", 16: "MAT4"}


_QUANTIZATION, _MESHOPT, _DRACO = ("KHR_mesh_quantization", "EXT_meshopt_compression",
                                   "KHR_draco_mesh_compression")

_LOD = "MSFT_lod"  # used, not required: a loader without it shows the finest level


class _Builder:
    """Collects bufferViews and accessors over one buffer, every view 4-byte aligned.

    With `meshopt`, vertex attribute and index views are stored EXT_meshopt_compression-encoded
    (ATTRIBUTES and TRIANGLES modes) and point into a fallback buffer that holds no data.
    """

    def __init__(self, meshopt: bool = False):
        self.chunks, self.length = [], 0
        self.views, self.accessors = [], []
        self.meshopt, self.fallback_length = meshopt, 0
        self.extensions: set[str] = set()  # required
        self.optional_extensions: set[str] = set()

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

    def batch_accessors(self, arrays: np.ndarray, target: int | None = None,
                        bounds: bool = False) -> list[int]:
        """An accessor and view per body of (B, N, k) `arrays`, the views over one chunk
        holding them all (a file's bodies at once: one body's accessor cost a fifth of a lod=2
        crowd's per-body time). As `accessor`'s for each body's (N, k); `bounds` for positions,
        (B, N, 3) (a NaN is no bound: the encoders check their arrays finite)."""
        arrays = np.ascontiguousarray(arrays)
        count, rows = arrays.shape[:2]
        stored = math.prod(arrays.shape[2:])
        size = arrays[0].nbytes if count else 0
        start = self._append(memoryview(arrays).cast("B"))
        view = {"buffer": 0, "byteLength": size} | ({} if target is None else {"target": target})
        kind = {"componentType": _COMPONENT_TYPES[arrays.dtype], "count": rows,
                "type": _TYPES[stored]}
        first = len(self.accessors)
        self.views += [{**view, "byteOffset": start + i * size} for i in range(count)]
        self.accessors += [{"bufferView": len(self.views) - count + i, **kind}
                           for i in range(count)]
        if bounds and count:  # of (B, N, 3) positions
            low, high = kernels.bounds(arrays, np.empty((count, 3), arrays.dtype),
                                       np.empty((count, 3), arrays.dtype))
            for accessor, body_low, body_high in zip(self.accessors[first:], low.tolist(),
                                                     high.tolist(), strict=True):
                accessor["min"], accessor["max"] = body_low, body_high
        return list(range(first, len(self.accessors)))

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
        if self.extensions or self.optional_extensions:
            gltf["extensionsUsed"] = sorted(self.extensions | self.optional_extensions)
        if self.extensions:
            gltf["extensionsRequired"] = sorted(self.extensions)
        text = json_bytes(gltf)
        padding = b" " * (-len(text) % 4)
        length = len(text) + len(padding)
        total = 12 + 8 + length + 8 + self.length
        return b"".join([struct.pack("<III", _MAGIC, _VERSION, total),
                         struct.pack("<II", length, _CHUNK_JSON), text, padding,
                         struct.pack("<II", self.length, _CHUNK_BIN), *self.chunks])


class Nodes:
    """A file's node array in glTF order: node dicts (`append`; `nodes[i]` reads one back to
    change it) and runs of nodes already written as JSON text (`extend_text`: the bones of a
    skeleton, `service.gltf.skeleton`), each run known by its nodes' names."""

    def __init__(self):
        self._parts: list[dict | bytes] = []
        self._dicts: dict[int, dict] = {}
        self._names: list[tuple[int, list[str]]] = []  # (first node, names) of each run
        self._count = 0

    def __len__(self) -> int:
        return self._count

    def __getitem__(self, index: int) -> dict:
        return self._dicts[index]

    def append(self, node: dict) -> int:
        self._parts.append(node)
        self._dicts[self._count] = node
        self._count += 1
        return self._count - 1

    def extend_text(self, text: bytes, names: list[str]) -> None:
        """A run of `len(names)` nodes whose JSON objects, comma-separated, are `text`."""
        self._parts.append(text)
        self._names.append((self._count, names))
        self._count += len(names)

    def index(self) -> dict[str, int]:
        """Every node's index by its name."""
        index = {node["name"]: i for i, node in self._dicts.items() if "name" in node}
        for first, names in self._names:
            index.update(zip(names, range(first, first + len(names)), strict=True))
        return index

    def fragment(self) -> orjson.Fragment:
        """The node array as JSON, for `json_bytes` to write as it is."""
        pieces = [b","] * (2 * len(self._parts) + 1)  # "[", part, ",", part, ..., "]": one copy
        pieces[1::2] = [part if isinstance(part, bytes) else json_bytes(part)
                        for part in self._parts]
        pieces[0], pieces[-1] = b"[", b"]"
        return orjson.Fragment(b"".join(pieces) if self._parts else b"[]")


def json_bytes(value) -> bytes:
    """orjson (twenty times faster than json.dumps on a file's skeleton nodes), numpy arrays
    written natively."""
    return orjson.dumps(value, default=_json_default, option=orjson.OPT_SERIALIZE_NUMPY)


def _json_default(value):
    if isinstance(value, Nodes):
        return value.fragment()
    if hasattr(value, "tolist"):  # torch tensors (orjson writes numpy values itself)
        return value.tolist()
    raise TypeError(f"extras value of type {type(value).__name__} is not JSON serialisable")


def _numpy(value) -> np.ndarray:
    if hasattr(value, "detach"):  # a torch tensor, wherever it lives
        value = value.detach().cpu().numpy()
    return np.asarray(value)


def _check(array, shape: tuple, what: str) -> np.ndarray:
    array = _check_shape(_numpy(array), shape, what)
    if not np.isfinite(array).all():
        raise ValueError(f"{what}: NaN or infinite values")
    return array


def _check_shape(array: np.ndarray, shape: tuple, what: str) -> np.ndarray:
    if array.shape != shape:
        if what == "vertices" and array.ndim >= 2:
            raise ValueError(f"{what}: the template has {shape[-2]} vertices, got "
                             f"{array.shape[-2]} (shape {list(array.shape)})")
        raise ValueError(f"{what}: expected shape {list(shape)}, got {list(array.shape)}")
    return array


def _check_count(bodies):
    if len(bodies) == 0:
        raise ValueError("nothing to encode: no bodies given")
