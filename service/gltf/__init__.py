"""GLB (binary glTF 2.0) encoding of humans, shapes and morph sequences, in plain numpy.

Anny is Z-up, the body facing -Y, its left at +X; glTF is Y-up, a character facing +Z. Points
convert once, on export, with the proper rotation M = [[1, 0, 0], [0, 0, 1], [0, -1, 0]]:
(x, y, z) -> (x, z, -y); a quaternion (w, v) becomes (w, M v), stored (x, y, z, w) in glTF.

A `GlbTemplate` is built once per bundle and pre-encodes what every file of that topology shares
(triangle indices, texture coordinates, JOINTS/WEIGHTS); a request encodes only its bodies'
positions, normals, skeleton nodes and inverse bind matrices. A human is one skinned mesh whose
skin joints are its own skeleton nodes: the mesh carries the rest body (the bind pose) and the
nodes carry the pose, so an engine shows the posed body and can re-animate it.

Vertices: the template's UV seams are split (engines take one UV per vertex), so a GLB has more
vertices than the template (14,898 for Anny's 13,718). The first ones are the template's, in its
order; each seam copy follows, and the custom attribute `_TEMPLATE_INDEX` (FLOAT SCALAR: the glTF
spec forbids UNSIGNED_INT for custom attributes; floats are exact below 2^24) gives every vertex
its template index, in every variant (meshopt and Draco reorder the vertices).

The parts, each importing only those above it:
- `container`: buffer views, accessors, the binary file;
- `template`: the template, its vertex order and skins, the options, one body's input;
- `lod`: the levels of detail, simplified once per template;
- `posing`: normals, the skeleton's pose, footprints and layout of several bodies;
- `bind`: the T-pose bind and the limb-aligned bone frames;
- `compression`: a body's primitive, plain, quantized, meshopt or Draco;
- `encoders`: `encode_humans`, `encode_shapes`, `encode_morph_sequence`.
"""

from service.gltf.encoders import encode_humans, encode_morph_sequence, encode_shapes
from service.gltf.lod import build_lods
from service.gltf.posing import (
    bone_transforms,
    layout_offsets,
    place_bodies,
    posed_footprints,
    quat_matrices,
    skin_vertices,
    vertex_normals,
)
from service.gltf.template import (
    ANNY_TO_GLTF,
    BINDS,
    BONE_AXES,
    COMPRESSIONS,
    DEFAULT_OPTIONS,
    INFLUENCES,
    LODS,
    SKELETONS,
    TEMPLATE_INDEX,
    GlbOptions,
    GlbTemplate,
    HumanGeometry,
    quats_to_gltf,
    to_gltf_axes,
    truncate_influences,
)

__all__ = [
    "ANNY_TO_GLTF", "BINDS", "BONE_AXES", "COMPRESSIONS", "DEFAULT_OPTIONS", "INFLUENCES",
    "LODS", "SKELETONS", "TEMPLATE_INDEX", "GlbOptions",
    "GlbTemplate", "HumanGeometry", "bone_transforms", "build_lods", "encode_humans",
    "encode_morph_sequence", "encode_shapes", "layout_offsets", "place_bodies",
    "posed_footprints", "quat_matrices", "quats_to_gltf", "skin_vertices", "to_gltf_axes",
    "truncate_influences", "vertex_normals",
]
