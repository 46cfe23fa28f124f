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
    flipped_diagonals: int = 0  # quads split along their other diagonal (set by template_order)

    def template_order(self, template_faces: np.ndarray) -> np.ndarray | None:
        """(V, 3) vertices in the template's order when this mesh is the template (its faces,
        mapped to template vertices, are the template's faces up to their order, each face's
        starting corner and the diagonal that splits a quad, and vertices that share a template
        vertex coincide); else None. The quads split otherwise are counted in
        `flipped_diagonals`."""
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
        flipped = flipped_diagonals(index[self.faces], template_faces)
        if flipped is None:
            return None
        ordered = np.zeros((vertex_count, 3))
        ordered[index] = self.vertices
        if not np.allclose(ordered[index], self.vertices, atol=1e-6 * max(1.0, np.ptp(
                self.vertices))):
            return None  # split vertices of one template vertex lie apart
        self.flipped_diagonals = flipped
        return ordered


def same_faces(faces: np.ndarray, template_faces: np.ndarray) -> bool:
    """Equal as sets of oriented triangles (any face order, any starting corner)."""
    if faces.shape != template_faces.shape:
        return False
    base = _base(faces, template_faces)
    return np.array_equal(_face_keys(faces, base), _face_keys(template_faces, base))


MAX_FLIPPED_SHARE = 0.01  # of the faces: beyond, another triangulation is another topology


def flipped_diagonals(faces: np.ndarray, template_faces: np.ndarray) -> int | None:
    """How many quads the faces split along the other diagonal than the template does, when
    they are otherwise the template's faces (any order, any starting corner); None when they
    are not. Another tool triangulates the same quads by its own rule (anny by the template's
    geometry), which changes the triangles and not the surface's connectivity."""
    if faces.shape != template_faces.shape:
        return None
    base = _base(faces, template_faces)
    ours, theirs = _face_keys(faces, base), _face_keys(template_faces, base)
    if np.array_equal(ours, theirs):
        return 0
    only_ours = _rows(np.setdiff1d(ours, theirs, assume_unique=True), base, 3)
    only_theirs = _rows(np.setdiff1d(theirs, ours, assume_unique=True), base, 3)
    if (len(only_ours) != len(only_theirs) or len(only_ours) % 2
            or len(only_ours) > max(64, MAX_FLIPPED_SHARE * len(faces))):
        return None
    ours_split = _split_quads(only_ours, only_theirs, base)
    theirs_split = _split_quads(only_theirs, only_ours, base)
    if ours_split is None or theirs_split is None or not np.array_equal(ours_split,
                                                                        theirs_split):
        return None
    return len(ours_split)


def _base(*faces: np.ndarray) -> int:
    return int(max(f.max(initial=0) for f in faces)) + 1


def _keys(rows: np.ndarray, base: int) -> np.ndarray:
    """One int64 per row of vertex indices below `base`: template indices (13,718) keep three
    within 63 bits."""
    key = np.zeros(len(rows), dtype=np.int64)
    for column in np.asarray(rows, dtype=np.int64).T:
        key = key * base + column
    return key


def _rows(keys: np.ndarray, base: int, width: int) -> np.ndarray:
    return np.stack([keys // base ** (width - 1 - k) % base for k in range(width)], 1)


def _face_keys(faces: np.ndarray, base: int) -> np.ndarray:
    """Sorted keys of the faces, each started at its smallest vertex (the winding kept)."""
    faces = np.asarray(faces, dtype=np.int64)
    first = np.argmin(faces, axis=1)[:, None]
    rolled = np.take_along_axis(faces, (first + np.arange(3)) % 3, axis=1)
    return np.sort(_keys(rolled, base))


def _edges(triangles: np.ndarray, base: int) -> np.ndarray:
    return np.unique(_keys(np.sort(triangles[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), 1), base))


def _split_quads(triangles: np.ndarray, others: np.ndarray, base: int) -> np.ndarray | None:
    """(Q, 4) the quads (sorted vertex sets, in order) whose diagonals the triangles have and
    the other triangles lack: each such edge must lie in exactly two of the triangles, and the
    quads must use every triangle once; None otherwise."""
    diagonals = _rows(np.setdiff1d(_edges(triangles, base), _edges(others, base)), base, 2)
    if 2 * len(diagonals) != len(triangles):
        return None
    holds = ((triangles[None, :, :, None] == diagonals[:, None, None, :]).any(2)).all(2)  # (Q, T)
    if not (holds.sum(1) == 2).all() or not (holds.sum(0) == 1).all():
        return None
    pair = np.nonzero(holds)[1].reshape(-1, 2)
    quads = np.sort(np.concatenate([triangles[pair[:, 0]], triangles[pair[:, 1]]], 1), 1)
    distinct = np.ones(quads.shape, dtype=bool)
    distinct[:, 1:] = np.diff(quads, axis=1) > 0  # two triangles of an edge: 4 vertices
    quads = quads[distinct].reshape(-1, 4)
    return quads[np.argsort(_keys(quads, base))]
