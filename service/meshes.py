"""Uploaded meshes -> template-ordered vertices in Anny axes (Z-up) and metres.

Formats through trimesh, loaded with process=False so the vertex order is kept. Axes: glTF
(GLB, .gltf) is Y-up by its specification and is converted; OBJ, PLY and STL carry no axis
convention and are taken as Z-up unless `up=y` is given. Units: metres unless `unit` says
otherwise. STL stores three corners per face: it is accepted when written in the template's
face order (as the service's own exports are), and the shared vertices are recovered.
"""

import io

import numpy as np
import trimesh

from service.errors import ApiError

FORMATS = {"glb": "glb", "gltf": "gltf", "obj": "obj", "ply": "ply", "stl": "stl"}
MEDIA_TYPES = {"model/gltf-binary": "glb", "model/gltf+json": "gltf", "model/obj": "obj",
               "text/plain": None, "application/octet-stream": None, "model/stl": "stl",
               "application/sla": "stl", "model/ply": "ply", "application/ply": "ply"}
UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001}
Y_UP_TO_Z_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


def mesh_format(filename: str | None, content_type: str | None) -> str:
    suffix = (filename or "").rsplit(".", 1)[-1].lower() if filename and "." in filename else ""
    fmt = FORMATS.get(suffix) or MEDIA_TYPES.get((content_type or "").split(";")[0].lower())
    if fmt is None:
        raise ApiError(415, "unsupported_media_type",
                       f"Cannot tell the mesh format of {filename or 'the upload'!r}: send a "
                       ".glb, .gltf (embedded), .obj, .ply or .stl file.")
    return fmt


def load_vertices(data: bytes, fmt: str) -> tuple[np.ndarray, np.ndarray | None]:
    """Raw vertices (and faces) of the single mesh in the file, as stored."""
    try:
        loaded = trimesh.load(io.BytesIO(data), file_type=fmt, process=False, force=None)
    except Exception:  # noqa: BLE001 - trimesh raises many types on bad input; its text
        # ("'NoneType' object is not subscriptable") would tell a client nothing
        raise ApiError(422, "invalid_mesh", f"Not a readable {fmt.upper()} mesh.") from None
    meshes = (list(loaded.geometry.values()) if isinstance(loaded, trimesh.Scene)
              else [loaded])
    meshes = [m for m in meshes if isinstance(m, trimesh.Trimesh) and len(m.vertices)]
    if len(meshes) != 1:
        raise ApiError(422, "invalid_mesh", f"The file holds {len(meshes)} triangle meshes; "
                       "send exactly one body.")
    mesh = meshes[0]
    return np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces)


def template_vertices(vertices: np.ndarray, faces: np.ndarray | None,
                      template_faces: np.ndarray, vertex_count: int) -> np.ndarray:
    if len(vertices) == vertex_count:
        return vertices
    if len(vertices) == 3 * len(template_faces):  # unshared corners, in template face order
        shared = np.zeros((vertex_count, 3))
        shared[template_faces.reshape(-1)] = vertices
        return shared
    raise ApiError(422, "vertex_count_mismatch",
                   f"The mesh has {len(vertices)} vertices; the template has {vertex_count} "
                   "(vertices must be in the template's order).")


def upload_to_vertices(data: bytes, filename: str | None, content_type: str | None,
                       up: str | None, unit: str, template_faces: np.ndarray,
                       vertex_count: int) -> np.ndarray:
    fmt = mesh_format(filename, content_type)
    vertices, faces = load_vertices(data, fmt)
    vertices = template_vertices(vertices, faces, template_faces, vertex_count) * UNITS[unit]
    if (up or ("y" if fmt in ("glb", "gltf") else "z")) == "y":
        vertices = vertices @ Y_UP_TO_Z_UP.T
    if not np.isfinite(vertices).all():
        raise ApiError(422, "invalid_mesh", "The mesh has NaN or infinite coordinates.")
    return vertices.astype(np.float32)
