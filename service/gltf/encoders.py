"""The three encoders: humans (skinned meshes posed by their skeleton nodes), rest shapes, and
morph-target sequences (interpolation)."""

from dataclasses import dataclass

import numpy as np

from model.rig import CANONICAL_JOINTS
from service.gltf.compression import _Primitives
from service.gltf.container import (
    _ARRAY_BUFFER,
    _ELEMENT_ARRAY_BUFFER,
    _Builder,
    _check,
    _check_count,
    _numpy,
)
from service.gltf.posing import (
    _footprint,
    bone_transforms,
    heading_quaternion,
    place_bodies,
    posed_footprints,
    quat_matrices,
    vertex_normals,
)
from service.gltf.template import (
    DEFAULT_OPTIONS,
    TEMPLATE_INDEX,
    GlbOptions,
    GlbTemplate,
    HumanGeometry,
    Skin,
    quats_to_gltf,
    to_gltf_axes,
)

_MATERIAL = {"name": "skin", "pbrMetallicRoughness": {
    "baseColorFactor": [0.8, 0.62, 0.52, 1.0], "metallicFactor": 0.0, "roughnessFactor": 0.7}}


SPACING_M = 0.8  # distance between neighbours of a morph-free file of rest shapes, along +X


FPS = 10.0  # keyframes per second of a morph sequence


def _stack(bodies: list[HumanGeometry], name: str, shape: tuple) -> np.ndarray:
    """One (B, ...) float array of the bodies' `name` arrays, each checked against `shape`."""
    if any(getattr(body, name) is None for body in bodies):
        raise ValueError("a human needs its rest bone heads")
    what = "vertices" if name == "rest_vertices" else name
    return np.stack([_check(getattr(body, name), shape, what) for body in bodies])


def _poses(template: GlbTemplate, skin: Skin, bodies: list[HumanGeometry]):
    """For the whole batch: glTF-axes rest vertices (B, V, 3), heads (B, J, 3), per-exported-
    bone quaternions (B, bones, 4), and the posed bodies' footprints (B, 4) and lowest y (B,).

    The bones' transforms are computed for the batch at once, the footprints body by body
    (`posed_footprints`)."""
    rest = to_gltf_axes(_stack(bodies, "rest_vertices", (template.vertex_count, 3)))
    heads = to_gltf_axes(_stack(bodies, "bone_heads", (template.bone_count, 3))).astype(np.float64)
    quats = np.zeros((len(bodies), len(skin.bones), 4))
    quats[..., 3] = 1.0
    with_pose = [i for i, body in enumerate(bodies) if body.pose_quats is not None]
    if with_pose:
        poses = np.stack([_check(bodies[i].pose_quats, (len(CANONICAL_JOINTS), 4), "pose_quats")
                          for i in with_pose])
        quats[np.ix_(with_pose, skin.canonical)] = quats_to_gltf(poses)
    rotations = quat_matrices(quats[:, skin.canonical].reshape(-1, 4)).reshape(
        len(bodies), -1, 3, 3)
    footprints, lowest = posed_footprints(skin.skin_matrix, rest,
                                          bone_transforms(template, heads, rotations))
    return rest, heads, quats, footprints, lowest


def encode_humans(template: GlbTemplate, bodies: list[HumanGeometry],
                  options: GlbOptions = DEFAULT_OPTIONS) -> bytes:
    """Posed, rigged humans in one scene, each standing on y = 0, placed by their posed
    footprints (`options.layout`) so that no two come closer than 5 cm.

    Each human is two scene root nodes: its skinned mesh (extras on it) and a `human_i_rig`
    node holding the root of its own skeleton and the body's place (so Blender makes one
    armature per body). With several bodies, node names get an `h{i}_` prefix. The per-template
    arrays (indices, UVs, template index, joints, weights) are shared by all humans of the file.
    Rest vertices, bone heads and rotations are converted for all bodies at once; the
    footprints and normals are kernels that walk the bodies one by one, a bulk batch split
    over the cores (`model.bulk`).
    """
    _check_count(bodies)
    skin = template.skin(options.influences, options.skeleton)
    order = template.vertex_order(options.compress)
    rest, heads, quats, footprints, lowest = _poses(template, skin, bodies)
    offsets, headings = place_bodies(footprints, options.layout, _seeds(bodies))
    placements = _tuples(np.stack([offsets[:, 0], -lowest, offsets[:, 1]], axis=1))
    # the skeletons' numbers for the whole batch at once, one conversion to lists each
    bone_heads = heads[:, skin.bones]
    translations = bone_heads - bone_heads[:, np.maximum(skin.parents, 0)]
    translations[:, skin.root] = bone_heads[:, skin.root]
    translations, rotations = _tuples(translations), _tuples(quats[:, skin.canonical])
    builder = _Builder(meshopt=options.compress == "meshopt")
    primitives = _Primitives(template, builder, order, options.compress, skin)
    nodes, meshes, skins, scene = [], [], [], []
    normals = vertex_normals(rest, template)  # the batch at once: split over the cores
    for i, body in enumerate(bodies):
        primitive, dequantize = primitives.add(rest[i], normals[i])
        rig = _body_rig(skin, f"h{i}_" if len(bodies) > 1 else "", len(nodes))
        holder = {"name": f"human_{i}_rig", "translation": placements[i],
                  "children": rig.holder_children}
        if headings[i]:
            holder["rotation"] = heading_quaternion(headings[i])
        nodes.append(holder)
        nodes += _skeleton_nodes(skin, rig, translations[i],
                                 None if body.pose_quats is None else rotations[i])
        skins.append({"joints": rig.joints, "skeleton": rig.joints[skin.root],
                      "inverseBindMatrices": builder.accessor(
                          _inverse_binds(bone_heads[i], dequantize)),
                      "extras": {"humanoid_bones": rig.humanoid, "weights": skin.fit}})
        meshes.append({"name": f"human_{i}", "primitives": [primitive]})
        nodes.append({"name": f"human_{i}", "mesh": i, "skin": i, "extras": body.extras})
        scene += [rig.holder, len(nodes) - 1]
    return builder.glb({"scene": 0, "scenes": [{"nodes": scene}], "nodes": nodes,
                        "meshes": meshes, "skins": skins, "materials": [_MATERIAL]})


