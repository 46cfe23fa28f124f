"""OBJ, PLY and STL through trimesh (process=False keeps the file's vertex order), after a
look at the header: a binary PLY or STL declares its counts there, and they are checked against
MeshLimits before trimesh allocates anything."""

import io
import re
import struct

import numpy as np
import trimesh

from service.meshes.mesh import MeshFile, MeshLimits, invalid

_PLY_ELEMENT = re.compile(rb"^element\s+(\S+)\s+(\S+)\s*$", re.MULTILINE)
PLY_HEADER_BYTES = 65_536


def check_declared_counts(data: bytes, fmt: str, limits: MeshLimits) -> None:
    """422 when a PLY header or a binary STL's count declares more than the limits."""
    if fmt == "ply":
        end = data.find(b"end_header", 0, PLY_HEADER_BYTES)
        if end < 0:
            raise invalid("Not a readable PLY mesh: no end_header in its first 64 kB.")
        bounds = {b"vertex": limits.max_vertices, b"face": limits.max_faces}
        for name, count in _PLY_ELEMENT.findall(data[:end]):
            if not count.isdigit():
                raise invalid(f"Not a readable PLY mesh: element {name[:40].decode('latin-1')} "
                              "has no count.")
            if name in bounds and int(count) > bounds[name]:
                raise invalid(f"The PLY file declares {int(count)} {name.decode()} elements; at "
                              f"most {bounds[name]} are read here.")
    elif fmt == "stl" and len(data) >= 84 and not data[:5].lower() == b"solid":
        count = struct.unpack_from("<I", data, 80)[0]
        if count > limits.max_faces:
            raise invalid(f"The STL file declares {count} triangles; at most "
                          f"{limits.max_faces} are read here.")


def read_with_trimesh(data: bytes, fmt: str, limits: MeshLimits) -> MeshFile:
    check_declared_counts(data, fmt, limits)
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
