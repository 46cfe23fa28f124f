"""Reading uploaded meshes (service/meshes.py): every glTF variant decodes to the same surface,
unsupported ones are refused by name, and the template order is recovered only when the faces
say so. Small meshes built here; no bundle, no server."""

import json
import struct

import numpy as np
import pytest
import trimesh
from mesh_files import FACES, VERTICES, Builder, embedded_gltf, flip_diagonals, glb, plain_glb

from service.meshes import TEMPLATE_INDEX, MeshError, read_mesh, same_faces


def assert_same_surface(mesh, expected=VERTICES, tolerance=1e-6):
    """Same points, whatever the order (Draco and meshopt may reorder)."""
    from scipy.spatial import cKDTree

    assert len(mesh.vertices) == len(expected)
    assert cKDTree(expected).query(mesh.vertices)[0].max() < tolerance


def test_plain_glb_reads_as_stored():
    mesh = read_mesh(plain_glb(), "glb")
    np.testing.assert_allclose(mesh.vertices, VERTICES, atol=1e-6)
    assert same_faces(mesh.faces, FACES)


def test_node_transforms_are_applied_down_the_hierarchy():
    builder = Builder()
    position = builder.accessor(VERTICES.astype(np.float32), "VEC3", 5126)
    index = builder.accessor(FACES.astype(np.uint32).reshape(-1), "SCALAR", 5125)
    # A centimetre-scale parent (as an exporter might write) around a translated child.
    nodes = [{"children": [1], "scale": [0.01, 0.01, 0.01]},
             {"mesh": 0, "translation": [100.0, 0.0, 0.0],
              "rotation": [0.0, 0.0, 0.7071068, 0.7071068]}]  # 90 degrees about +Z
    mesh = read_mesh(builder.file(nodes, {"POSITION": position}, index), "glb")
    turned = VERTICES @ np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]]).T
    np.testing.assert_allclose(mesh.vertices, (turned + [100.0, 0, 0]) * 0.01, atol=1e-6)
    matrix = np.eye(4)
    matrix[:3, 3] = [0, 2.0, 0]
    mesh = read_mesh(plain_glb(node={"mesh": 0, "matrix": matrix.T.reshape(-1).tolist()}), "glb")
    np.testing.assert_allclose(mesh.vertices, VERTICES + [0, 2.0, 0], atol=1e-6)


def test_quantised_positions_with_the_dequantisation_in_the_node():
    low, high = VERTICES.min(0), VERTICES.max(0)
    centre, half = (low + high) / 2, (high - low).max() / 2
    quantised = np.round((VERTICES - centre) / half * 32767).astype(np.int16)
    builder = Builder()
    position = builder.accessor(quantised, "VEC3", 5122, normalized=True)
    index = builder.accessor(FACES.astype(np.uint16).reshape(-1), "SCALAR", 5123)
    node = {"mesh": 0, "translation": centre.tolist(), "scale": [half] * 3}
    data = builder.file([node], {"POSITION": position}, index,
                        extensionsUsed=["KHR_mesh_quantization"],
                        extensionsRequired=["KHR_mesh_quantization"])
    mesh = read_mesh(data, "glb")
    np.testing.assert_allclose(mesh.vertices, VERTICES, atol=half / 32767)


def test_interleaved_strided_and_sparse_accessors():
    interleaved = np.zeros((len(VERTICES), 6), dtype=np.float32)
    interleaved[:, :3] = VERTICES
    interleaved[:, 3:] = 7.0  # another attribute in the same view
    builder = Builder()
    view = builder.view(interleaved.tobytes(), byteStride=24)
    moved = [3, 10]
    sparse = {"count": 2, "indices": {"bufferView": builder.view(
        np.array(moved, dtype=np.uint16).tobytes()), "componentType": 5123},
        "values": {"bufferView": builder.view(np.full((2, 3), 5.0, np.float32).tobytes())}}
    position = builder.accessor(VERTICES, "VEC3", 5126, view=view, sparse=sparse)
    index = builder.accessor(FACES.astype(np.uint32).reshape(-1), "SCALAR", 5125)
    mesh = read_mesh(builder.file([{"mesh": 0}], {"POSITION": position}, index), "glb")
    expected = VERTICES.copy()
    expected[moved] = 5.0
    np.testing.assert_allclose(mesh.vertices, expected, atol=1e-6)


