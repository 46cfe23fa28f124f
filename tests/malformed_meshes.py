"""Malformed mesh files for the reader's safety tests: the named cases of issue 28 and a mutator
that breaks one of several valid files (glTF fields set to negative, huge or wrong-typed values,
keys deleted, deep nesting, bytes overwritten, files cut short)."""

import base64
import copy
import json
import random
import struct

import numpy as np
import trimesh
from mesh_files import FACES, VERTICES, Builder, embedded_gltf, glb, plain_glb

NASTY_VALUES = [-1, -12, -2**31, -1_000_000, 0, 1, 3, 4, 7, 252, 2**31 - 1, 2**32, 2**40, 2**63,
                10**12, 10**30, 1.5, -0.0, 1e308, -1e308, "a", "", None, True, False, [], {},
                [0] * 16, [1e308] * 16, ["a", 0, 0], {"a": 1}, [-1], [2**40]]


def data_uri(raw: bytes) -> str:
    return "data:application/octet-stream;base64," + base64.b64encode(raw).decode()


def one_accessor_gltf(accessor: dict | None = None, view: dict | None = None,
                      node: dict | None = None, buffer_bytes: int = 12_000) -> bytes:
    """A .gltf whose POSITION accessor (1,000 VEC3 floats) reads one data-URI buffer view, with
    the given fields changed: the shape of the files in issue 28's report."""
    document = {
        "asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0]}],
        "nodes": [{"mesh": 0, **(node or {})}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0}, "mode": 4}]}],
        "buffers": [{"byteLength": buffer_bytes, "uri": data_uri(bytes(buffer_bytes))}],
        "bufferViews": [{"buffer": 0, "byteOffset": 0, "byteLength": buffer_bytes,
                         **(view or {})}],
        "accessors": [{"bufferView": 0, "componentType": 5126, "count": 1000, "type": "VEC3",
                       **(accessor or {})}]}
    return json.dumps(document).encode()


def meshopt_count_gltf(count: int) -> bytes:
    view = {"extensions": {"EXT_meshopt_compression": {
        "buffer": 0, "byteOffset": 0, "byteLength": 12_000, "byteStride": 12, "count": count,
        "mode": "ATTRIBUTES"}}}
    document = json.loads(one_accessor_gltf(view=view))
    document["extensionsUsed"] = document["extensionsRequired"] = ["EXT_meshopt_compression"]
    return json.dumps(document).encode()


def zeros_accessor_glb(count: int, padding: int = 700_000) -> bytes:
    """A GLB of about `padding` bytes whose POSITION accessor has no buffer view: `count`
    zeros, as the spec allows, before anything says the file is no human."""
    builder = Builder()
    builder.view(bytes(padding))
    index = builder.accessor(FACES.astype(np.uint32).reshape(-1), "SCALAR", 5125)
    builder.accessors.append({"componentType": 5126, "count": count, "type": "VEC3"})
    return builder.file([{"mesh": 0}], {"POSITION": len(builder.accessors) - 1}, index)


NAMED_CASES = {
    # name: (file bytes, format, a fragment of the 422 message)
    "byteStride -1,000,000": (one_accessor_gltf(view={"byteStride": -1_000_000}), "gltf",
                              "bufferViews.0.byteStride"),
    "byteStride -12": (one_accessor_gltf(view={"byteStride": -12}), "gltf",
                       "bufferViews.0.byteStride"),
    "byteStride 4 under a 12-byte element": (one_accessor_gltf(view={"byteStride": 4}), "gltf",
                                             "less than its element"),
    "count -1": (one_accessor_gltf({"count": -1}), "gltf", "accessors.0.count"),
    "count 10^12": (one_accessor_gltf({"count": 10**12}), "gltf", "Accessor 0 (POSITION) has "
                    "count 1000000000000"),
    "count 2^41": (one_accessor_gltf({"count": 2**41}), "gltf", "accessors.0.count"),
    "translation ['a', 0, 0]": (one_accessor_gltf(node={"translation": ["a", 0, 0]}), "gltf",
                                "nodes.0.translation.0"),
    "JSON nested 100,000 deep": (b'{"asset": ' + b"[" * 100_000 + b"]" * 100_000 + b"}",
                                 "gltf", "does not parse"),
    "byteOffset -12": (one_accessor_gltf({"byteOffset": -12}), "gltf", "accessors.0.byteOffset"),
    "byteOffset past the view": (one_accessor_gltf({"byteOffset": 11_996}), "gltf",
                                 "runs past the end"),
    "meshopt count 2^40": (meshopt_count_gltf(2**40), "gltf", "decodes to"),
    "no bufferView, count 10^7, 700 kB": (zeros_accessor_glb(10**7), "glb",
                                          "vertices read here"),
    "no bufferView, count 10^6, 700 kB": (zeros_accessor_glb(10**6), "glb", "could hold"),
    "node 0 its own child": (one_accessor_gltf(node={"children": [0]}), "gltf",
                             "no tree"),
}