def _seeds(bodies: list[HumanGeometry]) -> list[int]:
    """The bodies' seeds (their extras), the stream a scattered crowd is drawn from."""
    return [int(body.extras.get("seed") or 0) for body in bodies]


def _turn_about_y(heading: float) -> np.ndarray:
    """The (3, 3) turn of `heading_quaternion`."""
    c, s = np.cos(heading), np.sin(heading)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _tuples(array: np.ndarray) -> list:
    """(..., n) array -> nested lists of n-tuples of Python numbers. Tuples, not lists: the
    garbage collector stops tracking tuples of numbers, and dicts holding only such values, so
    a file's thousands of nodes do not bring on full collections of the loaded service's heap
    (with lists: 6 in 30 count=64 encodes, none with tuples; one gc.collect() of those 400,000
    objects took 174 ms)."""
    row = np.dtype([(str(k), array.dtype) for k in range(array.shape[-1])])
    return np.ascontiguousarray(array).view(row)[..., 0].tolist()


@dataclass
class _BodyRig:
    """What one body's rig nodes share with the same body of every other file: its holder node
    index, the node names and humanoid rows (with the body's prefix), the joints' node indices,
    and (bone, children's node indices) for every bone with children. Tuples: see `_tuples`."""

    holder: int
    holder_children: tuple[int]
    names: list[str]
    humanoid: list[dict]
    joints: tuple[int, ...]
    children: list[tuple[int, tuple[int, ...]]]


def _body_rig(skin: Skin, prefix: str, holder: int) -> _BodyRig:
    """The `_BodyRig` of the body whose holder node is `holder`, cached on the skin (a file of
    n bodies reuses those of the files before it)."""
    key = (prefix, holder)
    if key not in skin.body_rigs:
        base = holder + 1  # the body's bones follow its holder node
        skin.body_rigs[key] = _BodyRig(
            holder, (base + skin.root,), [prefix + name for name in skin.names],
            [{**row, "node": prefix + row["node"]} for row in skin.humanoid],
            tuple(range(base, base + len(skin.bones))),
            [(j, tuple(base + c for c in children)) for j, children in enumerate(skin.children)
             if children])
    return skin.body_rigs[key]


def _skeleton_nodes(skin: Skin, rig: _BodyRig, translations: list, rotations: list | None
                    ) -> list[dict]:
    """One body's bone nodes; `rotations` are the canonical joints' (None: the rest pose)."""
    nodes = [{"name": name, "translation": translation}
             for name, translation in zip(rig.names, translations, strict=True)]
    if rotations is not None:
        for j, rotation in zip(skin.canonical.tolist(), rotations, strict=True):
            nodes[j]["rotation"] = rotation
    for j, children in rig.children:
        nodes[j]["children"] = children
    return nodes


def _inverse_binds(heads: np.ndarray, dequantize: np.ndarray | None) -> np.ndarray:
    """(bones, 16) float32 column-major inverse bind matrices of bones at rest `heads`: a
    translation by -head, after the dequantization of quantized positions if any."""
    inverse_bind = np.tile(np.eye(4, dtype=np.float64), (len(heads), 1, 1))
    inverse_bind[:, :3, 3] = -heads
    if dequantize is not None:  # quantized positions: the skin applies their dequantization
        inverse_bind = inverse_bind @ dequantize
    return inverse_bind.transpose(0, 2, 1).reshape(-1, 16).astype(np.float32)  # columns


