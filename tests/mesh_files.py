"""Small glTF files built in memory for the mesh reader's tests: a GLB container, a buffer
builder that lays accessors out as a GLB writer does, and a plain stretched sphere."""

import base64
import json
import struct

import numpy as np
import trimesh

SPHERE = trimesh.creation.icosphere(subdivisions=2)
VERTICES = np.asarray(SPHERE.vertices) * np.array([0.3, 0.2, 0.9])  # a stretched blob
FACES = np.asarray(SPHERE.faces)


def glb(gltf: dict, binary: bytes) -> bytes:
    text = json.dumps(gltf).encode()
    text += b" " * (-len(text) % 4)
    binary += b"\0" * (-len(binary) % 4)
    gltf_chunk = struct.pack("<II", len(text), 0x4E4F534A) + text
    bin_chunk = struct.pack("<II", len(binary), 0x004E4942) + binary
    total = 12 + len(gltf_chunk) + len(bin_chunk)
    return struct.pack("<III", 0x46546C67, 2, total) + gltf_chunk + bin_chunk


class Builder:
    """Accessors in one buffer, as a GLB writer lays them out."""

    def __init__(self):
        self.data = b""
        self.views, self.accessors = [], []

    def view(self, raw: bytes, **extra) -> int:
        self.data += b"\0" * (-len(self.data) % 4)
        self.views.append({"buffer": 0, "byteOffset": len(self.data), "byteLength": len(raw),
                           **extra})
        self.data += raw
        return len(self.views) - 1

    def accessor(self, array: np.ndarray, kind: str, component: int, **extra) -> int:
        view = extra.pop("view", None)
        if view is None:
            view = self.view(np.ascontiguousarray(array).tobytes())
        self.accessors.append({"bufferView": view, "componentType": component,
                               "count": len(array), "type": kind, **extra})
        return len(self.accessors) - 1

    def file(self, nodes, attributes, indices=None, **extra) -> bytes:
        primitive = {"attributes": attributes, "mode": 4}
        if indices is not None:
            primitive["indices"] = indices
        primitive.update(extra.pop("primitive", {}))
        gltf = {"asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0]}],
                "nodes": nodes, "meshes": [{"primitives": [primitive]}],
                "buffers": [{"byteLength": len(self.data)}], "bufferViews": self.views,
                "accessors": self.accessors, **extra}
        return glb(gltf, self.data)


def plain_glb(vertices=VERTICES, faces=FACES, node=None, **extra) -> bytes:
    builder = Builder()
    position = builder.accessor(vertices.astype(np.float32), "VEC3", 5126)
    index = builder.accessor(faces.astype(np.uint32).reshape(-1), "SCALAR", 5125)
    attributes = {"POSITION": position, **extra.pop("attributes", {})}
    return builder.file([node or {"mesh": 0}], attributes, index, **extra)


def embedded_gltf(data: bytes) -> dict:
    """A plain GLB's document with its binary chunk as a data URI (an embedded .gltf)."""
    length = struct.unpack_from("<I", data, 12)[0]
    document = json.loads(data[20:20 + length])
    binary = data[20 + length + 8:]
    document["buffers"][0]["uri"] = ("data:application/octet-stream;base64,"
                                     + base64.b64encode(binary).decode())
    return document


def flip_diagonals(faces: np.ndarray, count: int) -> np.ndarray:
    """The faces with `count` disjoint pairs of edge-sharing triangles re-split along their
    quad's other diagonal, as another tool's triangulation of the same quads would be."""
    faces, used = faces.copy(), set()
    flipped = 0
    for i in range(len(faces)):
        if flipped == count:
            break
        for j in range(i + 1, len(faces)):
            shared = set(faces[i]) & set(faces[j])
            if len(shared) == 2 and not {i, j} & used:
                a = next(v for v in faces[i] if v not in shared)
                d = next(v for v in faces[j] if v not in shared)
                at = list(faces[i]).index(a)
                b, c = faces[i][(at + 1) % 3], faces[i][(at + 2) % 3]  # a, b, c as stored
                faces[i], faces[j] = [a, b, d], [a, d, c]
                used |= {i, j}
                flipped += 1
                break
    return faces
