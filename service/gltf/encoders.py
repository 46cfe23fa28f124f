"""The three encoders: humans (skinned meshes posed by their skeleton nodes), rest shapes, and
morph-target sequences (interpolation)."""

import numpy as np

from model import bulk, kernels
from model.rig import CANONICAL_JOINTS
from service.gltf.bind import gltf_quats, inverse_bind_matrices, limb_frames, limb_nodes, t_bind
from service.gltf.compression import _Primitives
from service.gltf.container import (
    _ARRAY_BUFFER,
    _ELEMENT_ARRAY_BUFFER,
    _LOD,
    Nodes,
    _Builder,
    _check,
    _check_count,
    _check_shape,
    _numpy,
)
from service.gltf.lod import TRIANGLE_SHARES, Lod, levels
from service.gltf.posing import (
    _footprint,
    bone_transforms,
    heading_quaternion,
    place_bodies,
    posed_footprints,
    quat_matrices,
)
from service.gltf.skeleton import body_rig, skeleton_texts
from service.gltf.template import (
    DEFAULT_OPTIONS,
    TEMPLATE_INDEX,
    GlbOptions,
    GlbTemplate,
    HumanGeometry,
    Skin,
    VertexOrder,
    _index_array,
    quats_to_gltf,
    to_gltf_axes,
)

_MATERIAL = {"name": "skin", "pbrMetallicRoughness": {
    "baseColorFactor": [0.8, 0.62, 0.52, 1.0], "metallicFactor": 0.0, "roughnessFactor": 0.7}}


SPACING_M = 0.8  # distance between neighbours of a morph-free file of rest shapes, along +X


FPS = 10.0  # keyframes per second of a morph sequence


def _stack(bodies: list[HumanGeometry], name: str, shape: tuple) -> np.ndarray:
    """One (B, ...) float array of the bodies' `name` arrays, each checked against `shape`,
    all checked finite at once."""
    if any(getattr(body, name) is None for body in bodies):
        raise ValueError("a human needs its rest bone heads")
    stacked = np.stack([_check_shape(_numpy(getattr(body, name)), shape, name)
                        for body in bodies])
    return _check(stacked, stacked.shape, name)


def _rest_vertices(template: GlbTemplate, bodies: list[HumanGeometry], order: VertexOrder
                   ) -> np.ndarray:
    """(B, N, 3) float32 glTF-axes rest vertices of the glTF vertices of `order` (seam copies
    included: the arrays a file writes), checked finite: a kernel call a body
    (`model.kernels.gltf_axes_rows`; as numpy's take, stack, check and axis swap they took a
    seventh of a lod=2 crowd's encode time), a bulk batch split over the cores."""
    shape = (template.vertex_count, 3)
    rows = order.template_vertex
    arrays = [_check_shape(_numpy(body.rest_vertices), shape, "vertices") for body in bodies]
    out = np.empty((len(bodies), len(rows), 3), np.float32)
    finite = np.empty(len(bodies), np.bool_)

    def gather(start: int, stop: int) -> None:
        for i in range(start, stop):
            finite[i] = kernels.gltf_axes_rows(arrays[i], rows, out[i])

    bulk.run(gather, len(bodies))
    if not finite.all():
        raise ValueError("vertices: NaN or infinite values")
    return out


def _level_rests(rest: np.ndarray, orders: list[VertexOrder]) -> list[np.ndarray]:
    """Per level of a file, the (B, N, 3) bodies in its vertex order, from `rest` in the first
    (finest, all of the template's vertices) level's order."""
    return [rest] + [np.take(rest, orders[0].first_copy[order.template_vertex], axis=1)
                     for order in orders[1:]]


def _poses(template: GlbTemplate, skin: Skin, bodies: list[HumanGeometry], lod: Lod,
           order: VertexOrder, bind: str = "a", at_bind: bool = False):
    """For the whole batch: glTF-axes bind vertices (B, N, 3) of the level's glTF vertices in
    `order`, bind heads (B, J, 3), per-exported-bone quaternions (B, bones, 4) from the bind
    pose, and the posed bodies' footprints (B, 4) and lowest y (B,) over those vertices. The
    bind pose is the rest (`a`) or the T-pose (`t`, `service.gltf.bind.t_bind`); `at_bind`
    shows the bodies in it, whatever their poses.

    The bones' transforms are computed for the batch at once, the footprints body by body
    (`posed_footprints`)."""
    rest = _rest_vertices(template, bodies, order)
    heads = to_gltf_axes(_stack(bodies, "bone_heads", (template.bone_count, 3))).astype(np.float64)
    quats = np.zeros((len(bodies), len(skin.bones), 4))
    quats[..., 3] = 1.0
    with_pose = [i for i, body in enumerate(bodies) if body.pose_quats is not None]
    if with_pose:
        poses = _stack([bodies[i] for i in with_pose], "pose_quats", (len(CANONICAL_JOINTS), 4))
        quats[np.ix_(with_pose, skin.canonical)] = quats_to_gltf(poses)
    rotations = quat_matrices(quats[:, skin.canonical].reshape(-1, 4)).reshape(
        len(bodies), -1, 3, 3)
    weights = lod.skin_matrix(skin, order)
    if bind == "t":
        rest, heads, rotations = t_bind(template, weights, rest, heads, rotations)
        quats[:, skin.canonical] = gltf_quats(rotations)
    if at_bind:
        rotations = np.broadcast_to(np.eye(3), rotations.shape)
        quats[:] = (0.0, 0.0, 0.0, 1.0)
    footprints, lowest = posed_footprints(weights, rest,
                                          bone_transforms(template, heads, rotations))
    return rest, heads, quats, footprints, lowest


