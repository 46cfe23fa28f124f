"""GLB encoding: container layout, axes, skinning as an engine computes it, UV seams and the
template index, 4-influence and humanoid skins, crowds, compression, morph sequences, and the
Khronos glTF validator."""

import itertools
import json
import struct
from types import SimpleNamespace

import numpy as np
import orjson
import pytest
import scipy.sparse
import torch

from model import kernels
from model.geometry import vertex_normals as model_vertex_normals
from model.rig import CANONICAL_JOINTS, Rig
from model.skinning import (
    HUMANOID_BONES,
    dense_weights,
    humanoid_map,
    refit_influences,
    skinning_error_mm,
    truncate,
)
from service.gltf import (
    ANNY_TO_GLTF,
    TEMPLATE_INDEX,
    GlbOptions,
    GlbTemplate,
    HumanGeometry,
    bone_transforms,
    build_lods,
    encode_humans,
    encode_morph_sequence,
    encode_shapes,
    layout_offsets,
    place_bodies,
    posed_footprints,
    quat_matrices,
    quats_to_gltf,
    skin_vertices,
    to_gltf_axes,
    truncate_influences,
    vertex_normals,
)
from service.gltf.lod import TRIANGLE_SHARES, levels
from service.gltf.posing import _footprint
from service.gltf.skeleton import body_rig, skeleton_texts
from service.gltf.vrm import encode_vrm, vrm_bone

from gltf_validator import summary, validate_glb  # from tests/, which pytest puts on sys.path
from helpers import lod_surface_error_mm, posed_lowest_y, truncation_error_mm

VERTICES, FACES, BONES = 13718, 27420, 104
COMPONENTS = {5120: np.int8, 5121: np.uint8, 5123: np.uint16, 5125: np.uint32, 5126: np.float32}
WIDTHS = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}


# ---- a tiny GLB reader ----------------------------------------------------------------------

def read_glb(data: bytes) -> tuple[dict, bytes]:
    magic, version, length = struct.unpack_from("<III", data, 0)
    assert (magic, version, length) == (0x46546C67, 2, len(data))
    json_length, json_type = struct.unpack_from("<II", data, 12)
    assert json_type == 0x4E4F534A and json_length % 4 == 0
    text = data[20:20 + json_length]
    bin_length, bin_type = struct.unpack_from("<II", data, 20 + json_length)
    assert bin_type == 0x004E4942 and bin_length % 4 == 0
    assert 28 + json_length + bin_length == len(data)
    return json.loads(text), data[28 + json_length:]


def accessor_array(gltf: dict, binary: bytes, index: int) -> np.ndarray:
    """An accessor's values as stored (padded rows cut to the accessor's width); meshopt views
    decoded with the `meshopt` package."""
    accessor = gltf["accessors"][index]
    view = gltf["bufferViews"][accessor["bufferView"]]
    dtype, width = COMPONENTS[accessor["componentType"]], WIDTHS[accessor["type"]]
    count = accessor["count"]
    stride = view.get("byteStride", np.dtype(dtype).itemsize * width)
    compressed = view.get("extensions", {}).get("EXT_meshopt_compression")
    if compressed:
        import meshopt

        data = binary[compressed["byteOffset"]:compressed["byteOffset"] + compressed["byteLength"]]
        rows = meshopt.decode_gltf_buffer(data, compressed["count"], compressed["byteStride"],
                                          compressed["mode"], compressed.get("filter"))
        raw, start = np.ascontiguousarray(rows).view(np.uint8).reshape(-1).tobytes(), 0
    else:
        raw, start = binary, view["byteOffset"]
    start += accessor.get("byteOffset", 0)
    rows = np.frombuffer(raw, np.uint8, count * stride, start).reshape(count, stride)
    array = np.ascontiguousarray(rows[:, :np.dtype(dtype).itemsize * width]).view(dtype)
    return array.reshape(count, width) if width > 1 else array.reshape(count)


def attribute_values(gltf: dict, binary: bytes, index: int) -> np.ndarray:
    """Float values of an accessor, normalized integers mapped as the spec says."""
    accessor = gltf["accessors"][index]
    values = accessor_array(gltf, binary, index)
    if accessor.get("normalized"):
        info = np.iinfo(values.dtype)
        return np.maximum(values.astype(np.float64) / info.max, -1.0)
    return values.astype(np.float64)