def test_draco_compressed_primitive_decodes():
    import DracoPy

    builder = Builder()
    compressed = DracoPy.encode(VERTICES.astype(np.float32), FACES.astype(np.uint32),
                                quantization_bits=16)
    view = builder.view(compressed)
    builder.accessors = [{"componentType": 5126, "count": len(VERTICES), "type": "VEC3"},
                         {"componentType": 5125, "count": FACES.size, "type": "SCALAR"}]
    data = builder.file([{"mesh": 0}], {"POSITION": 0}, 1, primitive={"extensions": {
        "KHR_draco_mesh_compression": {"bufferView": view, "attributes": {"POSITION": 0}}}},
        extensionsUsed=["KHR_draco_mesh_compression"],
        extensionsRequired=["KHR_draco_mesh_compression"])
    mesh = read_mesh(data, "glb")
    assert_same_surface(mesh, tolerance=2e-4)
    assert len(mesh.faces) == len(FACES)


def test_meshopt_compressed_views_decode():
    import meshopt

    builder = Builder()
    positions = np.zeros((len(VERTICES), 4), dtype=np.float32)  # meshopt wants 4-byte rows
    positions[:, :3] = VERTICES
    encoded = meshopt.encode_gltf_buffer(positions, "ATTRIBUTES")
    indices = FACES.astype(np.uint32).reshape(-1)
    encoded_indices = meshopt.encode_gltf_buffer(indices, "TRIANGLES")
    fallback = {"buffer": 1, "byteOffset": 0}
    position_view = builder.view(encoded, extensions={"EXT_meshopt_compression": {
        "buffer": 0, "byteOffset": 0, "byteLength": len(encoded), "byteStride": 16,
        "count": len(VERTICES), "mode": "ATTRIBUTES"}})
    builder.views[position_view].update({**fallback, "byteLength": positions.nbytes,
                                         "byteStride": 16})
    start = len(builder.data) + (-len(builder.data) % 4)
    index_view = builder.view(encoded_indices, extensions={"EXT_meshopt_compression": {
        "buffer": 0, "byteOffset": start, "byteLength": len(encoded_indices),
        "byteStride": 4, "count": len(indices), "mode": "TRIANGLES"}})
    builder.views[index_view].update({**fallback, "byteLength": indices.nbytes})
    builder.views[position_view]["extensions"]["EXT_meshopt_compression"]["byteOffset"] = 0
    position = builder.accessor(VERTICES, "VEC3", 5126, view=position_view)
    index = builder.accessor(indices, "SCALAR", 5125, view=index_view)
    data = builder.file([{"mesh": 0}], {"POSITION": position}, index,
                        extensionsUsed=["EXT_meshopt_compression"],
                        extensionsRequired=["EXT_meshopt_compression"])
    document = json.loads(data[20:20 + struct.unpack_from("<I", data, 12)[0]])
    document["buffers"].append({"byteLength": positions.nbytes + indices.nbytes,
                                "extensions": {"EXT_meshopt_compression": {"fallback": True}}})
    mesh = read_mesh(glb(document, builder.data), "glb")
    np.testing.assert_allclose(mesh.vertices, VERTICES, atol=1e-6)
    assert same_faces(mesh.faces, FACES)


def test_required_extensions_it_cannot_decode_are_refused_by_name():
    data = plain_glb(extensionsUsed=["EXT_mesh_gpu_instancing"],
                     extensionsRequired=["EXT_mesh_gpu_instancing"])
    with pytest.raises(MeshError) as error:
        read_mesh(data, "glb")
    assert error.value.code == "unsupported_extension"
    assert "EXT_mesh_gpu_instancing" in error.value.message
    # Material extensions move no vertex: accepted.
    read_mesh(plain_glb(extensionsRequired=["KHR_materials_unlit"]), "glb")


