"""A body's mesh primitive, plain or compressed: KHR_mesh_quantization, EXT_meshopt_compression
(quantized, then meshopt's codecs) and KHR_draco_mesh_compression (`_Primitives`)."""


import numpy as np

from service.gltf.container import (
    _ARRAY_BUFFER,
    _DRACO,
    _ELEMENT_ARRAY_BUFFER,
    _QUANTIZATION,
    _Builder,
)
from service.gltf.template import TEMPLATE_INDEX, GlbTemplate, Skin, VertexOrder, _index_array


def quantize_positions(positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) float positions -> (N, 4) uint16 (padded to 8 bytes, as attributes align to 4)
    and the (4, 4) dequantization matrix D (one scale for all axes, so normals stay normal):
    position = D @ (q, 1). 16 bits over a 2 m body: 0.03 mm steps."""
    planes = np.ascontiguousarray(positions.T)  # reducing axis 0 of (N, 3): 0.78 ms, this 0.03
    low, high = planes.min(1), planes.max(1)
    if not (low.all() and high.all()):  # a zero bound: keep the sign that axis 0's order gives
        low, high = positions.min(0), positions.max(0)
    low = low.astype(np.float64)
    extent = float((high - low).max()) or 1.0
    scale = extent / 65535.0
    quantized = np.zeros((len(positions), 4), dtype=np.uint16)
    quantized[:, :3] = np.clip(np.rint((positions - low) / scale), 0, 65535)
    dequantize = np.diag([scale, scale, scale, 1.0])
    dequantize[:3, 3] = low
    return quantized, dequantize


def quantize_normals(normals: np.ndarray) -> np.ndarray:
    """(N, 3) unit normals -> (N, 4) int8 normalized (padded to 4 bytes); 8 bits: < 0.5 degree."""
    quantized = np.zeros((len(normals), 4), dtype=np.int8)
    quantized[:, :3] = np.clip(np.rint(normals * 127.0), -127, 127)
    return quantized


def quantize_weights(weights: np.ndarray, dtype=np.uint8) -> np.ndarray:
    """(N, K) weights summing to one -> normalized unsigned integers (`dtype` uint8 or uint16)
    whose rows sum to exactly the type's maximum (largest remainders round up), as the
    validator asks of normalized weights."""
    top = np.iinfo(dtype).max
    scaled = weights.astype(np.float64) * top
    low = np.floor(scaled)
    deficit = (top - low.sum(1)).astype(np.int64)
    rank = np.argsort(np.argsort(-(scaled - low), axis=1, kind="stable"), axis=1)
    return (low + (rank < deficit[:, None])).astype(dtype)


class _Primitives:
    """Writes the mesh primitives of one file: the per-template attributes once (unless Draco,
    which stores every primitive whole), positions and normals per body."""

    def __init__(self, template: GlbTemplate, builder: _Builder, order: VertexOrder,
                 compress: str, skin: Skin | None):
        self.template, self.builder, self.order = template, builder, order
        self.compress, self.skin = compress, skin
        self.quantized = compress in ("quantize", "meshopt")
        if self.quantized:
            builder.extensions.add(_QUANTIZATION)
        if compress == "draco":
            builder.extensions.add(_DRACO)
            self.shared = None
            return
        attributes, indices = self._shared_arrays()
        self.shared = {
            "attributes": {name: builder.accessor(array, _ARRAY_BUFFER, normalized=normalized)
                           for name, array, normalized in attributes},
            "indices": builder.accessor(indices, _ELEMENT_ARRAY_BUFFER)}

    def _shared_arrays(self) -> tuple[list[tuple[str, np.ndarray, bool]], np.ndarray]:
        """The per-template attributes, as (name, contiguous array, normalized), and the
        indices, built once per template and options."""
        key = ("shared", id(self.skin), id(self.order), self.quantized)
        cache = self.template._shared
        if key not in cache:
            order, attributes = self.order, []
            if order.texcoords is not None:
                if self.quantized:
                    uv = np.rint(np.clip(order.texcoords, 0, 1) * 65535).astype(np.uint16)
                    attributes.append(("TEXCOORD_0", uv, True))
                else:
                    attributes.append(("TEXCOORD_0", order.texcoords, False))
            attributes.append((TEMPLATE_INDEX, order.template_index, False))
            if self.skin is not None:
                joints, weights = self._skin_arrays()
                for k in range(0, joints.shape[1], 4):
                    attributes.append((f"JOINTS_{k // 4}",
                                       np.ascontiguousarray(joints[:, k:k + 4]), False))
                    attributes.append((f"WEIGHTS_{k // 4}",
                                       np.ascontiguousarray(weights[:, k:k + 4]), True))
            cache[key] = attributes, _index_array(order.indices, len(order.vertex))
        return cache[key]

    def _skin_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """JOINTS and WEIGHTS per glTF vertex, built once per template and options. Weights
        are normalized unsigned integers (core glTF): 8 bits when quantized or Draco, else 16
        (steps of 1.5e-5; float32 weights took 477 kB of a 1.1 MB human, uint16 238 kB)."""
        skin, vertex = self.skin, self.order.template_vertex
        small = self.quantized or self.compress == "draco"
        key = (id(skin), id(self.order), small)
        cache = self.template._shared
        if key not in cache:
            joint_dtype = np.uint8 if len(skin.bones) <= 2**8 else np.uint16
            joints, weights = skin.joints[vertex], skin.weights[vertex]
            weights = quantize_weights(weights, np.uint8 if small else np.uint16)
            joints = np.where(weights > 0, joints, 0)
            cache[key] = joints.astype(joint_dtype), weights
        return cache[key]

    def add_all(self, positions: np.ndarray, normals: np.ndarray
                ) -> list[tuple[dict, np.ndarray | None]]:
        """The primitive of each body of (B, N, 3) glTF-axes positions and normals in the
        file's vertex order, and the dequantization matrix its positions need (None if float).
        Float positions and normals of all bodies go into one chunk each."""
        if self.compress == "draco":
            return [(self._draco(*body), None) for body in zip(positions, normals, strict=True)]
        if self.quantized:
            return [self._quantized(*body) for body in zip(positions, normals, strict=True)]
        position = self.builder.batch_accessors(positions, _ARRAY_BUFFER, bounds=True)
        normal = self.builder.batch_accessors(normals, _ARRAY_BUFFER)
        return [(self._primitive(*body), None) for body in zip(position, normal, strict=True)]

    def _primitive(self, position: int, normal: int) -> dict:
        return {"attributes": {"POSITION": position, "NORMAL": normal,
                               **self.shared["attributes"]},
                "indices": self.shared["indices"], "material": 0}

    def _quantized(self, positions: np.ndarray, normals: np.ndarray) -> tuple[dict, np.ndarray]:
        """One body's primitive of quantized positions and normals (meshopt's: octahedral),
        and the dequantization matrix of its positions."""
        builder = self.builder
        quantized, dequantize = quantize_positions(positions)
        position = builder.accessor(quantized, _ARRAY_BUFFER, bounds=True, width=3)
        if self.compress == "meshopt":  # octahedral 8-bit normals: 44 -> 30 kB a body
            import meshopt

            padded = np.zeros((len(normals), 4), dtype=np.float32)
            padded[:, :3] = normals
            octahedral = meshopt.encode_filter_oct(padded, 4, 8).view(np.int8)
            normal = builder.accessor(octahedral, _ARRAY_BUFFER, width=3, normalized=True,
                                      filter="OCTAHEDRAL")
        else:
            normal = builder.accessor(quantize_normals(normals), _ARRAY_BUFFER, width=3,
                                      normalized=True)
        return self._primitive(position, normal), dequantize

    def _draco(self, positions: np.ndarray, normals: np.ndarray) -> dict:
        """One KHR_draco_mesh_compression primitive (DracoPy: 14-bit positions, 10-bit normals,
        12-bit UVs, as gltf-transform's defaults; joints and uint8 weights and the template
        index losslessly). Draco reorders and may split vertices; the accessors take the decoded
        count, and the template index follows every vertex."""
        import DracoPy

        generic = {TEMPLATE_INDEX: self.order.template_index[:, None]}
        if self.skin is not None:
            joints, weights = self._skin_arrays()
            for k in range(0, joints.shape[1], 4):
                generic[f"JOINTS_{k // 4}"] = np.ascontiguousarray(joints[:, k:k + 4])
                generic[f"WEIGHTS_{k // 4}"] = np.ascontiguousarray(weights[:, k:k + 4])
        names = list(generic)
        data = DracoPy.encode(
            positions, self.order.indices.reshape(-1, 3).astype(np.uint32),
            quantization_bits=14, compression_level=7, normals=normals.astype(np.float64),
            normal_quantization_bits=10,
            tex_coord=None if self.order.texcoords is None else
            self.order.texcoords.astype(np.float64),
            tex_coord_quantization_bits=12,
            generic_attributes={k: generic[name] for k, name in enumerate(names)})
        decoded = DracoPy.decode(data)
        count = len(decoded.points)
        builder = self.builder
        ids, attributes = {}, {}
        kinds = {0: "POSITION", 1: "NORMAL", 3: "TEXCOORD_0"}
        for attribute in decoded.attributes:
            uid = attribute["unique_id"]
            name = kinds.get(attribute["attribute_type"]) if attribute["attribute_type"] != 4 \
                else names[uid]
            ids[name] = uid
            values = attribute["data"]
            if name == "POSITION":
                bounds = np.stack([values.min(0), values.max(0)]).astype(np.float32)
                attributes[name] = builder.plain_accessor(np.float32, count, 3, bounds=bounds)
            elif name.startswith("JOINTS_"):
                attributes[name] = builder.plain_accessor(generic[name].dtype, count, 4)
            elif name.startswith("WEIGHTS_"):
                attributes[name] = builder.plain_accessor(np.uint8, count, 4, normalized=True)
            else:
                attributes[name] = builder.plain_accessor(np.float32, count, values.shape[1])
        indices = builder.plain_accessor(np.uint16 if count < 2**16 else np.uint32,
                                         3 * len(decoded.faces), 1)
        return {"attributes": attributes, "indices": indices, "material": 0,
                "extensions": {_DRACO: {"bufferView": builder.raw_view(data),
                                        "attributes": ids}}}