def draco_glb() -> bytes:
    import DracoPy

    encoded = DracoPy.encode(VERTICES.astype(np.float32), FACES.astype(np.uint32),
                             quantization_bits=14)
    builder = Builder()
    view = builder.view(encoded)
    builder.accessors += [{"componentType": 5126, "count": len(VERTICES), "type": "VEC3"},
                          {"componentType": 5125, "count": FACES.size, "type": "SCALAR"}]
    return builder.file([{"mesh": 0}], {"POSITION": 0}, 1, primitive={"extensions": {
        "KHR_draco_mesh_compression": {"bufferView": view, "attributes": {"POSITION": 0}}}},
        extensionsUsed=["KHR_draco_mesh_compression"],
        extensionsRequired=["KHR_draco_mesh_compression"])


def sparse_glb() -> bytes:
    builder = Builder()
    position = builder.accessor(VERTICES.astype(np.float32), "VEC3", 5126)
    moved = np.array([0, 5, 9], dtype=np.uint16)
    indices = builder.view(moved.tobytes())
    values = builder.view((VERTICES[moved] + 0.01).astype(np.float32).tobytes())
    builder.accessors[position]["sparse"] = {
        "count": 3, "indices": {"bufferView": indices, "componentType": 5123},
        "values": {"bufferView": values}}
    index = builder.accessor(FACES.astype(np.uint32).reshape(-1), "SCALAR", 5125)
    return builder.file([{"mesh": 0}], {"POSITION": position}, index)


def skinned_quantised_glb() -> bytes:
    builder = Builder()
    quantised = np.round(VERTICES / np.abs(VERTICES).max() * 32767).astype(np.int16)
    position = builder.accessor(np.pad(quantised, ((0, 0), (0, 1))), "VEC4", 5122)
    builder.accessors[position]["type"] = "VEC3"
    builder.views[-1]["byteStride"] = 8
    joints = builder.accessor(np.zeros((len(VERTICES), 4), np.uint8), "VEC4", 5121)
    weights = builder.accessor(np.tile([1.0, 0, 0, 0], (len(VERTICES), 1)).astype(np.float32),
                               "VEC4", 5126)
    inverse = builder.accessor(np.eye(4, dtype=np.float32)[None], "MAT4", 5126)
    index = builder.accessor(FACES.astype(np.uint32).reshape(-1), "SCALAR", 5125)
    nodes = [{"mesh": 0, "skin": 0}, {"rotation": [0, 0, 0.3826834, 0.9238795]}]
    return builder.file(nodes, {"POSITION": position, "JOINTS_0": joints, "WEIGHTS_0": weights},
                        index, skins=[{"joints": [1], "inverseBindMatrices": inverse}],
                        scenes=[{"nodes": [0, 1]}])