def test_embedded_gltf_and_external_buffers():
    document = embedded_gltf(plain_glb())
    mesh = read_mesh(json.dumps(document).encode(), "gltf")
    np.testing.assert_allclose(mesh.vertices, VERTICES, atol=1e-6)
    document["buffers"][0]["uri"] = "body.bin"
    with pytest.raises(MeshError, match="external file"):
        read_mesh(json.dumps(document).encode(), "gltf")


@pytest.mark.parametrize("data, fragment", [
    (b"not a glb at all", "Not a readable GLB"),
    (struct.pack("<III", 0x46546C67, 1, 20) + bytes(8), "version 1"),
    (plain_glb()[:-40], "past the end"),
])
def test_broken_files_are_422_with_a_reason(data, fragment):
    with pytest.raises(MeshError) as error:
        read_mesh(data, "glb")
    assert error.value.code == "invalid_mesh" and fragment in error.value.message


# --- the template order -----------------------------------------------------------------

def test_template_order_is_recovered_only_when_the_faces_match():
    mesh = read_mesh(plain_glb(), "glb")
    np.testing.assert_allclose(mesh.template_order(FACES), VERTICES, atol=1e-6)
    # Faces reordered and each started at another corner: still the template.
    shuffled = np.roll(FACES[::-1], 1, axis=1)
    assert read_mesh(plain_glb(faces=shuffled), "glb").template_order(FACES) is not None
    # Vertices reordered, the same count: not the template order.
    perm = np.random.default_rng(0).permutation(len(VERTICES))
    reordered = read_mesh(plain_glb(VERTICES[perm], np.argsort(perm)[FACES]), "glb")
    assert reordered.template_order(FACES) is None
    # Another topology.
    other = trimesh.Trimesh(VERTICES, FACES, process=False).subdivide()
    assert read_mesh(plain_glb(np.asarray(other.vertices), np.asarray(other.faces)),
                     "glb").template_order(FACES) is None


def test_a_template_index_attribute_maps_split_vertices_back():
    """Seam-split vertices (as UVs need) carry the template vertex they came from."""
    split = np.arange(0, len(VERTICES), 7)  # every 7th vertex duplicated
    vertices = np.concatenate([VERTICES, VERTICES[split]])
    index = np.concatenate([np.arange(len(VERTICES)), split])
    faces = FACES.copy()
    use_copy = np.isin(faces, split) & (np.arange(len(faces))[:, None] % 2 == 0)
    copies = {v: len(VERTICES) + i for i, v in enumerate(split)}
    faces[use_copy] = [copies[v] for v in faces[use_copy]]
    builder = Builder()
    position = builder.accessor(vertices.astype(np.float32), "VEC3", 5126)
    template = builder.accessor(index.astype(np.uint32), "SCALAR", 5125)
    indices = builder.accessor(faces.astype(np.uint32).reshape(-1), "SCALAR", 5125)
    data = builder.file([{"mesh": 0}], {"POSITION": position, TEMPLATE_INDEX: template}, indices)
    mesh = read_mesh(data, "glb")
    assert len(mesh.vertices) > len(VERTICES)
    np.testing.assert_allclose(mesh.template_order(FACES), VERTICES, atol=1e-6)


def test_stl_corners_in_template_face_order_are_the_template():
    data = trimesh.Trimesh(VERTICES, FACES, process=False).export(file_type="stl")
    mesh = read_mesh(data, "stl")
    np.testing.assert_allclose(mesh.template_order(FACES), VERTICES, atol=1e-5)


def test_obj_and_ply_keep_the_vertex_order():
    for fmt in ("obj", "ply"):
        data = trimesh.Trimesh(VERTICES, FACES, process=False).export(file_type=fmt)
        mesh = read_mesh(data.encode() if isinstance(data, str) else data, fmt)
        np.testing.assert_allclose(mesh.template_order(FACES), VERTICES, atol=1e-5)


