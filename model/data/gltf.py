"""glTF animations (pack `mesh2motion`): skinned joints keyed per clip, read with pygltflib.

A glTF skin's joints are nodes; a clip (an `animation`) keys some of their translation, rotation
and scale at times in seconds. The nodes' own transforms are the skin's rest pose (for Blender
exports, the armature's edit pose: mesh2motion's is a T-pose, Y-up, facing +Z). Joint frames are
not world-aligned (Blender bones lie along their local +Y), so each clip is re-expressed on
world-aligned frames with the rest pose as its zero pose: a joint's local rotation L becomes
W0_parent L W0^-1 and its offset W0_parent t (W0: rest world rotations), the form BVH files with
world-aligned rest frames have; `mappings/mesh2motion-*.toml` then map the joints. Only
rotations are used (root translation is not, scale is 1 in these files). Keys are sampled at the
clip's own rate, 1 / the smallest key interval (24 fps here), LINEAR keys slerped, STEP keys held.
"""

from pathlib import Path

import numpy as np
import torch

from model.data.bvh import _Joint, _skeleton
from model.data.retarget import Motion
from model.rotations import (
    axis_angle_to_quat,
    quat_conj,
    quat_mul,
    quat_to_axis_angle,
    quat_to_matrix,
    xyzw_to_wxyz,
)

LEAF_LENGTH = 0.1  # metres along a leaf bone's local +Y (Blender's bone axis) for its tip
COMPONENTS = {5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16, 5125: np.uint32,
              5126: np.float32}
WIDTH = {"SCALAR": 1, "VEC3": 3, "VEC4": 4}


class GltfError(ValueError):
    pass


def _accessor(document, data: bytes, index: int) -> np.ndarray:
    """An accessor's values as float64 (normalised integers scaled to [-1, 1] or [0, 1])."""
    accessor = document.accessors[index]
    view = document.bufferViews[accessor.bufferView]
    dtype = np.dtype(COMPONENTS[accessor.componentType])
    width = WIDTH[accessor.type]
    start = (view.byteOffset or 0) + (accessor.byteOffset or 0)
    stride = view.byteStride or dtype.itemsize * width
    raw = np.frombuffer(data, dtype=np.uint8, count=stride * (accessor.count - 1)
                        + dtype.itemsize * width, offset=start)
    rows = np.lib.stride_tricks.sliding_window_view(raw, dtype.itemsize * width)[::stride]
    values = np.ascontiguousarray(rows).view(dtype).reshape(accessor.count, width)
    values = values.astype(np.float64)
    if accessor.normalized and dtype != np.float32:
        values = np.maximum(values / np.iinfo(dtype).max, -1.0)
    return values