def encode_humans(template: GlbTemplate, bodies: list[HumanGeometry],
                  options: GlbOptions = DEFAULT_OPTIONS) -> bytes:
    """The GLB of `human_document`."""
    builder, gltf = human_document(template, bodies, options)
    return builder.glb(gltf)


def human_document(template: GlbTemplate, bodies: list[HumanGeometry],
                   options: GlbOptions = DEFAULT_OPTIONS, at_bind: bool = False
                   ) -> tuple[_Builder, dict]:
    """Posed, rigged humans in one scene (the builder holding their data, and the glTF JSON),
    each standing on y = 0, placed by their posed footprints (`options.layout`) so that no two
    come closer than 5 cm.

    Each human is two scene root nodes: its skinned mesh (extras on it) and a `human_i_rig`
    node holding the root of its own skeleton and the body's place (so Blender makes one
    armature per body). With several bodies, node names get an `h{i}_` prefix. The per-template
    arrays (indices, UVs, template index, joints, weights) are shared by all humans of the file.
    Rest vertices, bone heads and rotations are converted for all bodies at once, the vertices
    in the glTF vertex order of the file (seam copies included), so that their positions and
    normals go into it as they are, each kind one chunk for all bodies; the rest vertices,
    footprints and normals are kernels that walk the bodies one by one, a bulk batch split
    over the cores (`model.bulk`). With `lod=all`, each level of a human is a mesh node of its
    own skin over the same skeleton, linked by MSFT_lod (`_link_levels`).
    """
    _check_count(bodies)
    skin = template.skin(options.influences, options.skeleton)
    lods = levels(template, options.lod)
    orders = [lod.vertex_order(template, options.compress) for lod in lods]
    rest, heads, quats, footprints, lowest = _poses(template, skin, bodies, lods[0], orders[0],
                                                    options.bind, at_bind)
    offsets, headings = place_bodies(footprints, options.layout, _seeds(bodies))
    placements = _tuples(np.stack([offsets[:, 0], -lowest, offsets[:, 1]], axis=1))
    # the skeletons' numbers for the whole batch at once (their nodes: service.gltf.skeleton)
    bone_heads = heads[:, skin.bones]
    frames = None
    if options.bone_axes == "limb":
        frames = limb_frames(bone_heads, skin.parents, skin.children)
        translations, quats = limb_nodes(frames, bone_heads, quats, skin.parents)
        rotated = list(range(len(skin.bones)))
    else:
        translations = bone_heads - bone_heads[:, np.maximum(skin.parents, 0)]
        translations[:, skin.root] = bone_heads[:, skin.root]
        rotated = skin.canonical.tolist()
    inverse_binds = inverse_bind_matrices(bone_heads, frames)  # (B, bones, 4, 4)
    always_rotated = options.bind != "a" or options.bone_axes != "world"
    builder = _Builder(meshopt=options.compress == "meshopt")
    writers = [_Primitives(template, builder, order, options.compress, skin) for order in orders]
    # lods[0] is level 0 when a file holds several: the others are its subsets
    primitives = [writer.add_all(level_rest, lod.normals(level_rest, order))
                  for lod, order, writer, level_rest in zip(
                      lods, orders, writers, _level_rests(rest, orders), strict=True)]
    # float positions' bind matrices, for the batch at once, shared by a body's levels
    # (quantized ones: a body's level by level, `inverse_binds @ dequantize`)
    float_binds = (None if writers[0].quantized
                   else builder.batch_accessors(_columns(inverse_binds)))
    body_nodes = 1 + len(skin.bones) + len(lods)  # its holder, bones and a mesh node a level
    rigs = [body_rig(skin, f"h{i}_" if len(bodies) > 1 else "", i * body_nodes)
            for i in range(len(bodies))]
    bone_texts = skeleton_texts(rigs, translations, rotated, quats[:, rotated],
                                [always_rotated or body.pose_quats is not None for body in bodies])
    nodes, meshes, skins, scene = Nodes(), [], [], []
    for i, (body, rig, bone_text) in enumerate(zip(bodies, rigs, bone_texts, strict=True)):
        # a T-bound mesh is no rest body: the mesh reader fits it as posed (its skin's extras)
        body_skin = rig.skin(skin.root, skin.fit, options.bind)
        holder = {"name": f"human_{i}_rig", "translation": placements[i],
                  "children": rig.holder_children}
        if headings[i]:
            holder["rotation"] = heading_quaternion(headings[i])
        nodes.append(holder)
        nodes.extend_text(bone_text, rig.names)
        level_nodes = []
        for lod, level_primitives in zip(lods, primitives, strict=True):
            primitive, dequantize = level_primitives[i]
            skins.append({**body_skin, "inverseBindMatrices": float_binds[i] if dequantize is None
                          else builder.accessor(_columns(inverse_binds[i] @ dequantize))})
            name = _level_name(f"human_{i}", lod, len(lods))
            meshes.append(_mesh(name, primitive, lod, options))
            nodes.append({"name": name, "mesh": len(meshes) - 1, "skin": len(skins) - 1,
                          "extras": body.extras})
            level_nodes.append(len(nodes) - 1)
        _link_levels(nodes, level_nodes, builder)
        scene += [rig.holder, level_nodes[0]]
    return builder, {"scene": 0, "scenes": [{"nodes": scene}], "nodes": nodes,
                     "meshes": meshes, "skins": skins, "materials": [_MATERIAL]}