def skinned_glb(quantised: bool, posed: bool, parent_scale: float = 1.0) -> bytes:
    """Two joints: vertices with x < 0 follow the root joint, the others a child joint at the
    origin, turned 90 degrees about +Z when posed."""
    positions, dequantise = VERTICES, np.eye(4)
    builder = Builder()
    if quantised:
        half = np.abs(VERTICES).max()
        positions = np.round(VERTICES / half * 32767).astype(np.int16)
        dequantise = np.diag([half, half, half, 1.0])
        position = builder.accessor(positions, "VEC3", 5122, normalized=True)
    else:
        position = builder.accessor(positions.astype(np.float32), "VEC3", 5126)
    index = builder.accessor(FACES.astype(np.uint32).reshape(-1), "SCALAR", 5125)
    child = (VERTICES[:, 0] >= 0).astype(np.uint8)
    joints = builder.accessor(np.stack([child, 0 * child, 0 * child, 0 * child], 1), "VEC4", 5121)
    weights = builder.accessor(np.tile(np.array([1.0, 0, 0, 0], np.float32), (len(child), 1)),
                               "VEC4", 5126)
    # The joints' bind matrices are the identity under the parent scale; the inverse bind
    # matrices bring the mesh into joint space (and dequantise it, as gltf-transform does).
    inverse_bind = np.stack([dequantise] * 2)
    ibm = builder.accessor(inverse_bind.transpose(0, 2, 1).reshape(2, 16).astype(np.float32),
                           "MAT4", 5126)
    turn = {"rotation": [0.0, 0.0, 0.7071068, 0.7071068]} if posed else {}
    nodes = [{"mesh": 0, "skin": 0}, {"children": [2], "scale": [parent_scale] * 3}, turn]
    return builder.file(nodes, {"POSITION": position, "JOINTS_0": joints, "WEIGHTS_0": weights},
                        index, skins=[{"joints": [1, 2], "inverseBindMatrices": ibm}],
                        extensionsUsed=["KHR_mesh_quantization"] if quantised else [])


def test_a_skinned_mesh_in_its_bind_pose_is_placed_by_its_skeleton():
    mesh = read_mesh(skinned_glb(quantised=True, posed=False, parent_scale=0.01), "glb")
    assert not mesh.posed
    np.testing.assert_allclose(mesh.vertices, VERTICES * 0.01, atol=1e-4)


def test_a_posed_skin_reads_its_bind_pose_or_as_shown_when_quantised():
    mesh = read_mesh(skinned_glb(quantised=False, posed=True), "glb")
    assert not mesh.posed  # float positions are the bind pose, as the service writes them
    np.testing.assert_allclose(mesh.vertices, VERTICES, atol=1e-6)
    mesh = read_mesh(skinned_glb(quantised=True, posed=True), "glb")
    assert mesh.posed  # the dequantisation lives in the skin: read as an engine shows it
    expected = VERTICES.copy()
    right = VERTICES[:, 0] >= 0
    expected[right] = VERTICES[right] @ np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]]).T
    np.testing.assert_allclose(mesh.vertices, expected, atol=1e-4)


def test_the_template_is_recognised_whatever_diagonal_splits_its_quads():
    other_split = flip_diagonals(FACES, 6)
    assert not same_faces(other_split, FACES)
    mesh = read_mesh(plain_glb(faces=other_split), "glb")
    np.testing.assert_allclose(mesh.template_order(FACES), VERTICES, atol=1e-6)
    assert mesh.flipped_diagonals == 6
    assert read_mesh(plain_glb(), "glb").template_order(FACES) is not None
    # a changed vertex in one face is another topology, not another diagonal
    broken = other_split.copy()
    broken[0, 0] = (broken[0, 0] + 7) % len(VERTICES)
    assert read_mesh(plain_glb(faces=broken), "glb").template_order(FACES) is None
