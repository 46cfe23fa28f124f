"""What the mesh readers return and raise: MeshFile, MeshLimits, MeshError."""

from dataclasses import dataclass

import numpy as np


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