def _level_name(name: str, lod: Lod, count: int) -> str:
    """A mesh's name: `name`, with a `_lod{k}` suffix for the coarser levels of a file of all."""
    return name if count == 1 or lod.level == 0 else f"{name}_lod{lod.level}"


def _mesh(name: str, primitive: dict, lod: Lod, options: GlbOptions) -> dict:
    """A mesh of one primitive; with a `lod` option, its extras name its level."""
    mesh = {"name": name, "primitives": [primitive]}
    if options.lod != 0:
        mesh["extras"] = {"lod": lod.level, "triangles": lod.triangle_count}
    return mesh


def _link_levels(nodes: list[dict], level_nodes: list[int], builder: _Builder) -> None:
    """MSFT_lod on the finest level's node (the one in the scene), naming the coarser ones,
    which stay out of the scene: loaders without the extension show the finest."""
    if len(level_nodes) > 1:
        nodes[level_nodes[0]]["extensions"] = {_LOD: {"ids": level_nodes[1:]}}
        builder.optional_extensions.add(_LOD)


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


def _columns(inverse_binds: np.ndarray) -> np.ndarray:
    """(..., bones, 4, 4) inverse bind matrices -> (..., bones, 16) float32 column-major, as a
    skin stores them. A body of quantized positions needs its own after their dequantization
    (`inverse_binds @ dequantize`: the skin applies it)."""
    return np.swapaxes(inverse_binds, -1, -2).reshape(*inverse_binds.shape[:-2], 16).astype(
        np.float32)


def encode_shapes(template: GlbTemplate, bodies: list[HumanGeometry],
                  options: GlbOptions = DEFAULT_OPTIONS) -> bytes:
    """Rest-pose bodies (no skin), each on y = 0 through its node's translation, placed by
    their footprints as humans are; the mesh keeps the rest vertices in glTF axes. With
    `lod=all`, each level of a body is a node of its own, linked as humans' are."""
    _check_count(bodies)
    lods = levels(template, options.lod)
    orders = [lod.vertex_order(template, options.compress) for lod in lods]
    rests = _rest_vertices(template, bodies, orders[0])
    footprints, lowest = zip(*map(_footprint, rests), strict=True)
    offsets, headings = place_bodies(np.stack(footprints), options.layout, _seeds(bodies))
    builder = _Builder(meshopt=options.compress == "meshopt")
    writers = [_Primitives(template, builder, order, options.compress, None) for order in orders]
    primitives = [writer.add_all(level_rest, lod.normals(level_rest, order))
                  for lod, order, writer, level_rest in zip(
                      lods, orders, writers, _level_rests(rests, orders), strict=True)]
    nodes, meshes, scene = [], [], []
    for i, (body, low, (x_offset, z_offset), heading) in enumerate(zip(
            bodies, lowest, offsets, headings, strict=True)):
        level_nodes = []
        for lod, level_primitives in zip(lods, primitives, strict=True):
            primitive, dequantize = level_primitives[i]
            name = _level_name(f"shape_{i}", lod, len(lods))
            meshes.append(_mesh(name, primitive, lod, options))
            nodes.append(_shape_node(name, len(meshes) - 1, body.extras,
                                     [float(x_offset), -float(low), float(z_offset)], heading,
                                     dequantize))
            level_nodes.append(len(nodes) - 1)
        _link_levels(nodes, level_nodes, builder)
        scene.append(level_nodes[0])
    return builder.glb({"scene": 0, "scenes": [{"nodes": scene}],
                        "nodes": nodes, "meshes": meshes, "materials": [_MATERIAL]})