class GltfAnimations:
    """A glTF file's skin and its clips."""

    def __init__(self, path: Path | str):
        import pygltflib

        self.path = Path(path)
        try:
            self.document = pygltflib.GLTF2().load(str(self.path))
        except Exception as error:  # noqa: BLE001 (pygltflib raises many kinds on a bad file)
            raise GltfError(f"{self.path}: not a readable glTF file ({error})") from None
        if self.document is None or not self.document.skins:
            raise GltfError(f"{self.path}: no skin (a skinned mesh's joints) in the file")
        self.blob = self.document.binary_blob()  # pygltflib copies it on every call
        nodes = self.document.nodes
        parent_of = {c: i for i, node in enumerate(nodes) for c in (node.children or [])}
        joints = set(self.document.skins[0].joints)
        order: list[int] = []

        def visit(i: int) -> None:  # parents first
            if i in order:
                return
            if parent_of.get(i) in joints:
                visit(parent_of[i])
            order.append(i)

        for i in sorted(joints):
            visit(i)
        self.nodes = order
        self.names = [nodes[i].name or f"node{i}" for i in order]
        self.parents = [order.index(parent_of[i]) if parent_of.get(i) in joints else -1
                        for i in order]
        self.rest_quats = torch.tensor([xyzw_to_wxyz_list(nodes[i].rotation) for i in order],
                                       dtype=torch.float64)
        self.rest_offsets = np.array([nodes[i].translation or [0.0, 0.0, 0.0] for i in order],
                                     dtype=np.float64)
        # Nodes above the skin (Blender's Z-up to Y-up turn): folded into the top joints.
        self.above = []
        for i in order:
            turn = torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=torch.float64)
            p = parent_of.get(i)
            while p is not None and p not in joints:
                turn = quat_mul(torch.tensor(xyzw_to_wxyz_list(nodes[p].rotation),
                                             dtype=torch.float64), turn)
                p = parent_of.get(p)
            self.above.append(turn)
        self.clips = [animation.name or f"animation{k}"
                      for k, animation in enumerate(self.document.animations)]

    def keyframes(self, name: str) -> tuple[torch.Tensor, float]:
        """(F, J, 4) local joint quaternions of clip `name` at its key rate, and the frame time."""
        if name not in self.clips:
            raise GltfError(f"{self.path}: no animation {name!r}; it has {', '.join(self.clips)}")
        animation = self.document.animations[self.clips.index(name)]
        tracks = {}
        for channel in animation.channels:
            if channel.target.path != "rotation" or channel.target.node not in self.nodes:
                continue
            sampler = animation.samplers[channel.sampler]
            times = _accessor(self.document, self.blob, sampler.input)[:, 0]
            values = _accessor(self.document, self.blob, sampler.output)
            if sampler.interpolation == "CUBICSPLINE":  # in-tangent, value, out-tangent
                values = values[1::3]
            tracks[self.nodes.index(channel.target.node)] = (times, values, sampler.interpolation)
        if not tracks:
            raise GltfError(f"{self.path}: animation {name!r} keys no joint rotation")
        steps = np.concatenate([np.diff(t) for t, _, _ in tracks.values()])
        steps = steps[steps > 1e-6]
        rate = 1.0 / float(np.min(steps)) if len(steps) else 24.0
        frame_time = 1.0 / (round(rate) if abs(rate - round(rate)) < 0.01 else rate)
        start = min(float(t[0]) for t, _, _ in tracks.values())
        end = max(float(t[-1]) for t, _, _ in tracks.values())
        count = round((end - start) / frame_time) + 1
        local = self.rest_quats.expand(count, -1, -1).clone()
        for j, (times, values, interpolation) in tracks.items():
            track = xyzw_to_wxyz(torch.from_numpy(values))
            track = track / track.norm(dim=-1, keepdim=True)
            local[:, j] = _sample(track, times - start, np.arange(count) * frame_time,
                                  interpolation == "STEP")
        return local, frame_time

    def motion(self, name: str) -> Motion:
        """Clip `name` on world-aligned joint frames, its zero pose the skin's rest pose."""
        local, frame_time = self.keyframes(name)
        above = torch.stack(self.above)  # (J, 4)
        rest_world = [None] * len(self.names)
        for j, p in enumerate(self.parents):
            rest_world[j] = quat_mul(rest_world[p] if p >= 0 else above[j], self.rest_quats[j])
        rest_world = torch.stack(rest_world)
        parent_world = torch.stack([rest_world[p] if p >= 0 else above[j]
                                    for j, p in enumerate(self.parents)])
        aligned = quat_mul(quat_mul(parent_world.expand_as(local), local),
                           quat_conj(rest_world).expand_as(local))
        turn = quat_to_matrix(parent_world).numpy()
        joints = []
        for j, (joint_name, p) in enumerate(zip(self.names, self.parents, strict=True)):
            joints.append(_Joint(joint_name, p, turn[j] @ self.rest_offsets[j]))
        rest = quat_to_matrix(rest_world).numpy()
        for j, joint in enumerate(joints):
            if j not in self.parents:  # a leaf: along its local +Y
                joint.end_site = rest[j] @ np.array([0.0, LEAF_LENGTH, 0.0])
        return Motion(_skeleton(joints), aligned, frame_time, np.zeros((len(local), 3)))


def _sample(keys: torch.Tensor, times: np.ndarray, at: np.ndarray, step: bool) -> torch.Tensor:
    """(K, 4) keyed quaternions at `times` -> (N, 4) at times `at`: held before the first key and
    after the last, slerped between keys (held where `step`)."""
    below = np.clip(np.searchsorted(times, at + 1e-6, side="right") - 1, 0, len(times) - 1)
    above = np.minimum(below + 1, len(times) - 1)
    span = np.maximum(times[above] - times[below], 1e-9)
    fraction = np.clip((at - times[below]) / span, 0.0, 1.0)
    if step:
        fraction[:] = 0.0
    p, q = keys[below], keys[above]
    q = torch.where((p * q).sum(-1, keepdim=True) < 0, -q, q)  # the shorter arc
    turn = quat_to_axis_angle(quat_mul(quat_conj(p), q))
    return quat_mul(p, axis_angle_to_quat(turn * torch.from_numpy(fraction)[:, None]))


def xyzw_to_wxyz_list(rotation) -> list[float]:
    x, y, z, w = rotation or (0.0, 0.0, 0.0, 1.0)
    return [w, x, y, z]
