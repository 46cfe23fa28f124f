"""The part of a glTF 2.0 document that the mesh reader uses, as pydantic models.

Every field is checked for its type and range before anything is read: indices and byte counts
are non-negative integers (never booleans or floats), strides within the spec's 4-252, numbers
finite, lists bounded. Unknown fields and extensions pass through untouched (extra="allow");
the reader checks what the fields mean against the buffers' real sizes (service/meshes/gltf.py).
"""

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field

MAX_ITEMS = 65_536  # of any one kind (nodes, accessors, ...): a human has about 200 nodes
MAX_BYTES = 2**40  # any byte count or element count declared; the buffers' real sizes rule

Index = Annotated[int, Field(ge=0, lt=MAX_ITEMS)]
Bytes = Annotated[int, Field(ge=0, le=MAX_BYTES)]
Finite = Annotated[float, Field(allow_inf_nan=False)]
Items = Field(default_factory=list, max_length=MAX_ITEMS)


def Numbers(length: int):  # noqa: N802 - a type, as JSON writes it: a list of finite numbers
    return Annotated[list[Finite], Field(min_length=length, max_length=length)]


COMPONENT_TYPES = Literal[5120, 5121, 5122, 5123, 5125, 5126]
ACCESSOR_TYPES = Literal["SCALAR", "VEC2", "VEC3", "VEC4", "MAT2", "MAT3", "MAT4"]


class Part(BaseModel):
    model_config = ConfigDict(strict=True, extra="allow", frozen=True)


class Buffer(Part):
    uri: str | None = None


class BufferView(Part):
    buffer: Index = 0
    byteOffset: Bytes = 0
    byteLength: Bytes = 0
    byteStride: Annotated[int, Field(ge=4, le=252, multiple_of=4)] | None = None
    extensions: dict[str, Any] = Field(default_factory=dict)


class MeshoptView(Part):
    """EXT_meshopt_compression on a buffer view: where the compressed bytes are and what they
    decode to (count elements of byteStride bytes)."""

    buffer: Index = 0
    byteOffset: Bytes = 0
    byteLength: Bytes = 0
    byteStride: Annotated[int, Field(ge=1, le=256)]
    count: Bytes
    mode: Literal["ATTRIBUTES", "TRIANGLES", "INDICES"]
    filter: Literal["NONE", "OCTAHEDRAL", "QUATERNION", "EXPONENTIAL"] = "NONE"


class SparseIndices(Part):
    bufferView: Index
    byteOffset: Bytes = 0
    componentType: Literal[5121, 5123, 5125]


class SparseValues(Part):
    bufferView: Index
    byteOffset: Bytes = 0


class Sparse(Part):
    count: Annotated[int, Field(ge=1, le=MAX_BYTES)]
    indices: SparseIndices
    values: SparseValues


class Accessor(Part):
    bufferView: Index | None = None
    byteOffset: Bytes = 0
    componentType: COMPONENT_TYPES
    normalized: bool = False
    count: Annotated[int, Field(ge=1, le=MAX_BYTES)]
    type: ACCESSOR_TYPES
    sparse: Sparse | None = None


class DracoPrimitive(Part):
    """KHR_draco_mesh_compression on a primitive."""

    bufferView: Index
    attributes: dict[str, Annotated[int, Field(ge=0, lt=MAX_ITEMS)]] = Field(
        default_factory=dict)


class Primitive(Part):
    attributes: dict[str, Index]
    indices: Index | None = None
    mode: Literal[0, 1, 2, 3, 4, 5, 6] = 4
    extensions: dict[str, Any] = Field(default_factory=dict)


class Mesh(Part):
    primitives: list[Primitive] = Field(min_length=1, max_length=MAX_ITEMS)


class Node(Part):
    children: list[Index] = Items
    mesh: Index | None = None
    skin: Index | None = None
    matrix: Numbers(16) | None = None
    translation: Numbers(3) = [0.0, 0.0, 0.0]
    rotation: Numbers(4) = [0.0, 0.0, 0.0, 1.0]
    scale: Numbers(3) = [1.0, 1.0, 1.0]


class Skin(Part):
    joints: list[Index] = Field(min_length=1, max_length=MAX_ITEMS)
    inverseBindMatrices: Index | None = None


class Scene(Part):
    nodes: list[Index] = Items


class Document(Part):
    extensionsRequired: list[str] = Items
    buffers: list[Buffer] = Items
    bufferViews: list[BufferView] = Items
    accessors: list[Accessor] = Items
    meshes: list[Mesh] = Items
    nodes: list[Node] = Items
    skins: list[Skin] = Items
    scenes: list[Scene] = Items
    scene: Index | None = None