def node_matrix(node: dict) -> np.ndarray:
    """The local matrix T R S of a glTF node (column vectors)."""
    matrix = np.eye(4)
    x, y, z, w = node.get("rotation", [0.0, 0.0, 0.0, 1.0])
    matrix[:3, :3] = [[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                      [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                      [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]]
    matrix[:3, :3] *= node.get("scale", [1.0, 1.0, 1.0])
    matrix[:3, 3] = node.get("translation", [0.0, 0.0, 0.0])
    return matrix


def global_matrices(gltf: dict) -> dict[int, np.ndarray]:
    matrices = {}

    def visit(index, parent):
        matrices[index] = parent @ node_matrix(gltf["nodes"][index])
        for child in gltf["nodes"][index].get("children", []):
            visit(child, matrices[index])

    for root in gltf["scenes"][gltf.get("scene", 0)]["nodes"]:
        visit(root, np.eye(4))
    return matrices


def engine_skinning(gltf: dict, binary: bytes, mesh_node: int,
                    matrices: dict | None = None) -> np.ndarray:
    """Posed vertices (V, 3) as the glTF spec says an engine computes them: per influence, the
    joint's global matrix times its inverse bind matrix, blended by the weights."""
    node = gltf["nodes"][mesh_node]
    skin = gltf["skins"][node["skin"]]
    attributes = gltf["meshes"][node["mesh"]]["primitives"][0]["attributes"]
    matrices = global_matrices(gltf) if matrices is None else matrices
    inverse_bind = accessor_array(gltf, binary, skin["inverseBindMatrices"])
    joint_matrices = np.stack([matrices[joint] @ ibm.reshape(4, 4).T
                               for joint, ibm in zip(skin["joints"], inverse_bind, strict=True)])
    positions = attribute_values(gltf, binary, attributes["POSITION"])
    points = np.concatenate([positions, np.ones((len(positions), 1))], axis=1)
    blended = np.zeros((len(positions), 16))  # the weighted sum of the joint matrices
    flat = joint_matrices.reshape(-1, 16)
    for k in range(sum(name.startswith("JOINTS_") for name in attributes)):
        joints = accessor_array(gltf, binary, attributes[f"JOINTS_{k}"]).astype(np.int64)
        weights = attribute_values(gltf, binary, attributes[f"WEIGHTS_{k}"])
        for slot in range(4):
            blended += weights[:, slot, None] * flat[joints[:, slot]]
    return np.einsum("vij,vj->vi", blended.reshape(-1, 4, 4), points)[:, :3]


def human_mesh_nodes(gltf: dict) -> list[int]:
    return [i for i, node in enumerate(gltf["nodes"]) if "skin" in node]


def template_index(gltf: dict, binary: bytes, mesh_node: int) -> np.ndarray:
    attributes = gltf["meshes"][gltf["nodes"][mesh_node]["mesh"]]["primitives"][0]["attributes"]
    values = accessor_array(gltf, binary, attributes[TEMPLATE_INDEX])
    assert np.array_equal(values, np.round(values))
    return values.astype(np.int64)


def placement(gltf: dict, mesh_node: int) -> np.ndarray:
    """The translation of the rig node that holds a human's skeleton (its place in the scene)."""
    root = gltf["skins"][gltf["nodes"][mesh_node]["skin"]]["skeleton"]
    (holder,) = [node for node in gltf["nodes"] if root in node.get("children", [])]
    return np.array(holder["translation"])


# ---- fixtures -------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def template(tiny_shapes):
    """The tiny set's template, its levels of detail simplified from the set's mean body."""
    template = GlbTemplate.from_assets(tiny_shapes.template, tiny_shapes.template["bone_names"])
    build_lods(template, np.mean(np.asarray(tiny_shapes.vertices), axis=0))
    return template


@pytest.fixture(scope="module")
def bodies(tiny_shapes, tiny_poses):
    """Three bodies in three training poses from different clips, with numpy extras."""
    train = tiny_poses.split("train")
    picks = train[np.linspace(0, len(train) - 1, 3).astype(int)]
    return [HumanGeometry(np.array(tiny_shapes.vertices[i]), tiny_shapes.bone_heads[i],
                          tiny_poses.quats[p],
                          {"height_m": tiny_shapes.params["height_m"][i], "index": np.int64(i)})
            for i, p in zip(range(3), picks, strict=True)]


@pytest.fixture(scope="module")
def rig_truncated(template):
    return template.rigs()[1]


def rig_posed(rig: Rig, body: HumanGeometry) -> np.ndarray:
    """The body posed by model.rig (root left in place), converted to glTF axes."""
    with torch.no_grad():
        posed = rig.skin(torch.as_tensor(body.rest_vertices[None]),
                         torch.as_tensor(body.bone_heads[None]),
                         torch.as_tensor(body.pose_quats[None]), on_ground=False)[0]
    return to_gltf_axes(posed.numpy()).astype(np.float64)


# ---- container and template -----------------------------------------------------------------

def test_axes_matrix_is_a_proper_rotation():
    assert np.allclose(ANNY_TO_GLTF @ ANNY_TO_GLTF.T, np.eye(3))
    assert np.isclose(np.linalg.det(ANNY_TO_GLTF), 1.0)
    up, forward, left = to_gltf_axes(np.array([[0, 0, 1.0], [0, -1.0, 0], [1.0, 0, 0]]))
    assert up.tolist() == [0, 1, 0] and forward.tolist() == [0, 0, 1] and left.tolist() == [1, 0, 0]
    # A quarter turn about Anny's up axis is a quarter turn about glTF's up axis.
    half = np.sqrt(0.5)
    assert np.allclose(quats_to_gltf(np.array([half, 0, 0, half])), [0, half, 0, half])


def test_bone_nodes_written_in_bulk_are_the_json_of_their_node_dicts():
    """service.gltf.skeleton writes a batch's bone nodes from its arrays: the text must read
    back as the node dicts (name, translation, rotation of the turned bones of a posed body,
    children), their numbers rounded to 8 decimals, whatever the numbers (signed zeros, tiny
    and large ones, halves) and names."""
    parents = np.array([-1, 0, 1, 1, 0])
    names = ["root", 'sp"ine', "arm.L", "arm.R", "leg\u00e9"]
    skin = SimpleNamespace(names=names, humanoid=[{"node": "root", "humanoid": "Hips"}],
                           bones=np.arange(5), root=0, body_rigs={},
                           children=[np.flatnonzero(parents == j).tolist() for j in range(5)])
    rng = np.random.default_rng(0)
    translations = rng.normal(size=(3, 5, 3)) * 10.0 ** rng.integers(-12, 4, (3, 5, 3))
    translations[0, 0] = [0.0, -0.0, 1e-5]
    translations[1, 0] = [-2.5e-9, 123456789.5, -0.125]
    rotated = [1, 3]
    rotations = rng.normal(size=(3, 2, 4))
    posed = [True, False, True]
    rigs = [body_rig(skin, f"h{i}_", i * 7) for i in range(3)]
    texts = skeleton_texts(rigs, translations, rotated, rotations, posed)
    for i, (rig, text) in enumerate(zip(rigs, texts, strict=True)):
        nodes = [{"name": f"h{i}_{name}", "translation": translations[i, j]}
                 for j, name in enumerate(names)]
        if posed[i]:
            for k, j in enumerate(rotated):
                nodes[j]["rotation"] = rotations[i, k]
        for j, children in enumerate(skin.children):
            if children:
                nodes[j]["children"] = [i * 7 + 1 + c for c in children]
        read = orjson.loads(b"[" + text + b"]")
        assert [list(node) for node in read] == [list(node) for node in nodes]  # keys, in order
        for node, expected in zip(read, nodes, strict=True):
            assert node["name"] == expected["name"] and node.get("children") == expected.get(
                "children")
            for key in ("translation", "rotation"):
                if key in expected:
                    assert np.allclose(node[key], np.round(expected[key], 8), rtol=1e-15,
                                       atol=1e-17), (node, key)
        assert rig.joints == tuple(range(i * 7 + 1, i * 7 + 6))
    assert b"123456789.5," in texts[1] and b'"translation":[0,0,0.00001]' in texts[0]
    with pytest.raises(ValueError, match="below 1e"):
        skeleton_texts(rigs[:1], np.full((1, 5, 3), 2e9), rotated, rotations[:1], posed[:1])


def test_container_layout(template, bodies):
    gltf, binary = read_glb(encode_humans(template, bodies[:2], GlbOptions(influences=8)))
    assert gltf["asset"] == {"version": "2.0", "generator": "dspp-humans"}
    assert gltf["buffers"] == [{"byteLength": len(binary)}]
    for view in gltf["bufferViews"]:
        assert view["byteOffset"] % 4 == 0 and "byteStride" not in view
        assert view["byteOffset"] + view["byteLength"] <= len(binary)
    targets = {}
    for mesh in gltf["meshes"]:
        primitive = mesh["primitives"][0]
        targets[primitive["indices"]] = 34963
        targets.update({a: 34962 for a in primitive["attributes"].values()})
    for skin in gltf["skins"]:
        targets[skin["inverseBindMatrices"]] = None
    for accessor, target in targets.items():
        view = gltf["bufferViews"][gltf["accessors"][accessor]["bufferView"]]
        assert view.get("target") == target
    # The template-constant arrays are stored once for both humans.
    first, second = (m["primitives"][0] for m in gltf["meshes"])
    assert first["indices"] == second["indices"]
    for name in ("JOINTS_0", "JOINTS_1", "WEIGHTS_0", "WEIGHTS_1", "TEXCOORD_0", TEMPLATE_INDEX):
        assert first["attributes"][name] == second["attributes"][name]
    assert first["attributes"]["POSITION"] != second["attributes"]["POSITION"]


def test_human_accessors_and_skin(template, bodies):
    body = bodies[0]
    gltf, binary = read_glb(encode_humans(template, [body], GlbOptions(influences=8)))
    (mesh_node,) = human_mesh_nodes(gltf)
    primitive = gltf["meshes"][gltf["nodes"][mesh_node]["mesh"]]["primitives"][0]
    attributes = primitive["attributes"]
    assert set(attributes) == {"POSITION", "NORMAL", "TEXCOORD_0", TEMPLATE_INDEX, "JOINTS_0",
                               "JOINTS_1", "WEIGHTS_0", "WEIGHTS_1"}
    for name in attributes:
        assert gltf["accessors"][attributes[name]]["count"] == template.glb_vertex_count
    indices = accessor_array(gltf, binary, primitive["indices"])
    assert indices.dtype == np.uint16 and len(indices) == FACES * 3
    assert np.array_equal(indices.reshape(-1, 3), template.indices.reshape(-1, 3))
    # Through the template index, the corners are the template's faces.
    index = template_index(gltf, binary, mesh_node)
    assert np.array_equal(index[indices].reshape(-1, 3), template.faces)

    weights = np.concatenate([accessor_array(gltf, binary, attributes[f"WEIGHTS_{k}"])
                              for k in range(2)], axis=1)
    # normalized unsigned shorts (core glTF), each row summing to exactly 65535
    assert weights.dtype == np.uint16 and all(
        gltf["accessors"][attributes[f"WEIGHTS_{k}"]].get("normalized") for k in range(2))
    assert (weights.sum(1, dtype=np.int64) == 65535).all()
    joints = np.concatenate([accessor_array(gltf, binary, attributes[f"JOINTS_{k}"])
                             for k in range(2)], axis=1)
    assert joints.dtype == np.uint8 and joints.max() < BONES
    assert (joints[weights == 0] == 0).all()

    skin = gltf["skins"][gltf["nodes"][mesh_node]["skin"]]
    assert len(skin["joints"]) == BONES
    assert [gltf["nodes"][j]["name"] for j in skin["joints"]] == template.bone_names
    inverse_bind = accessor_array(gltf, binary, skin["inverseBindMatrices"])
    assert inverse_bind.shape == (BONES, 16)
    heads = to_gltf_axes(body.bone_heads)
    expected = np.tile(np.eye(4), (BONES, 1, 1))
    expected[:, 3, :3] = -heads  # column-major storage: the translation is the last column
    assert np.allclose(inverse_bind.reshape(-1, 4, 4), expected, atol=1e-6)

    extras = gltf["nodes"][mesh_node]["extras"]
    assert extras == {"height_m": pytest.approx(float(body.extras["height_m"])),
                      "index": int(body.extras["index"])}


def test_positions_round_trip_in_gltf_axes(template, bodies):
    body = bodies[0]
    gltf, binary = read_glb(encode_humans(template, [body]))
    (mesh_node,) = human_mesh_nodes(gltf)
    attributes = gltf["meshes"][gltf["nodes"][mesh_node]["mesh"]]["primitives"][0]["attributes"]
    positions = accessor_array(gltf, binary, attributes["POSITION"])
    rest = np.asarray(body.rest_vertices)
    index = template_index(gltf, binary, mesh_node)
    assert np.array_equal(index[:VERTICES], np.arange(VERTICES))  # the template's vertices first
    assert np.abs(positions - rest[index] @ ANNY_TO_GLTF.T).max() < 1e-6
    accessor = gltf["accessors"][attributes["POSITION"]]
    assert accessor["min"] == positions.min(0).tolist()
    assert accessor["max"] == positions.max(0).tolist()
    # Y up, facing +Z, the body's left at +X.
    names = template.bone_names
    heads = to_gltf_axes(body.bone_heads)
    positions = positions[:VERTICES]
    top = positions[positions[:, 1].argmax()]
    assert top[1] > heads[names.index("head")][1] > heads[names.index("root")][1]
    assert heads[names.index("eye.L")][2] > heads[names.index("head")][2]
    assert heads[names.index("toe3-1.L")][2] > heads[names.index("foot.L")][2]
    assert heads[names.index("wrist.L")][0] > 0 > heads[names.index("wrist.R")][0]
    # The normal at the top of the head points up.
    normals = accessor_array(gltf, binary, attributes["NORMAL"])
    assert normals[positions[:, 1].argmax()][1] > 0.5


def test_engine_skinning_matches_the_rig(template, bodies, rig_truncated):
    """Skinning the GLB as the glTF spec says gives model.rig's posed bodies, each moved side by
    side along +X and up so that its lowest point is on y = 0."""
    gltf, binary = read_glb(encode_humans(template, bodies, GlbOptions(influences=8)))
    mesh_nodes = human_mesh_nodes(gltf)
    assert len(mesh_nodes) == 3
    x_offsets = []
    for body, mesh_node in zip(bodies, mesh_nodes, strict=True):
        node = gltf["nodes"][mesh_node]
        assert not {"translation", "rotation", "scale", "matrix"} & set(node)
        engine = engine_skinning(gltf, binary, mesh_node)
        reference = rig_posed(rig_truncated, body)[template_index(gltf, binary, mesh_node)]
        assert abs(engine[:, 1].min()) < 1e-5
        shift = engine - reference
        x_offset, y_offset, z_offset = placement(gltf, mesh_node)
        assert np.allclose(shift[:, 0], x_offset, atol=1e-5)
        assert np.allclose(shift[:, 1], -reference[:, 1].min(), atol=1e-5)
        assert y_offset == pytest.approx(-reference[:, 1].min(), abs=1e-5)
        assert np.allclose(shift[:, 2], 0.0, atol=1e-5) and z_offset == 0.0
        x_offsets.append(x_offset)
        # The pose is really applied: the posed body differs from the rest body.
        rest = to_gltf_axes(body.rest_vertices)[template_index(gltf, binary, mesh_node)]
        assert np.abs(reference - rest).max() > 0.05
    assert x_offsets == sorted(x_offsets)  # side by side along +X


def test_rest_pose_human(template, bodies):
    body = HumanGeometry(bodies[0].rest_vertices, bodies[0].bone_heads)
    gltf, binary = read_glb(encode_humans(template, [body]))
    (mesh_node,) = human_mesh_nodes(gltf)
    assert not any("rotation" in node for node in gltf["nodes"])
    engine = engine_skinning(gltf, binary, mesh_node)
    rest = to_gltf_axes(body.rest_vertices)[template_index(gltf, binary, mesh_node)]
    assert np.allclose(engine, rest + placement(gltf, mesh_node), atol=1e-5)
    assert abs(engine[:, 1].min()) < 1e-6


def test_posed_lowest_point_matches_the_rig(template, bodies, rig_truncated):
    for body in bodies:
        quats = np.tile([0.0, 0.0, 0.0, 1.0], (BONES, 1))
        quats[template.canonical_bones] = quats_to_gltf(body.pose_quats)
        rotations = quat_matrices(quats[template.canonical_bones])
        lowest = posed_lowest_y(template, to_gltf_axes(body.rest_vertices),
                                to_gltf_axes(body.bone_heads).astype(np.float64), rotations)
        assert lowest == pytest.approx(rig_posed(rig_truncated, body)[:, 1].min(), abs=1e-5)


def test_posed_lowest_point_matches_the_rig_on_many_bodies(template, tiny_shapes, tiny_poses,
                                                           rig_truncated):
    """The canonical-joint kinematics and sparse weights give the rig's lowest point for every
    training body, each in another pose (the extreme, lying and upside-down frames included)."""
    count = len(tiny_shapes.vertices)
    picks = np.linspace(0, len(tiny_poses.quats) - 1, count).astype(int)
    rest = torch.as_tensor(np.array(tiny_shapes.vertices))
    heads = torch.as_tensor(np.array(tiny_shapes.bone_heads))
    quats = torch.as_tensor(np.array(tiny_poses.quats[picks]))
    with torch.no_grad():
        posed = rig_truncated.skin(rest, heads, quats, on_ground=False)
    expected = posed[..., 2].amin(-1).numpy()
    for i in range(count):
        rotations = quat_matrices(quats_to_gltf(quats[i].numpy()))
        lowest = posed_lowest_y(template, to_gltf_axes(rest[i].numpy()),
                                to_gltf_axes(heads[i].numpy()).astype(np.float64), rotations)
        assert lowest == pytest.approx(float(expected[i]), abs=2e-6)


def skinned_footprints(weights, vertices: np.ndarray, affine: np.ndarray):
    """The first version: each body skinned (`skin_vertices`), then reduced (`_footprint`)."""
    posed = np.empty((1,) + vertices.shape[1:])
    footprints, lowest = np.empty((len(vertices), 4)), np.empty(len(vertices))
    for i in range(len(vertices)):
        skin_vertices(weights, vertices[i:i + 1], affine[i:i + 1], posed)
        footprints[i], lowest[i] = _footprint(posed[0])
    return footprints, lowest


def same_bits(a: np.ndarray, b: np.ndarray) -> bool:
    return np.array_equal(a, b, equal_nan=True) and np.array_equal(a.view(np.uint64),
                                                                   b.view(np.uint64))


@pytest.mark.parametrize("influences, skeleton", [(8, "full"), (4, "humanoid")])
def test_posed_footprints_are_those_of_the_skinned_bodies(template, bodies, influences,
                                                          skeleton):
    """The footprint kernel gives the bits of skinning a body and reducing it, alone or in a
    batch."""
    weights = template.skin(influences, skeleton).skin_matrix
    rest = to_gltf_axes(np.stack([body.rest_vertices for body in bodies]))
    heads = to_gltf_axes(np.stack([body.bone_heads for body in bodies])).astype(np.float64)
    rotations = quat_matrices(quats_to_gltf(np.stack([body.pose_quats for body in bodies]))
                              .reshape(-1, 4)).reshape(len(bodies), -1, 3, 3)
    affine = bone_transforms(template, heads, rotations)
    expected = skinned_footprints(weights, rest, affine)
    alone = [posed_footprints(weights, rest[i:i + 1], affine[i:i + 1]) for i in range(len(rest))]
    for footprints, lowest in [posed_footprints(weights, rest, affine),
                               [np.concatenate(arrays) for arrays in zip(*alone, strict=True)]]:
        assert same_bits(footprints, expected[0]) and same_bits(lowest, expected[1])


def test_posed_footprints_with_a_zero_bound_or_nan():
    """Bounds of exactly zero, whose sign numpy's reduction order keeps (and a NaN, which the
    fold would drop): the kernel marks the body and `posed_footprints` gives the first version's
    bits; a body without either is not marked."""
    weights = scipy.sparse.csr_matrix((np.array([1.0, 0.25, 0.75, 1.0, 1.0]),  # two bones
                                       np.array([0, 0, 1, 1, 0], np.int32),
                                       np.array([0, 1, 3, 4, 5], np.int32)), shape=(4, 2))
    rest = np.array([[0.0, 1.0, -1.0], [-0.0, -0.5, 0.0], [0.4, -0.2, 0.3], [1.0, 2.0, 3.0]],
                    np.float32)
    identity = np.eye(3, 4).reshape(12)
    moved = identity.copy()
    moved[[3, 7, 11]] = 1.5, 2.5, -3.5
    shifted = identity.copy()
    shifted[[3, 7, 11]] = -0.0, 0.0, -0.0
    vertices = np.stack([rest, rest + 1.0, rest, rest])
    vertices[3, 2, 1] = np.nan
    affine = np.stack([np.stack([identity, shifted]), np.stack([moved, moved]),
                       np.stack([shifted, identity]), np.stack([moved, identity])])
    expected = skinned_footprints(weights, vertices, affine)
    assert (expected[0][[0, 2], 0] == 0.0).all() and np.isnan(expected[1][3])
    raw = np.empty((4, 4)), np.empty(4)
    unsure = kernels.posed_footprints(vertices, weights.indptr, weights.indices, weights.data,
                                      affine, *raw, np.empty(4, bool))
    assert unsure.tolist() == [True, False, True, True]
    # without NaN the kernel's own bounds have the bits too: a posed zero is always +0
    assert same_bits(raw[0][:3], expected[0][:3]) and same_bits(raw[1][:3], expected[1][:3])
    footprints, lowest = posed_footprints(weights, vertices, affine)
    assert same_bits(footprints, expected[0]) and same_bits(lowest, expected[1])


# ---- weights and normals --------------------------------------------------------------------

def test_truncate_influences_keeps_the_largest_and_sums_to_one():
    rng = np.random.default_rng(0)
    indices = np.stack([rng.permutation(20)[:9] for _ in range(500)])
    weights = rng.random((500, 9)) ** 3
    weights[:100, 5:] = 0.0  # fewer influences than slots
    weights /= weights.sum(1, keepdims=True)
    joints, kept = truncate_influences(indices, weights, 20)
    assert joints.shape == kept.shape == (500, 8) and kept.dtype == np.float32
    assert np.abs(kept.sum(1, dtype=np.float64) - 1.0).max() < 1e-6
    assert (joints[kept == 0] == 0).all()
    dropped = np.take_along_axis(weights, np.argsort(weights, axis=1)[:, :1], axis=1)[:, 0]
    largest = np.take_along_axis(indices, np.argsort(-weights, axis=1)[:, :8], axis=1)
    assert np.array_equal(np.sort(joints[100:], 1), np.sort(largest[100:], 1))
    assert np.allclose(kept[100:], np.sort(weights[100:], 1)[:, ::-1][:, :8]
                       / (1 - dropped[100:, None]), atol=1e-6)


def test_truncation_error_is_small(template, bodies):
    error = truncation_error_mm(template, np.stack([b.rest_vertices for b in bodies]),
                                np.stack([b.bone_heads for b in bodies]),
                                np.stack([b.pose_quats for b in bodies]))
    assert 0.0 <= error["mean_mm"] <= error["max_mm"] < 5.0


def test_vertex_normals_are_unit_and_degenerate_vertices_point_up():
    """Two triangles of a horizontal square seen from above, and a vertex in no face."""
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    square = np.array([[0, 0, 0], [1, 0, 0], [1, 0, -1], [0, 0, -1], [5, 5, 5]], np.float32)
    topology = SimpleNamespace(faces=faces)
    normals = vertex_normals(square, topology)
    assert normals.dtype == np.float32
    assert np.allclose(normals[:4], [0, 1, 0]) and normals[4].tolist() == [0, 1, 0]


def bincount_normals(vertices: np.ndarray, corners: np.ndarray) -> np.ndarray:
    """The first version: face normals scattered onto the vertices with np.bincount."""
    planes = np.take(np.ascontiguousarray(vertices.T), corners, axis=1)
    u, w = planes[:, 1] - planes[:, 0], planes[:, 2] - planes[:, 0]
    faces = (u[1] * w[2] - u[2] * w[1], u[2] * w[0] - u[0] * w[2], u[0] * w[1] - u[1] * w[0])
    sums = np.stack([np.bincount(corners.reshape(-1), np.tile(n, 3), minlength=VERTICES)
                     for n in faces], axis=1)
    return (sums * (1.0 / np.linalg.norm(sums, axis=1, keepdims=True))).astype(np.float32)


def test_body_normals_are_the_bincount_normals(template, tiny_shapes):
    for vertices in tiny_shapes.vertices[:8]:
        vertices = to_gltf_axes(np.array(vertices))
        assert np.array_equal(vertex_normals(vertices, template),
                              bincount_normals(vertices, template.faces.T))


def test_body_normals_are_unit(template, bodies):
    normals = vertex_normals(to_gltf_axes(bodies[1].rest_vertices), template)
    assert normals.shape == (VERTICES, 3) and np.isfinite(normals).all()
    assert np.abs(np.linalg.norm(normals.astype(np.float64), axis=1) - 1.0).max() < 1e-6


# ---- shapes and sequences -------------------------------------------------------------------

def test_shapes_stand_side_by_side_on_the_ground(template, bodies):
    gltf, binary = read_glb(encode_shapes(template, bodies))
    assert "skins" not in gltf and len(gltf["meshes"]) == 3
    matrices = global_matrices(gltf)
    right = -np.inf
    for index, body in enumerate(bodies):
        node = gltf["nodes"][index]
        assert node["extras"]["index"] == int(body.extras["index"])
        primitive = gltf["meshes"][node["mesh"]]["primitives"][0]
        assert set(primitive["attributes"]) == {"POSITION", "NORMAL", "TEXCOORD_0", TEMPLATE_INDEX}
        positions = accessor_array(gltf, binary, primitive["attributes"]["POSITION"])
        vertex = accessor_array(gltf, binary, primitive["attributes"][TEMPLATE_INDEX]).astype(int)
        assert np.abs(positions - to_gltf_axes(body.rest_vertices)[vertex]).max() < 1e-6
        placed = positions @ matrices[index][:3, :3].T + matrices[index][:3, 3]
        assert abs(placed[:, 1].min()) < 1e-6
        assert placed[:, 0].min() >= right + 0.05  # side by side, apart
        right = placed[:, 0].max()


def test_morph_sequence(template, tiny_shapes):
    frames = np.array(tiny_shapes.vertices[:4])
    frames[2, :, 2] += 0.3  # lifted: put back on the ground
    gltf, binary = read_glb(encode_morph_sequence(template, frames, {"steps": 4}))
    mesh = gltf["meshes"][0]
    primitive = mesh["primitives"][0]
    targets = primitive["targets"]
    assert len(targets) == 3 and mesh["weights"] == [0.0] * 3
    assert mesh["extras"]["targetNames"] == ["frame_1", "frame_2", "frame_3"]
    assert gltf["nodes"][0]["extras"]["steps"] == 4
    base = accessor_array(gltf, binary, primitive["attributes"]["POSITION"])
    vertex = accessor_array(gltf, binary, primitive["attributes"][TEMPLATE_INDEX]).astype(int)
    assert len(vertex) == template.glb_vertex_count
    for k, target in enumerate(targets, start=1):
        accessor = gltf["accessors"][target["POSITION"]]
        assert "min" in accessor and "max" in accessor
        frame = base + accessor_array(gltf, binary, target["POSITION"])
        expected = to_gltf_axes(frames[k])[vertex]
        expected[:, 1] -= expected[:, 1].min()
        assert np.abs(frame - expected).max() < 1e-5
    (animation,) = gltf["animations"]
    (sampler,) = animation["samplers"]
    assert animation["channels"] == [{"sampler": 0, "target": {"node": 0, "path": "weights"}}]
    times = accessor_array(gltf, binary, sampler["input"])
    assert len(times) == 4 and (np.diff(times) > 0).all() and times[0] == 0.0
    weights = accessor_array(gltf, binary, sampler["output"])
    assert len(weights) == 4 * 3
    assert np.array_equal(weights.reshape(4, 3), np.eye(4, 3, k=-1))


# ---- errors ---------------------------------------------------------------------------------

def test_vertex_count_mismatch_is_a_clear_error(template, bodies):
    wrong = HumanGeometry(bodies[0].rest_vertices[:-10], bodies[0].bone_heads,
                          bodies[0].pose_quats)
    for encode in (encode_humans, encode_shapes):
        with pytest.raises(ValueError, match=f"{VERTICES} vertices, got {VERTICES - 10}"):
            encode(template, [wrong])
    with pytest.raises(ValueError, match=f"{VERTICES} vertices, got {VERTICES - 10}"):
        encode_morph_sequence(template, np.stack([wrong.rest_vertices] * 2), {})
    with pytest.raises(ValueError, match="no bodies"):
        encode_humans(template, [])
    with pytest.raises(ValueError, match="pose_quats"):
        encode_humans(template, [HumanGeometry(bodies[0].rest_vertices, bodies[0].bone_heads,
                                               bodies[0].pose_quats[:-1])])
    with pytest.raises(ValueError, match="NaN"):
        encode_shapes(template, [HumanGeometry(np.full((VERTICES, 3), np.nan))])


# ---- the Khronos validator ------------------------------------------------------------------

VARIANTS = {  # name: (what, count, options)
    "human": ("human", 1, GlbOptions()),
    "humans3": ("human", 3, GlbOptions()),
    "human-4-humanoid": ("human", 1, GlbOptions(influences=4, skeleton="humanoid")),
    "humans3-grid-humanoid": ("human", 3, GlbOptions(skeleton="humanoid", layout="grid")),
    "shapes": ("shape", 2, GlbOptions()),
    "human-lod3": ("human", 1, GlbOptions(lod=3)),
    "humans3-lods-all": ("human", 3, GlbOptions(lod="all")),
    "shapes-lods-all-quantize": ("shape", 2, GlbOptions(lod="all", compress="quantize")),
    "humans3-lod2-meshopt": ("human", 3, GlbOptions(lod=2, compress="meshopt")),
    "human-lod1-draco": ("human", 1, GlbOptions(lod=1, compress="draco")),
    "human-t-limb": ("human", 1, GlbOptions(bind="t", bone_axes="limb")),
    "humans3-t-limb-humanoid-meshopt": ("human", 3, GlbOptions(
        skeleton="humanoid", compress="meshopt", bind="t", bone_axes="limb")),
    "human-limb-draco": ("human", 1, GlbOptions(bone_axes="limb", compress="draco")),
}
for _compress in ("quantize", "meshopt", "draco"):
    VARIANTS[f"human-{_compress}"] = ("human", 1, GlbOptions(compress=_compress))
    VARIANTS[f"humans3-4-{_compress}"] = ("human", 3, GlbOptions(influences=4,
                                                                 compress=_compress))
    VARIANTS[f"shapes-{_compress}"] = ("shape", 2, GlbOptions(compress=_compress))


def encode_variant(template, bodies, name: str) -> bytes:
    what, count, options = VARIANTS[name]
    encode = encode_humans if what == "human" else encode_shapes
    return encode(template, bodies[:count], options)


@pytest.fixture(scope="module")
def encodings(template, bodies, tiny_shapes):
    encoded = {name: encode_variant(template, bodies, name) for name in VARIANTS}
    encoded["sequence"] = encode_morph_sequence(template, np.array(tiny_shapes.vertices[:3]),
                                                {"steps": 3})
    encoded["sequence-lod2"] = encode_morph_sequence(
        template, np.array(tiny_shapes.vertices[:3]), {"steps": 3}, lod=2)
    return encoded


@pytest.mark.slow
@pytest.mark.parametrize("kind", [*VARIANTS, "sequence", "sequence-lod2"])
def test_khronos_validator_accepts(kind, encodings):
    report = validate_glb(encodings[kind])
    issues = report["issues"]
    print(f"{kind}: {issues['numWarnings']} warnings, {issues['numInfos']} infos\n"
          f"{summary(report)}")
    assert issues["numErrors"] == 0, summary(report)
    assert issues["numWarnings"] == 0, summary(report)
    assert report["info"]["totalVertexCount"] > 0


@pytest.mark.slow
def test_khronos_validator_sees_broken_data(template, bodies):
    """The validator reads the binary data: non-unit normals are an error."""
    data = bytearray(encode_humans(template, bodies[:1]))
    gltf, _ = read_glb(bytes(data))
    normal = gltf["meshes"][0]["primitives"][0]["attributes"]["NORMAL"]
    start = 28 + struct.unpack_from("<I", data, 12)[0]
    start += gltf["bufferViews"][gltf["accessors"][normal]["bufferView"]]["byteOffset"]
    data[start:start + 12] = np.array([2.0, 0.0, 0.0], np.float32).tobytes()
    report = validate_glb(bytes(data))
    assert report["issues"]["numErrors"] > 0
    assert "ACCESSOR_VECTOR3_NON_UNIT" in summary(report)


# ---- UV seams, the template index ---------------------------------------------------------

def test_seams_are_split_into_vertices_with_one_uv_each(template, tiny_shapes):
    faces, uvs = tiny_shapes.template["faces"], tiny_shapes.template["uvs"]
    face_uvs = tiny_shapes.template["face_uvs"]
    order = template.order
    pairs = np.unique(np.stack([faces.reshape(-1), face_uvs.reshape(-1)], 1), axis=0)
    assert len(order.vertex) == len(pairs) > VERTICES
    assert np.array_equal(order.vertex[:VERTICES], np.arange(VERTICES))
    # Every corner keeps its template vertex and its UV (flipped to glTF's top-left origin).
    corners = order.indices
    assert np.array_equal(order.vertex[corners], faces.reshape(-1))
    expected = uvs[face_uvs.reshape(-1)] * [1, -1] + [0, 1]
    assert np.abs(order.texcoords[corners] - expected).max() < 1e-6


@pytest.mark.parametrize("lod", [0, 2])
def test_every_variant_keeps_the_template_order(template, bodies, lod):
    """Positions read back from each compression, put in template order by _TEMPLATE_INDEX,
    are the rest body (to each codec's precision) and the faces are the template's (the
    level's, over its kept template vertices)."""
    import DracoPy

    (level,) = levels(template, lod)
    kept = range(VERTICES) if level.kept is None else level.kept
    level_faces = template.faces if level.kept is None else level.kept[level.faces]
    rest = to_gltf_axes(bodies[0].rest_vertices).astype(np.float64)
    tolerance = {"none": 1e-6, "quantize": 3e-5, "meshopt": 3e-5, "draco": 2e-4}
    for compress, atol in tolerance.items():
        gltf, binary = read_glb(encode_humans(template, bodies[:1],
                                              GlbOptions(compress=compress, lod=lod)))
        (mesh_node,) = human_mesh_nodes(gltf)
        primitive = gltf["meshes"][0]["primitives"][0]
        if compress == "draco":
            draco = primitive["extensions"]["KHR_draco_mesh_compression"]
            view = gltf["bufferViews"][draco["bufferView"]]
            start = view["byteOffset"]
            mesh = DracoPy.decode(binary[start:start + view["byteLength"]])
            index = mesh.get_attribute_by_unique_id(draco["attributes"][TEMPLATE_INDEX])["data"]
            index = np.rint(index[:, 0]).astype(np.int64)
            positions, faces = np.asarray(mesh.points, np.float64), np.asarray(mesh.faces)
        else:
            index = template_index(gltf, binary, mesh_node)
            positions = attribute_values(gltf, binary, primitive["attributes"]["POSITION"])
            faces = accessor_array(gltf, binary, primitive["indices"]).reshape(-1, 3)
            if compress != "none":  # dequantization lives in the inverse bind matrices
                skin = gltf["skins"][0]
                ibm = accessor_array(gltf, binary, skin["inverseBindMatrices"])[0]
                head = to_gltf_axes(bodies[0].bone_heads)[0]
                matrix = ibm.reshape(4, 4).T.astype(np.float64)
                matrix[:3, 3] += head  # undo the root's inverse bind translation
                positions = positions @ matrix[:3, :3].T + matrix[:3, 3]
        assert np.abs(positions - rest[index]).max() < atol, compress
        assert set(np.unique(index)) == set(kept), compress
        assert np.array_equal(np.sort(np.sort(index[faces], 1), 0),
                              np.sort(np.sort(level_faces, 1), 0)), compress


def test_compressed_humans_skin_like_the_plain_one(template, bodies):
    """Engine skinning of the quantized and meshopt files is the plain file's to 1 mm: their
    positions are 16-bit (0.03 mm) and their weights 8-bit (measured: 0.38 mm at most)."""
    plain, binary = read_glb(encode_humans(template, bodies[:1]))
    reference = engine_skinning(plain, binary, human_mesh_nodes(plain)[0])[:VERTICES]
    plain_attributes = plain["meshes"][0]["primitives"][0]["attributes"]
    plain_normals = accessor_array(plain, binary, plain_attributes["NORMAL"])[:VERTICES]
    for compress in ("quantize", "meshopt"):
        gltf, data = read_glb(encode_humans(template, bodies[:1], GlbOptions(compress=compress)))
        (mesh_node,) = human_mesh_nodes(gltf)
        index = template_index(gltf, data, mesh_node)
        engine = engine_skinning(gltf, data, mesh_node)
        distance = np.linalg.norm(engine - reference[index], axis=1)
        assert distance.max() < 1e-3, (compress, distance.max())
        # 8-bit normals (octahedral under meshopt): within 2 degrees of the float ones
        attributes = gltf["meshes"][0]["primitives"][0]["attributes"]
        normals = attribute_values(gltf, data, attributes["NORMAL"])
        normals /= np.linalg.norm(normals, axis=1, keepdims=True)
        cosine = (normals * plain_normals[index]).sum(1)
        assert np.degrees(np.arccos(np.clip(cosine, -1, 1))).max() < 2.0, compress


# ---- 4 influences -------------------------------------------------------------------------

@pytest.fixture(scope="module")
def refit4(tiny_shapes, tiny_poses):
    t = tiny_shapes.template
    train = tiny_poses.quats[tiny_poses.split("train")]
    return refit_influences(t["template_vertices"], t["template_bone_heads"],
                            [str(n) for n in t["bone_names"]], t["bone_parents"],
                            t["skin_indices"], t["skin_weights"], train[::3])


@pytest.mark.slow
def test_four_refitted_influences_beat_the_largest_four(tiny_shapes, tiny_poses, refit4):
    """Re-fitted 4-influence weights stay within a few mm of anny's full skin over the training
    poses (measured on the full data: 1.8 mm train, 2.7 mm validation, against 34.5 and 39.8 mm
    for the largest four, 0.34 mm for the largest eight)."""
    t = tiny_shapes.template
    names, parents = [str(n) for n in t["bone_names"]], t["bone_parents"]
    bones, weights = refit4
    assert bones.shape == weights.shape == (VERTICES, 4)
    assert weights.min() >= 0 and np.abs(weights.sum(1) - 1).max() < 1e-9
    dense = dense_weights(t["skin_indices"], t["skin_weights"], BONES)
    # Only vertices with more than 4 influences can move: pose just those.
    many = (dense > 0).sum(1) > 4
    full = Rig.from_sparse_weights(names, parents, t["skin_indices"][many],
                                   t["skin_weights"][many])
    rigs = {"refit4": Rig.from_sparse_weights(names, parents, bones[many], weights[many])}
    for keep in (4, 8):
        rigs[keep] = Rig.from_sparse_weights(names, parents,
                                             *truncate(dense[many], keep))
    train = tiny_poses.quats[tiny_poses.split("train")][::2]
    body = np.array(tiny_shapes.vertices[:2])[:, many]
    heads = np.array(tiny_shapes.bone_heads[:2])
    error = {name: skinning_error_mm(full, rig, body, heads, train)["max_mm"]
             for name, rig in rigs.items()}
    print(error)
    assert error["refit4"] < 5.0 and error["refit4"] < error[4] / 4
    assert error[8] < 1.0
    # Vertices with at most 4 influences keep their own weights.
    few = (dense > 0).sum(1) <= 4
    refit_dense = dense_weights(bones, weights, BONES)
    assert np.abs(refit_dense[few] - dense[few] / dense[few].sum(1, keepdims=True)).max() < 1e-9


def test_four_influences_in_the_file(tiny_shapes, bodies, refit4):
    assets = {**tiny_shapes.template, "skin4_indices": refit4[0], "skin4_weights": refit4[1]}
    template4 = GlbTemplate.from_assets(assets, tiny_shapes.template["bone_names"])
    gltf, binary = read_glb(encode_humans(template4, bodies[:1], GlbOptions(influences=4)))
    attributes = gltf["meshes"][0]["primitives"][0]["attributes"]
    assert "JOINTS_1" not in attributes and "WEIGHTS_1" not in attributes
    assert gltf["skins"][0]["extras"]["weights"] == "refit"
    error = truncation_error_mm(template4, bodies[0].rest_vertices, bodies[0].bone_heads,
                                bodies[0].pose_quats, influences=4)
    assert error["max_mm"] < 5.0
    engine = engine_skinning(gltf, binary, human_mesh_nodes(gltf)[0])
    index = template_index(gltf, binary, human_mesh_nodes(gltf)[0])
    rig = Rig.from_sparse_weights(template4.bone_names, template4.parents, *refit4)
    reference = rig_posed(rig, bodies[0])[index] + placement(gltf, human_mesh_nodes(gltf)[0])
    assert np.abs(engine - reference).max() < 1e-5


def test_bundle_assets_carry_the_refitted_skin(tiny_shapes, tiny_poses, tiny_data):
    from model.bundle import make_assets

    regressor = np.load(tiny_data / "shapes" / "regressor.npy")
    train = tiny_poses.quats[tiny_poses.split("train")][::8]
    assets = make_assets(tiny_shapes.template, regressor, train)
    assert assets["skin4_indices"].shape == assets["skin4_weights"].shape == (VERTICES, 4)
    assert "skin4_indices" not in make_assets(tiny_shapes.template, regressor)
    template4 = GlbTemplate.from_assets({k: v.numpy() for k, v in assets.items()},
                                        tiny_shapes.template["bone_names"])
    assert template4.skin(4).fit == "refit" and template4.skin(8).fit == "largest"


# ---- the humanoid skeleton ----------------------------------------------------------------

def test_humanoid_map_names_every_required_bone(template):
    rows = humanoid_map(template.bone_names)
    unity = [row["humanoid"] for row in rows]
    assert len(set(unity)) == len(unity) == len(HUMANOID_BONES)
    required = ["Hips", "Spine", "Chest", "UpperChest", "Neck", "Head"] + [
        f"{side}{bone}" for side in ("Left", "Right") for bone in
        ("Shoulder", "UpperArm", "LowerArm", "Hand", "UpperLeg", "LowerLeg", "Foot", "Toes")]
    assert set(required) <= set(unity)
    assert all(row["mixamo"].startswith("mixamorig:") for row in rows)
    mapped = {row["bone"] for row in rows}
    assert set(CANONICAL_JOINTS) <= mapped  # so merged skins pose exactly
    by_name = {row["humanoid"]: row for row in rows}
    assert by_name["LeftUpperArm"]["mixamo"] == "mixamorig:LeftArm"
    assert by_name["LeftUpperArm"]["bone"] == "upperarm01.L"


def test_humanoid_skeleton_poses_as_the_full_rig(template, bodies):
    for influences in (8, 4):
        full, full_binary = read_glb(encode_humans(template, bodies[:1],
                                                   GlbOptions(influences=influences)))
        humanoid, binary = read_glb(encode_humans(
            template, bodies[:1], GlbOptions(influences=influences, skeleton="humanoid")))
        skin = humanoid["skins"][0]
        names = [humanoid["nodes"][j]["name"] for j in skin["joints"]]
        assert names[0] == "Hips" and len(names) == len(HUMANOID_BONES)
        assert {row["node"] for row in skin["extras"]["humanoid_bones"]} == set(names)
        reference = engine_skinning(full, full_binary, human_mesh_nodes(full)[0])
        engine = engine_skinning(humanoid, binary, human_mesh_nodes(humanoid)[0])
        assert np.abs(engine - reference).max() < 1e-5


# ---- crowds -------------------------------------------------------------------------------

def test_layout_keeps_boxes_apart():
    rng = np.random.default_rng(1)
    low = rng.uniform(-0.9, -0.1, (20, 2))
    boxes = np.stack([low[:, 0], low[:, 0] + rng.uniform(0.2, 1.8, 20),
                      low[:, 1], low[:, 1] + rng.uniform(0.2, 1.5, 20)], axis=1)
    for layout in ("row", "grid"):
        offsets = layout_offsets(boxes, layout, clearance=0.05)
        placed = boxes + np.repeat(offsets, 2, axis=1)
        for i in range(20):
            for j in range(i):
                gap = max(placed[i, 0] - placed[j, 1], placed[j, 0] - placed[i, 1],
                          placed[i, 2] - placed[j, 3], placed[j, 2] - placed[i, 3])
                assert gap >= 0.05 - 1e-9
        if layout == "row":
            assert (offsets[:, 1] == 0).all()


def test_a_scattered_crowd_keeps_its_discs_apart_and_is_the_same_for_the_same_seeds():
    rng = np.random.default_rng(2)
    low = rng.uniform(-0.9, -0.1, (30, 2))
    boxes = np.stack([low[:, 0], low[:, 0] + rng.uniform(0.2, 1.8, 30),
                      low[:, 1], low[:, 1] + rng.uniform(0.2, 1.5, 30)], axis=1)
    seeds = list(range(100, 130))
    offsets, headings = place_bodies(boxes, "scatter", seeds, clearance=0.05)
    radii = np.hypot(np.abs(boxes[:, :2]).max(1), np.abs(boxes[:, 2:]).max(1))
    centres = np.linalg.norm(offsets[:, None] - offsets[None], axis=-1)
    gaps = centres - radii[:, None] - radii[None]
    assert (gaps[~np.eye(30, dtype=bool)] >= 0.05 - 1e-9).all()
    assert np.allclose(offsets.mean(0), 0.0)
    assert headings.std() > 1.0  # spread over the circle, not all to +Z
    again = place_bodies(boxes, "scatter", seeds, clearance=0.05)
    assert np.array_equal(again[0], offsets) and np.array_equal(again[1], headings)
    other = place_bodies(boxes, "scatter", [s + 1 for s in seeds], clearance=0.05)
    assert not np.array_equal(other[1], headings)
    row_offsets, row_headings = place_bodies(boxes, "row", seeds)
    assert (row_headings == 0).all() and np.array_equal(row_offsets, layout_offsets(boxes, "row"))


def test_scattered_humans_turn_on_their_rig_nodes(template, bodies):
    seeded = [HumanGeometry(b.rest_vertices, b.bone_heads, b.pose_quats, {"seed": 40 + i})
              for i, b in enumerate(bodies)]
    options = GlbOptions(layout="scatter")
    data = encode_humans(template, seeded, options)
    assert encode_humans(template, seeded, options) == data
    gltf, _ = read_glb(data)
    holders = [n for n in gltf["nodes"] if n["name"].endswith("_rig")]
    turns = [n["rotation"] for n in holders]
    assert len(turns) == 3 and all(abs(np.linalg.norm(q) - 1) < 1e-9 and q[0] == q[2] == 0
                                   for q in turns)
    assert len({tuple(q) for q in turns}) == 3


@pytest.mark.slow
@pytest.mark.parametrize("layout", ["row", "grid", "scatter"])
def test_a_crowd_of_64_has_no_contact(template, tiny_shapes, tiny_poses, layout):
    """64 bodies in 64 poses spread over the clips (the wide ones included): no two meshes
    closer than 5 cm, unique node names, one skeleton under its own rig node per body."""
    from scipy.spatial import cKDTree

    picks = np.linspace(0, len(tiny_poses.quats) - 1, 64).astype(int)
    crowd = [HumanGeometry(np.array(tiny_shapes.vertices[i % 48]), tiny_shapes.bone_heads[i % 48],
                           tiny_poses.quats[p]) for i, p in enumerate(picks)]
    gltf, binary = read_glb(encode_humans(template, crowd, GlbOptions(layout=layout)))
    names = [node["name"] for node in gltf["nodes"]]
    assert len(set(names)) == len(names)
    assert len(gltf["skins"]) == 64
    scene = set(gltf["scenes"][0]["nodes"])
    holders = set()
    for skin in gltf["skins"]:
        (holder,) = [i for i, n in enumerate(gltf["nodes"]) if skin["skeleton"] in
                     n.get("children", [])]
        assert holder in scene and holder not in skin["joints"]
        holders.add(holder)
    assert len(holders) == 64
    matrices = global_matrices(gltf)
    meshes = [engine_skinning(gltf, binary, node, matrices) for node in human_mesh_nodes(gltf)]
    trees = [cKDTree(m) for m in meshes]
    boxes = np.array([[m[:, 0].min(), m[:, 0].max(), m[:, 2].min(), m[:, 2].max()]
                      for m in meshes])
    closest = np.inf
    for i in range(64):
        for j in range(i):
            gap = max(boxes[i, 0] - boxes[j, 1], boxes[j, 0] - boxes[i, 1],
                      boxes[i, 2] - boxes[j, 3], boxes[j, 2] - boxes[i, 3])
            assert gap >= 0.05 or layout == "scatter", (i, j, gap)  # turned: boxes may meet
            if gap < 0.3:  # near neighbours: the vertices' own distance
                closest = min(closest, float(trees[i].query(meshes[j])[0].min()))
    print(f"{layout}: closest vertices of neighbours {closest * 100:.1f} cm")
    assert closest >= 0.05
    assert all(abs(m[:, 1].min()) < 1e-5 for m in meshes)


# ---- options --------------------------------------------------------------------------------

def test_bad_options_are_clear_errors():
    for name, value in (("influences", 6), ("skeleton", "mixamo"), ("layout", "circle"),
                        ("compress", "zip"), ("lod", 4), ("lod", True), ("bind", "x"),
                        ("bone_axes", "local")):
        with pytest.raises(ValueError, match=name):
            GlbOptions(**{name: value})


# ---- three.js in headless Chromium ----------------------------------------------------------

def scene_box(template, bodies, name: str) -> np.ndarray:
    """The (2, 3) box of a variant's bodies as placed and posed, from the plain file's engine
    skinning (humans) or node transforms (shapes)."""
    what, count, options = VARIANTS[name]
    plain = GlbOptions(options.influences, options.skeleton, options.layout, lod=options.lod,
                       bind=options.bind)
    encode = encode_humans if what == "human" else encode_shapes
    gltf, binary = read_glb(encode(template, bodies[:count], plain))
    points = []
    if what == "human":
        points = [engine_skinning(gltf, binary, node) for node in human_mesh_nodes(gltf)]
    else:
        for index, matrix in global_matrices(gltf).items():  # the scene's: no MSFT_lod levels
            node = gltf["nodes"][index]
            position = accessor_array(gltf, binary,
                                      gltf["meshes"][node["mesh"]]["primitives"][0]["attributes"]
                                      ["POSITION"])
            points.append(position @ matrix[:3, :3].T + matrix[:3, 3])
    points = np.concatenate(points)
    return np.stack([points.min(0), points.max(0)])


@pytest.mark.slow
def test_three_js_loads_every_variant(template, bodies, encodings):
    """Each variant loads in three.js r170 (with its Draco and meshopt decoders), with its
    meshes, UVs and bones, and three's skinned bounding box is the one numpy computes."""
    from browser import viewer

    with viewer() as page:
        for name, (what, count, options) in VARIANTS.items():
            report = page.load(encodings[name], f"{name}.glb")
            assert report["meshes"] == count and report["uvs"] == count, (name, report)
            # three.js has no MSFT_lod: it shows the finest level of a file of all
            level = levels(template, options.lod)[0]
            assert report["vertices"] == count * len(level.order.vertex), (name, report)
            if what == "human":
                bones = len(template.skin(options.influences, options.skeleton).bones)
                assert report["skinned"] == count and report["bones"] == count * bones, name
            box = np.array([[report[k][a] for a in "xyz"] for k in ("min", "max")])
            expected = scene_box(template, bodies, name)
            assert np.abs(box - expected).max() < 2e-3, (name, box, expected)


# ---- through the service ------------------------------------------------------------------

def test_sample_options_reach_the_file(client):
    body = {"seed": 3, "count": 2, "influences": 4, "skeleton": "humanoid", "layout": "grid",
            "compress": "quantize"}
    response = client.post("/v1/sample", json=body)
    assert response.status_code == 200, response.text
    gltf, _ = read_glb(response.content)
    assert gltf["extensionsRequired"] == ["KHR_mesh_quantization"]
    attributes = gltf["meshes"][0]["primitives"][0]["attributes"]
    assert "JOINTS_1" not in attributes
    names = [gltf["nodes"][j]["name"] for j in gltf["skins"][1]["joints"]]
    assert names[0] == "h1_Hips" and len(names) == len(HUMANOID_BONES)
    response = client.post("/v1/sample", json={"seed": 3, "bind": "t", "bone_axes": "limb"})
    assert response.status_code == 200, response.text
    gltf, _ = read_glb(response.content)
    assert all("rotation" in gltf["nodes"][j] for j in gltf["skins"][0]["joints"])
    for field, value in (("influences", 6), ("skeleton", "x"), ("layout", "ring"),
                         ("compress", "zip"), ("bind", "T"), ("bone_axes", "bone")):
        response = client.post("/v1/sample", json={"seed": 1, field: value})
        assert response.status_code == 422, (field, response.text)


def test_topology_has_the_humanoid_map(client):
    rows = client.get("/v1/topology").json()["humanoid_bones"]
    assert {"humanoid": "Hips", "mixamo": "mixamorig:Hips", "bone": "root"} in rows
    assert len(rows) == len(HUMANOID_BONES)


@pytest.mark.parametrize("what", ["shape", "human", "human-t", "human-vrm"])
def test_template_index_round_trip_through_reconstruct(client, what):
    """A GLB from /v1/sample, posted back, reconstructs its rest body in template order: its
    bind-pose body by the template path, or, bound in a T-pose (bind=t, VRM), by the fit."""
    shape = client.post("/v1/sample", json={"what": "shape", "seed": 21, "format": "json"})
    rest = np.array(shape.json()["samples"][0]["vertices"])
    request = {"what": what.split("-")[0], "seed": 21}
    request.update({"human-t": {"bind": "t"}, "human-vrm": {"format": "vrm"}}.get(what, {}))
    glb = client.post("/v1/sample", json=request).content
    response = client.post("/v1/reconstruct",
                           files={"file": ("body.glb", glb, "model/gltf-binary")})
    assert response.status_code == 200, response.text
    result = response.json()
    assert result["method"] == ("template" if what in ("shape", "human") else "fit")
    assert result["error"]["mean_mm"] < 5.0
    # The reconstruction is the rest body in template order (the file stands it on the ground
    # and the reader moves it back into the rest frame, up to a few cm: compare shapes).
    decoded = np.array(result["vertices"])
    offset = (decoded - rest).mean(0)
    assert np.linalg.norm(decoded - offset - rest, axis=1).mean() * 1000 < 5.0


def test_scattered_shapes_stand_where_they_stand_whatever_the_compression(template, bodies):
    """A turned shape's quantization shift turns with it (T R S): the quantized file's world
    positions are the plain file's, to the quantization step."""
    from service.meshes import read_mesh

    seeded = [HumanGeometry(b.rest_vertices, extras={"seed": 7 + i}) for i, b in enumerate(bodies)]
    plain, quantized = (read_mesh(encode_shapes(template, seeded, GlbOptions(
        layout="scatter", compress=compress)), "glb") for compress in ("none", "quantize"))
    assert np.abs(quantized.vertices - plain.vertices).max() < 1e-3


# ---- levels of detail -----------------------------------------------------------------------

LOD_BOUND_MM = {1: 1.0, 2: 2.0, 3: 4.0}  # mean surface distance to lod 0, issue 26


def test_each_level_keeps_about_its_share_of_the_triangles(template):
    previous = VERTICES
    for level, share in TRIANGLE_SHARES.items():
        (lod,) = levels(template, level)
        assert abs(lod.triangle_count / FACES - share) < 0.01, (level, lod.triangle_count)
        assert len(lod.kept) < previous
        previous = len(lod.kept)


def test_levels_are_a_vertex_subset_with_new_faces_and_the_same_uvs(template, tiny_shapes):
    """A level's glTF vertices are template (vertex, UV) pairs of lod 0; its triangles are
    new, none degenerate; the same reference gives the same levels."""
    base = template.order
    pairs = {(int(v), tuple(uv)) for v, uv in zip(base.vertex, base.texcoords, strict=True)}
    again = GlbTemplate.from_assets(tiny_shapes.template, tiny_shapes.template["bone_names"])
    build_lods(again, np.mean(np.asarray(tiny_shapes.vertices), axis=0))
    for level in TRIANGLE_SHARES:
        (lod,) = levels(template, level)
        order = lod.order
        assert np.array_equal(lod.kept, np.unique(lod.kept))
        assert set(np.unique(order.template_vertex)) == set(lod.kept)
        assert {(int(v), tuple(uv)) for v, uv in zip(order.template_vertex, order.texcoords,
                                                      strict=True)} <= pairs
        corners = order.template_vertex[order.indices].reshape(-1, 3)
        assert (corners[:, 0] != corners[:, 1]).all() and (corners[:, 1] != corners[:, 2]).all()
        assert (corners[:, 0] != corners[:, 2]).all()
        assert np.array_equal(lod.kept[lod.faces], corners)  # normals over the file's triangles
        (same,) = levels(again, level)
        assert np.array_equal(same.kept, lod.kept) and np.array_equal(same.faces, lod.faces)


@pytest.mark.parametrize("compress", ["none", "meshopt"])
def test_a_files_normals_in_its_vertex_order_are_those_of_the_rows(template, bodies, compress):
    """Every level's per-body arrays are in the glTF vertex order its file writes (meshopt's
    own for meshopt), seam copies included: its normals have the bits of the normals of the
    level's rows over its triangles, each seam copy the normal of the vertex it copies."""
    rest = np.stack([to_gltf_axes(body.rest_vertices) for body in bodies])
    for lod in levels(template, "all"):
        order = lod.vertex_order(template, compress)
        rows = rest if lod.kept is None else rest[:, lod.kept]
        in_order = rest[:, order.template_vertex]
        assert np.array_equal(rows[:, order.vertex], in_order)
        assert np.array_equal(lod.normals(in_order, order),
                              model_vertex_normals(rows, lod.faces)[:, order.vertex]), lod.level
        assert np.array_equal(order.vertex[order.first_copy], np.arange(rows.shape[1]))


@pytest.mark.parametrize("lod", [1, 2, 3])
def test_a_level_has_uvs_and_the_skin_of_lod_zero(template, bodies, lod):
    """Four influences whose weights sum to one, UVs in [0, 1], and the engine skinning of
    every kept vertex is that of lod 0 (about the body's place: a level's footprint, and so
    its centring, is its own)."""
    options = GlbOptions(influences=4, lod=lod)
    gltf, binary = read_glb(encode_humans(template, bodies[:1], options))
    full, full_binary = read_glb(encode_humans(template, bodies[:1]))
    (node,), (full_node,) = human_mesh_nodes(gltf), human_mesh_nodes(full)
    mesh = gltf["meshes"][gltf["nodes"][node]["mesh"]]
    assert mesh["extras"] == {"lod": lod, "triangles": levels(template, lod)[0].triangle_count}
    attributes = mesh["primitives"][0]["attributes"]
    assert set(attributes) == {"POSITION", "NORMAL", "TEXCOORD_0", TEMPLATE_INDEX, "JOINTS_0",
                               "WEIGHTS_0"}
    weights = attribute_values(gltf, binary, attributes["WEIGHTS_0"])
    assert np.abs(weights.sum(1) - 1.0).max() < 1e-4
    uvs = attribute_values(gltf, binary, attributes["TEXCOORD_0"])
    assert uvs.min() >= 0.0 and uvs.max() <= 1.0
    index = template_index(gltf, binary, node)
    posed = np.empty((VERTICES, 3))
    posed[template_index(full, full_binary, full_node)] = (
        engine_skinning(full, full_binary, full_node) - placement(full, full_node))
    skinned = engine_skinning(gltf, binary, node) - placement(gltf, node)
    assert np.abs(skinned - posed[index]).max() < 1e-5


def test_each_level_is_within_its_error_bound_at_rest_and_posed(template, bodies):
    """The mean symmetric surface distance to lod 0 of a posed body (the skinned lod-0
    file, which a level's vertices are a subset of) and of its rest shape."""
    gltf, binary = read_glb(encode_humans(template, bodies[2:3]))
    (node,) = human_mesh_nodes(gltf)
    posed = np.empty((VERTICES, 3))
    posed[template_index(gltf, binary, node)] = engine_skinning(gltf, binary, node)
    rest = to_gltf_axes(bodies[2].rest_vertices)
    for level, bound in LOD_BOUND_MM.items():
        (lod,) = levels(template, level)
        for name, body in (("rest", rest), ("posed", posed)):
            mean, _ = lod_surface_error_mm(body, template.faces, lod.kept[lod.faces], 5000)
            assert mean < bound, (level, name, mean)


def test_lod_zero_is_the_file_of_a_template_without_levels(template, bodies, tiny_shapes):
    plain = GlbTemplate.from_assets(tiny_shapes.template, tiny_shapes.template["bone_names"])
    frames = np.array(tiny_shapes.vertices[:3])
    assert encode_humans(template, bodies, GlbOptions(lod=0)) == encode_humans(plain, bodies)
    assert encode_shapes(template, bodies, GlbOptions(lod=0)) == encode_shapes(plain, bodies)
    assert encode_morph_sequence(template, frames) == encode_morph_sequence(plain, frames)
    with pytest.raises(ValueError, match="levels of detail"):
        encode_humans(plain, bodies, GlbOptions(lod=1))


@pytest.mark.parametrize("what", ["human", "shape"])
def test_lods_all_holds_every_level_linked_by_msft_lod(template, bodies, what):
    encode = encode_humans if what == "human" else encode_shapes
    gltf, _ = read_glb(encode(template, bodies[:2], GlbOptions(lod="all", compress="quantize")))
    assert "MSFT_lod" in gltf["extensionsUsed"]
    assert "MSFT_lod" not in gltf["extensionsRequired"]
    roots = gltf["scenes"][0]["nodes"]
    finest = [i for i in roots if "mesh" in gltf["nodes"][i]]
    assert len(finest) == 2 and len(gltf["meshes"]) == 2 * 4
    for i in finest:
        ids = gltf["nodes"][i]["extensions"]["MSFT_lod"]["ids"]
        assert not set(ids) & set(roots)
        chain = [i, *ids]
        meshes = [gltf["meshes"][gltf["nodes"][n]["mesh"]] for n in chain]
        assert [mesh["extras"]["lod"] for mesh in meshes] == [0, 1, 2, 3]
        assert [mesh["extras"]["triangles"] for mesh in meshes] == [
            levels(template, k)[0].triangle_count for k in range(4)]
        if what == "human":  # every level skinned by the body's one skeleton
            joints = {tuple(gltf["skins"][gltf["nodes"][n]["skin"]]["joints"]) for n in chain}
            assert len(joints) == 1


def test_a_level_writes_a_body_the_same_in_any_batch(template, bodies):
    alone, alone_binary = read_glb(encode_humans(template, bodies[1:2], GlbOptions(lod=2)))
    crowd, crowd_binary = read_glb(encode_humans(template, bodies, GlbOptions(lod=2)))
    for name in ("POSITION", "NORMAL"):
        one = alone["meshes"][0]["primitives"][0]["attributes"][name]
        many = crowd["meshes"][1]["primitives"][0]["attributes"][name]
        assert np.array_equal(accessor_array(alone, alone_binary, one),
                              accessor_array(crowd, crowd_binary, many)), name


def test_a_morph_sequence_at_a_level(template, tiny_shapes):
    (lod,) = levels(template, 3)
    gltf, binary = read_glb(encode_morph_sequence(template, np.array(tiny_shapes.vertices[:3]),
                                                  lod=3))
    mesh = gltf["meshes"][0]
    assert mesh["extras"]["lod"] == 3
    primitive = mesh["primitives"][0]
    assert gltf["accessors"][primitive["indices"]]["count"] == 3 * lod.triangle_count
    index = accessor_array(gltf, binary, primitive["attributes"][TEMPLATE_INDEX]).astype(int)
    assert set(index) == set(lod.kept)
    with pytest.raises(ValueError, match="one level"):
        encode_morph_sequence(template, np.array(tiny_shapes.vertices[:3]), lod="all")


def test_lod_reaches_the_file_through_the_service(client):
    template = client.app.state.service.glb
    response = client.post("/v1/sample", json={"seed": 5, "count": 2, "lod": 2})
    assert response.status_code == 200, response.text
    gltf, _ = read_glb(response.content)
    indices = gltf["accessors"][gltf["meshes"][0]["primitives"][0]["indices"]]
    assert indices["count"] == 3 * levels(template, 2)[0].triangle_count
    response = client.post("/v1/sample", json={"seed": 5, "what": "shape", "lod": "all"})
    assert response.status_code == 200, response.text
    assert len(read_glb(response.content)[0]["meshes"]) == 4
    response = client.post("/v1/interpolate", json={
        "what": "shape", "start": {"seed": 1}, "end": {"seed": 2}, "steps": 2, "format": "glb",
        "lod": 1})
    assert response.status_code == 200, response.text
    assert read_glb(response.content)[0]["meshes"][0]["extras"]["lod"] == 1
    for value in (4, -1, "2", True, 1.5, "ALL", None):
        response = client.post("/v1/sample", json={"seed": 1, "lod": value})
        assert response.status_code == 422, (value, response.text)
        assert "lod" in response.text
    response = client.post("/v1/interpolate", json={
        "what": "shape", "start": {"seed": 1}, "end": {"seed": 2}, "format": "glb",
        "lod": "all"})
    assert response.status_code == 422, response.text


# ---- bind pose and bone frames --------------------------------------------------------------

def joint_positions(gltf: dict, mesh_node: int) -> np.ndarray:
    """(n, 3) world positions of a human's joints as the file poses them."""
    matrices = global_matrices(gltf)
    return np.stack([matrices[j][:3, 3] for j in gltf["skins"][gltf["nodes"][mesh_node]["skin"]]
                     ["joints"]])


def bind_matrices(gltf: dict, binary: bytes, mesh_node: int) -> np.ndarray:
    """(n, 4, 4) bind matrices of a human's joints: the inverses of its inverse bind matrices."""
    skin = gltf["skins"][gltf["nodes"][mesh_node]["skin"]]
    inverse = accessor_array(gltf, binary, skin["inverseBindMatrices"]).reshape(-1, 4, 4)
    return np.linalg.inv(inverse.transpose(0, 2, 1).astype(np.float64))


@pytest.mark.parametrize("skeleton", ["full", "humanoid"])
def test_a_t_bind_has_the_arms_horizontal_and_the_same_pose(template, bodies, skeleton):
    """bind=t: the mesh is bound with both upper arms and forearms horizontal, straight out; the
    file's joints stand where the rest-bound file's stand; its surface stays near the other's
    (skinning the T-posed body again is not the same blend: 1 mm mean, a few cm at most in the
    armpits)."""
    position = template.skin(4, skeleton).canonical  # of each canonical joint among the bones
    rest_bound, rest_binary = read_glb(encode_humans(template, bodies[:1],
                                                     GlbOptions(skeleton=skeleton)))
    gltf, binary = read_glb(encode_humans(template, bodies[:1],
                                          GlbOptions(skeleton=skeleton, bind="t")))
    (node,) = human_mesh_nodes(gltf)
    heads = bind_matrices(gltf, binary, node)[:, :3, 3]
    for side in "LR":
        arm = [position[CANONICAL_JOINTS.index(bone + side)]
               for bone in ("upperarm01.", "lowerarm01.", "wrist.")]
        for start, end in itertools.pairwise(arm):
            direction = heads[end] - heads[start]
            elevation = np.degrees(np.arcsin(abs(direction[1]) / np.linalg.norm(direction)))
            assert elevation < 5.0, (side, elevation)
            assert np.sign(direction[0]) == (1 if side == "L" else -1)
    joints, reference = joint_positions(gltf, node), joint_positions(rest_bound, node)
    assert np.abs((joints - joints[0]) - (reference - reference[0])).max() < 1e-5
    surface = engine_skinning(gltf, binary, node)[:VERTICES]
    expected = engine_skinning(rest_bound, rest_binary, node)[:VERTICES]
    distance = np.linalg.norm(surface - expected - (joints[0] - reference[0]), axis=1)
    assert distance.mean() < 1e-3 and distance.max() < 0.05, (distance.mean(), distance.max())


@pytest.mark.parametrize("options", [GlbOptions(bone_axes="limb"),
                                     GlbOptions(bone_axes="limb", bind="t", skeleton="humanoid")])
def test_limb_bones_point_at_their_children_and_skin_the_same(template, bodies, options):
    """bone_axes=limb: each joint's +Y points from its head to its child's (the mean of its
    children's) within 1 degree, posed and bound; the engine's skinned body is the
    world-aligned file's."""
    world_axes = GlbOptions(options.influences, options.skeleton, bind=options.bind)
    reference, reference_binary = read_glb(encode_humans(template, bodies[:2], world_axes))
    gltf, binary = read_glb(encode_humans(template, bodies[:2], options))
    matrices = global_matrices(gltf)
    for node in human_mesh_nodes(gltf):
        joints = gltf["skins"][gltf["nodes"][node]["skin"]]["joints"]
        binds = bind_matrices(gltf, binary, node)
        for frames in (np.stack([matrices[j] for j in joints]), binds):
            for k, joint in enumerate(joints):
                children = [joints.index(c) for c in gltf["nodes"][joint].get("children", [])]
                if not children:
                    continue
                along = frames[children, :3, 3].mean(0) - frames[k, :3, 3]
                if np.linalg.norm(along) < 1e-6:
                    continue
                cosine = frames[k, :3, 1] @ along / np.linalg.norm(along)
                assert np.degrees(np.arccos(min(cosine, 1.0))) < 1.0, gltf["nodes"][joint]["name"]
        expected = engine_skinning(reference, reference_binary, node)
        assert np.abs(engine_skinning(gltf, binary, node) - expected).max() < 1e-5


# ---- VRM ------------------------------------------------------------------------------------

REQUIRED_VRM_BONES = ["hips", "spine", "head", "leftUpperLeg", "leftLowerLeg", "leftFoot",
                      "rightUpperLeg", "rightLowerLeg", "rightFoot", "leftUpperArm",
                      "leftLowerArm", "leftHand", "rightUpperArm", "rightLowerArm", "rightHand"]


def test_vrm_bone_names():
    assert vrm_bone("Hips") == "hips" and vrm_bone("LeftUpperArm") == "leftUpperArm"
    assert vrm_bone("LeftThumbProximal") == "leftThumbMetacarpal"
    assert vrm_bone("RightThumbIntermediate") == "rightThumbProximal"
    assert vrm_bone("RightThumbDistal") == "rightThumbDistal"
    assert vrm_bone("LeftIndexIntermediate") == "leftIndexIntermediate"


@pytest.mark.parametrize("skeleton", ["full", "humanoid"])
def test_a_vrm_is_one_t_posed_avatar_with_its_humanoid_bones(template, bodies, skeleton):
    """VRMC_vrm 1.0 names a node for every humanoid bone (the required ones among them), meta
    carries the licence; the skeleton rests in the T-pose it is bound in (no joint turns) and the
    arms are horizontal; the body stands on y = 0."""
    gltf, binary = read_glb(encode_vrm(template, bodies[0], "test", GlbOptions(
        skeleton=skeleton)))
    assert "VRMC_vrm" in gltf["extensionsUsed"]
    vrm = gltf["extensions"]["VRMC_vrm"]
    assert vrm["specVersion"] == "1.0"
    assert vrm["meta"]["licenseUrl"] == "https://vrm.dev/licenses/1.0/"
    assert vrm["meta"]["name"] == "test" and vrm["meta"]["authors"]
    bones = vrm["humanoid"]["humanBones"]
    assert set(REQUIRED_VRM_BONES) <= set(bones) and len(bones) == len(HUMANOID_BONES)
    (node,) = human_mesh_nodes(gltf)
    joints = gltf["skins"][0]["joints"]
    assert {bone["node"] for bone in bones.values()} <= set(joints)
    for joint in joints:
        assert np.allclose(gltf["nodes"][joint].get("rotation", [0, 0, 0, 1]), [0, 0, 0, 1],
                           atol=1e-6)
    matrices = global_matrices(gltf)
    for side in ("left", "right"):
        arm = [matrices[bones[f"{side}{bone}"]["node"]][:3, 3]
               for bone in ("UpperArm", "LowerArm", "Hand")]
        assert abs(arm[2][1] - arm[0][1]) < 1e-4 and abs(arm[2][0]) > abs(arm[0][0]) + 0.3
    assert abs(engine_skinning(gltf, binary, node)[:, 1].min()) < 1e-5


def test_vrm_through_the_service(client):
    for body, accept in (({"seed": 4, "format": "vrm"}, None),
                         ({"what": "shape", "seed": 4}, "model/vrm")):
        response = client.post("/v1/sample", json=body, headers={"Accept": accept or "*/*"})
        assert response.status_code == 200, response.text
        assert response.headers["content-type"] == "model/vrm"
        assert ".vrm" in response.headers["content-disposition"]
        gltf, _ = read_glb(response.content)
        name = gltf["extensions"]["VRMC_vrm"]["meta"]["name"]
        assert name == f"DSPP {body.get('what', 'human')} 4"
    for body in ({"seed": 4, "count": 2, "format": "vrm"},
                 {"what": "pose", "seed": 4, "format": "vrm"}):
        response = client.post("/v1/sample", json=body)
        assert response.status_code == 422, response.text
        assert response.json()["error"]["code"] == "unsupported_format"
    response = client.post("/v1/interpolate", json={"start": {"seed": 1}, "end": {"seed": 2},
                                                    "format": "vrm"})
    assert response.status_code == 422 and response.json()["error"]["code"] == "unsupported_format"
    shape = client.post("/v1/sample", json={"what": "shape", "seed": 8, "format": "json"})
    vertices = shape.json()["samples"][0]["vertices"]
    response = client.post("/v1/reconstruct?format=vrm", json={"what": "shape",
                                                               "vertices": vertices})
    assert response.status_code == 200, response.text
    assert "VRMC_vrm" in read_glb(response.content)[0]["extensions"]


@pytest.mark.slow
def test_three_vrm_loads_a_vrm_with_every_required_bone(template, bodies):
    """@pixiv/three-vrm 3.5.5 in headless Chromium reads the file as VRM 1.0 with every
    required humanoid bone; its arms stand horizontal; the Khronos validator passes it."""
    from browser import viewer

    data = encode_vrm(template, bodies[1], "three-vrm", GlbOptions(skeleton="humanoid"))
    report = validate_glb(data)
    assert report["issues"]["numErrors"] == 0 and report["issues"]["numWarnings"] == 0, \
        summary(report)
    with viewer() as page:
        loaded = page.load_vrm(data)
    assert loaded["version"] == "1" and loaded["missing"] == [], loaded
    assert set(REQUIRED_VRM_BONES) <= set(loaded["found"])
    assert len(loaded["found"]) == len(HUMANOID_BONES)
    joints = loaded["joints"]
    for side in ("left", "right"):
        assert abs(joints[f"{side}Hand"][1] - joints[f"{side}UpperArm"][1]) < 1e-3
    assert abs(loaded["min"]["y"]) < 1e-4


def test_a_reconstruction_is_rigged_with_the_query_options(client):
    """format=glb of /v1/reconstruct is the rigged human, written with the GLB options of the
    query, as /v1/sample writes one; bad options are 422."""
    shape = client.post("/v1/sample", json={"what": "shape", "seed": 8, "format": "json"})
    body = {"what": "shape", "vertices": shape.json()["samples"][0]["vertices"]}
    plain = read_glb(client.post("/v1/reconstruct?format=glb", json=body).content)[0]
    response = client.post("/v1/reconstruct?format=glb&skeleton=humanoid&influences=8&lod=2"
                           "&compress=quantize&bind=t&bone_axes=limb", json=body)
    assert response.status_code == 200, response.text
    gltf, _ = read_glb(response.content)
    assert len(gltf["skins"][0]["joints"]) == len(HUMANOID_BONES) < len(plain["skins"][0]["joints"])
    attributes = gltf["meshes"][0]["primitives"][0]["attributes"]
    assert "JOINTS_1" in attributes and "JOINTS_1" not in plain["meshes"][0]["primitives"][0][
        "attributes"]
    assert gltf["meshes"][0]["extras"]["lod"] == 2
    assert gltf["extensionsRequired"] == ["KHR_mesh_quantization"]
    assert gltf["skins"][0]["extras"]["bind"] == "t"
    for query in ("influences=6", "lod=4", "bind=x", "bone_axes=bone", "skeleton=mixamo"):
        response = client.post(f"/v1/reconstruct?format=glb&{query}", json=body)
        assert response.status_code == 422, (query, response.text)