def encode_shapes(template: GlbTemplate, bodies: list[HumanGeometry],
                  options: GlbOptions = DEFAULT_OPTIONS) -> bytes:
    """Rest-pose bodies (no skin), each on y = 0 through its node's translation, placed by
    their footprints as humans are; the mesh keeps the rest vertices in glTF axes."""
    _check_count(bodies)
    order = template.vertex_order(options.compress)
    rests = to_gltf_axes(_stack(bodies, "rest_vertices", (template.vertex_count, 3)))
    footprints, lowest = zip(*map(_footprint, rests), strict=True)
    offsets, headings = place_bodies(np.stack(footprints), options.layout, _seeds(bodies))
    builder = _Builder(meshopt=options.compress == "meshopt")
    primitives = _Primitives(template, builder, order, options.compress, None)
    nodes, meshes = [], []
    normals = vertex_normals(rests, template)
    for body, rest, normal, low, (x_offset, z_offset), heading in zip(
            bodies, rests, normals, lowest, offsets, headings, strict=True):
        primitive, dequantize = primitives.add(rest, normal)
        name = f"shape_{len(meshes)}"
        meshes.append({"name": name, "primitives": [primitive]})
        node = {"name": name, "mesh": len(meshes) - 1, "extras": body.extras,
                "translation": [float(x_offset), -float(low), float(z_offset)]}
        if heading:
            node["rotation"] = heading_quaternion(heading)
        if dequantize is not None:  # T R S: the dequantizing shift turns with the body
            node["translation"] = (np.array(node["translation"])
                                   + _turn_about_y(heading) @ dequantize[:3, 3]).tolist()
            node["scale"] = [float(dequantize[0, 0])] * 3
        nodes.append(node)
    return builder.glb({"scene": 0, "scenes": [{"nodes": list(range(len(nodes)))}],
                        "nodes": nodes, "meshes": meshes, "materials": [_MATERIAL]})


def encode_morph_sequence(template: GlbTemplate, frames, extras: dict | None = None,
                          fps: float = FPS) -> bytes:
    """A sequence of (S, V, 3) bodies (Anny axes, rest or posed) as one mesh with morph targets.

    Each frame is put on the ground. The base mesh is frame 0 and target k - 1 holds the
    displacement (POSITION and NORMAL) of frame k; a LINEAR animation of the node's weights
    plays the frames at `fps` (keyframe k: weight 1 on frame k's target, 0 elsewhere; keyframe 0
    all zero), so that between keyframes the body blends linearly from one frame to the next.
    """
    frames = _numpy(frames)
    if frames.ndim != 3 or len(frames) < 2:
        raise ValueError(f"frames: expected (S >= 2, V, 3), got shape {list(frames.shape)}")
    frames = to_gltf_axes(_check(frames, (len(frames), template.vertex_count, 3), "vertices"))
    frames[..., 1] -= frames[..., 1].min(axis=1, keepdims=True)
    normals = np.stack([vertex_normals(frame, template) for frame in frames])
    vertex = template.order.vertex
    frames, normals = frames[:, vertex], normals[:, vertex]
    builder = _Builder()
    attributes = {"POSITION": builder.accessor(frames[0], _ARRAY_BUFFER, bounds=True),
                  "NORMAL": builder.accessor(normals[0], _ARRAY_BUFFER)}
    if template.order.texcoords is not None:
        attributes["TEXCOORD_0"] = builder.accessor(template.order.texcoords, _ARRAY_BUFFER)
    attributes[TEMPLATE_INDEX] = builder.accessor(template.order.template_index, _ARRAY_BUFFER)
    targets = [{"POSITION": builder.accessor(frames[k] - frames[0], _ARRAY_BUFFER, bounds=True),
                "NORMAL": builder.accessor(normals[k] - normals[0], _ARRAY_BUFFER)}
               for k in range(1, len(frames))]
    names = [f"frame_{k}" for k in range(1, len(frames))]
    times = (np.arange(len(frames)) / fps).astype(np.float32)
    weights = np.eye(len(frames), len(targets), k=-1, dtype=np.float32).reshape(-1)
    sampler = {"input": builder.accessor(times, bounds=True), "output": builder.accessor(weights),
               "interpolation": "LINEAR"}
    mesh = {"name": "sequence", "weights": [0.0] * len(targets), "extras": {"targetNames": names},
            "primitives": [{"attributes": attributes, "targets": targets, "material": 0,
                            "indices": builder.accessor(template.indices, _ELEMENT_ARRAY_BUFFER)}]}
    animation = {"name": "sequence", "samplers": [sampler],
                 "channels": [{"sampler": 0, "target": {"node": 0, "path": "weights"}}]}
    node = {"name": "sequence", "mesh": 0, "extras": {**(extras or {}), "fps": fps}}
    return builder.glb({"scene": 0, "scenes": [{"nodes": [0]}], "nodes": [node],
                        "meshes": [mesh], "animations": [animation], "materials": [_MATERIAL]})