def _shape_node(name: str, mesh: int, extras: dict, translation: list[float], heading: float,
                dequantize: np.ndarray | None) -> dict:
    """A rest shape's node: its place, heading and, for quantized positions, the dequantizing
    shift and scale."""
    node = {"name": name, "mesh": mesh, "extras": extras, "translation": translation}
    if heading:
        node["rotation"] = heading_quaternion(heading)
    if dequantize is not None:  # T R S: the dequantizing shift turns with the body
        node["translation"] = (np.array(node["translation"])
                               + _turn_about_y(heading) @ dequantize[:3, 3]).tolist()
        node["scale"] = [float(dequantize[0, 0])] * 3
    return node


def encode_morph_sequence(template: GlbTemplate, frames, extras: dict | None = None,
                          fps: float = FPS, lod: int = 0) -> bytes:
    """A sequence of (S, V, 3) bodies (Anny axes, rest or posed) as one mesh with morph targets.

    Each frame is put on the ground. The base mesh is frame 0 and target k - 1 holds the
    displacement (POSITION and NORMAL) of frame k; a LINEAR animation of the node's weights
    plays the frames at `fps` (keyframe k: weight 1 on frame k's target, 0 elsewhere; keyframe 0
    all zero), so that between keyframes the body blends linearly from one frame to the next.
    `lod` 0 to 3 is the level of detail of the mesh.
    """
    if lod not in (0, *TRIANGLE_SHARES):
        raise ValueError(f"a morph sequence has one level of detail, 0 to 3, got {lod!r}")
    (level,) = levels(template, lod)
    frames = _numpy(frames)
    if frames.ndim != 3 or len(frames) < 2:
        raise ValueError(f"frames: expected (S >= 2, V, 3), got shape {list(frames.shape)}")
    order = level.order
    frames = to_gltf_axes(np.take(_check(frames, (len(frames), template.vertex_count, 3),
                                         "vertices"), order.template_vertex, axis=1))
    frames[..., 1] -= frames[..., 1].min(axis=1, keepdims=True)
    normals = level.normals(frames, order)
    builder = _Builder()
    attributes = {"POSITION": builder.accessor(frames[0], _ARRAY_BUFFER, bounds=True),
                  "NORMAL": builder.accessor(normals[0], _ARRAY_BUFFER)}
    if order.texcoords is not None:
        attributes["TEXCOORD_0"] = builder.accessor(order.texcoords, _ARRAY_BUFFER)
    attributes[TEMPLATE_INDEX] = builder.accessor(order.template_index, _ARRAY_BUFFER)
    targets = [{"POSITION": builder.accessor(frames[k] - frames[0], _ARRAY_BUFFER, bounds=True),
                "NORMAL": builder.accessor(normals[k] - normals[0], _ARRAY_BUFFER)}
               for k in range(1, len(frames))]
    names = [f"frame_{k}" for k in range(1, len(frames))]
    times = (np.arange(len(frames)) / fps).astype(np.float32)
    weights = np.eye(len(frames), len(targets), k=-1, dtype=np.float32).reshape(-1)
    sampler = {"input": builder.accessor(times, bounds=True), "output": builder.accessor(weights),
               "interpolation": "LINEAR"}
    indices = _index_array(order.indices, len(order.vertex))
    mesh = {"name": "sequence", "weights": [0.0] * len(targets), "extras": {"targetNames": names},
            "primitives": [{"attributes": attributes, "targets": targets, "material": 0,
                            "indices": builder.accessor(indices, _ELEMENT_ARRAY_BUFFER)}]}
    if lod:
        mesh["extras"].update({"lod": lod, "triangles": level.triangle_count})
    animation = {"name": "sequence", "samplers": [sampler],
                 "channels": [{"sampler": 0, "target": {"node": 0, "path": "weights"}}]}
    node = {"name": "sequence", "mesh": 0, "extras": {**(extras or {}), "fps": fps}}
    return builder.glb({"scene": 0, "scenes": [{"nodes": [0]}], "nodes": [node],
                        "meshes": [mesh], "animations": [animation], "materials": [_MATERIAL]})
