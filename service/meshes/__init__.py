"""Uploaded mesh files -> one triangle mesh as the file places it, and its template order.

glTF (GLB, embedded .gltf) is read by service/meshes/gltf.py rather than through trimesh, which
got four of five glTF variants wrong or crashed on them: the scene graph's world transforms
are applied (and, for a skinned mesh, its skin's bind transforms), KHR_mesh_quantization and
normalised accessors are decoded, sparse accessors applied, and KHR_draco_mesh_compression
and EXT_meshopt_compression decoded with DracoPy and meshopt. Any other extension the file
requires is refused by name, never guessed at. OBJ, PLY and STL go through trimesh with
process=False, so the vertex order is kept (service/meshes/trimesh_formats.py).

Nothing in a file is trusted: counts, offsets and strides are checked against the bytes there
are and against MeshLimits before anything is allocated, and every problem is a MeshError.

`MeshFile.template_order` is the one place that maps a file back to the template's vertex
order: through a `_TEMPLATE_INDEX` vertex attribute (the service's own GLBs, whose seam-split
vertices share a template vertex), through STL's three corners per template face, or as
stored; the result is used only if the faces then equal the template's.
"""

import numpy as np

from service.meshes.gltf import TEMPLATE_INDEX, GltfReader
from service.meshes.mesh import MeshError, MeshFile, MeshLimits, invalid, same_faces
from service.meshes.trimesh_formats import read_with_trimesh

__all__ = ["TEMPLATE_INDEX", "GltfReader", "MeshError", "MeshFile", "MeshLimits", "mesh_format",
           "read_mesh", "same_faces"]

FORMATS = {"glb": "glb", "gltf": "gltf", "obj": "obj", "ply": "ply", "stl": "stl"}
MEDIA_TYPES = {"model/gltf-binary": "glb", "model/gltf+json": "gltf", "model/obj": "obj",
               "text/plain": None, "application/octet-stream": None, "model/stl": "stl",
               "application/sla": "stl", "model/ply": "ply", "application/ply": "ply"}


def mesh_format(filename: str | None, content_type: str | None) -> str:
    suffix = (filename or "").rsplit(".", 1)[-1].lower() if filename and "." in filename else ""
    fmt = FORMATS.get(suffix) or MEDIA_TYPES.get((content_type or "").split(";")[0].lower())
    if fmt is None:
        raise MeshError("unsupported_media_type",
                        f"Cannot tell the mesh format of {(filename or 'the upload')[:100]!r}: "
                        "send a .glb, .gltf (embedded), .obj, .ply or .stl file.")
    return fmt


DEFAULT_LIMITS = MeshLimits()


def read_mesh(data: bytes, fmt: str, limits: MeshLimits = DEFAULT_LIMITS) -> MeshFile:
    """The file's triangles, all meshes of its scene merged, in its own axes and units."""
    if fmt in ("glb", "gltf"):
        mesh = GltfReader(data, fmt, limits).mesh()
    else:
        mesh = read_with_trimesh(data, fmt, limits)
    if len(mesh.faces) == 0:
        raise invalid(f"The {fmt.upper()} file holds no triangles.")
    if len(mesh.vertices) > limits.max_vertices or len(mesh.faces) > limits.max_faces:
        raise invalid(f"The mesh has {len(mesh.vertices)} vertices and {len(mesh.faces)} "
                      f"triangles; at most {limits.max_vertices} and {limits.max_faces} are "
                      "read here.")
    if not np.isfinite(mesh.vertices).all():
        raise invalid("The mesh has NaN or infinite coordinates.")
    if mesh.faces.min() < 0 or mesh.faces.max() >= len(mesh.vertices):
        raise invalid("The mesh's faces index vertices it does not have.")
    return mesh