def base_files() -> list[tuple[str, bytes]]:
    """Valid files of every reader and glTF path: plain, embedded, strip, sparse, quantised
    and skinned, Draco, OBJ, PLY (ASCII and binary), STL (binary)."""
    sphere = trimesh.Trimesh(VERTICES, FACES, process=False)
    strip = plain_glb(primitive={"mode": 5})
    files = [("glb", plain_glb()), ("gltf", json.dumps(embedded_gltf(plain_glb())).encode()),
             ("glb", strip), ("glb", sparse_glb()), ("glb", skinned_quantised_glb()),
             ("glb", draco_glb()),
             ("obj", sphere.export(file_type="obj").encode()),
             ("ply", sphere.export(file_type="ply", encoding="ascii")),
             ("ply", sphere.export(file_type="ply", encoding="binary")),
             ("stl", sphere.export(file_type="stl"))]
    return files


def _paths(value, prefix=()) -> list[tuple]:
    found = [prefix]
    if isinstance(value, dict):
        for key, item in value.items():
            found += _paths(item, (*prefix, key))
    elif isinstance(value, list) and len(value) <= 64:  # not every number of a matrix list
        for index, item in enumerate(value):
            found += _paths(item, (*prefix, index))
    return found


def _document_and_binary(fmt: str, data: bytes) -> tuple[dict, bytes | None]:
    if fmt == "gltf":
        return json.loads(data), None
    length = struct.unpack_from("<I", data, 12)[0]
    return json.loads(data[20:20 + length]), data[20 + length + 8:]


def _mutate_document(document: dict, rng: random.Random) -> dict | str:
    document = copy.deepcopy(document)
    for _ in range(rng.randint(1, 3)):
        paths = [p for p in _paths(document) if p]
        if not paths:
            break
        path = rng.choice(paths)
        parent = document
        for key in path[:-1]:
            parent = parent[key]
        choice = rng.random()
        if choice < 0.15 and isinstance(parent, dict):
            del parent[path[-1]]
        elif choice < 0.2:
            parent[path[-1]] = json.loads("[" * 50 + "]" * 50)
        elif choice < 0.7:
            parent[path[-1]] = copy.deepcopy(rng.choice(NASTY_VALUES))
        else:
            parent[path[-1]] = rng.randint(-2**33, 2**33) if rng.random() < 0.5 else \
                rng.randint(-64, 65_600)
    return document


def _mutate_bytes(data: bytes, rng: random.Random) -> bytes:
    data = bytearray(data)
    if rng.random() < 0.3:
        return bytes(data[:rng.randrange(len(data))])
    for _ in range(rng.randint(1, 8)):
        at = rng.randrange(min(len(data), 256)) if rng.random() < 0.6 else rng.randrange(len(data))
        data[at] = rng.randrange(256)
    return bytes(data)


def _mutate_text(data: bytes, rng: random.Random) -> bytes:
    tokens = data.split(b" ")
    for _ in range(rng.randint(1, 4)):
        at = rng.randrange(len(tokens))
        tokens[at] = str(rng.choice([-1, -100000, 0, 10**12, 2**31, 2**63, 1e308, "nan", "inf",
                                     "a", ""])).encode()
    return b" ".join(tokens)


def mutate(fmt: str, data: bytes, rng: random.Random) -> bytes:
    """One malformed variant of a valid file."""
    if fmt in ("glb", "gltf") and rng.random() < 0.75:
        document, binary = _document_and_binary(fmt, data)
        document = _mutate_document(document, rng)
        if binary is not None and rng.random() < 0.2:
            binary = _mutate_bytes(binary, rng)
        return glb(document, binary) if fmt == "glb" else json.dumps(document).encode()
    if fmt in ("obj", "ply") and data[:200].isascii() and rng.random() < 0.5:
        return _mutate_text(data, rng)
    return _mutate_bytes(data, rng)


def ply_declaring(vertices: int) -> bytes:
    header = (f"ply\nformat binary_little_endian 1.0\nelement vertex {vertices}\n"
              "property float x\nproperty float y\nproperty float z\nelement face 1\n"
              "property list uchar int vertex_indices\nend_header\n")
    return header.encode() + bytes(64)


def stl_declaring(triangles: int) -> bytes:
    return bytes(80) + struct.pack("<I", triangles) + bytes(500)
