"""The bone nodes of a file of humans, written as JSON for the whole batch at once.

Every human carries one node per exported bone: 104 for the full skeleton, 6,656 in a count=64
file. Built as dicts of tuples and then written by orjson, they took a quarter to a third of a
lod=2 crowd's encode time, a cost no level of detail shrinks. Here the numbers of all bodies are
written by one orjson call per kind (translations, rotations) and set between each body's
constant text (names, children), which is cached per body position in the file. The bytes are
those the dicts gave: orjson writes a numpy float64 as it writes a Python float.
"""

from dataclasses import dataclass, field

import numpy as np
import orjson

from service.gltf.template import Skin


@dataclass
class BodyRig:
    """What one body's rig nodes share with the same body of every other file: its holder node
    index, the bone node names and humanoid rows (with the body's prefix), the joints' node
    indices, (bone, children's node indices) for every bone with children, and the constant
    JSON text of its bone nodes (`_pieces`)."""

    holder: int
    holder_children: tuple[int]
    names: list[str]
    humanoid: list[dict]
    joints: tuple[int, ...]
    children: list[tuple[int, tuple[int, ...]]]
    pieces: dict = field(default_factory=dict, repr=False)


def body_rig(skin: Skin, prefix: str, holder: int) -> BodyRig:
    """The `BodyRig` of the body whose holder node is `holder`, cached on the skin (a file of
    n bodies reuses those of the files before it)."""
    key = (prefix, holder)
    if key not in skin.body_rigs:
        base = holder + 1  # the body's bones follow its holder node
        skin.body_rigs[key] = BodyRig(
            holder, (base + skin.root,), [prefix + name for name in skin.names],
            [{**row, "node": prefix + row["node"]} for row in skin.humanoid],
            tuple(range(base, base + len(skin.bones))),
            [(j, tuple(base + c for c in children)) for j, children in enumerate(skin.children)
             if children])
    return skin.body_rigs[key]


def skeleton_texts(rigs: list[BodyRig], translations: np.ndarray, rotated: list[int],
                   rotations: np.ndarray, posed: list[bool]) -> list[bytes]:
    """Per body, its bone nodes as comma-separated JSON objects: name, `translations` (B, n, 3)
    and, for a `posed` body, the `rotations` (B, len(rotated), 4) of the bones at positions
    `rotated`, then the children."""
    bones = translations.shape[1]
    translation_rows = _rows(translations.reshape(-1, 3))
    rotation_rows = _rows(rotations.reshape(-1, 4))
    rotated, texts = tuple(rotated), []
    turned = len(rotated)
    for i, (rig, body_posed) in enumerate(zip(rigs, posed, strict=True)):
        numbers = translation_rows[i * bones:(i + 1) * bones]
        if body_posed:
            numbers += rotation_rows[i * turned:(i + 1) * turned]
        constants, order = _pieces(rig, rotated if body_posed else ())
        text = [b""] * (len(constants) + len(order))
        text[0::2] = constants
        text[1::2] = map(numbers.__getitem__, order)
        texts.append(b"".join(text))
    return texts


def _rows(array: np.ndarray) -> list[bytes]:
    """Each row of a (N, k) float array as JSON numbers without the brackets, b"x,y,z"."""
    if not len(array):
        return []
    text = orjson.dumps(np.ascontiguousarray(array, dtype=np.float64),
                        option=orjson.OPT_SERIALIZE_NUMPY)
    return text[2:-2].split(b"],[")


def _pieces(rig: BodyRig, rotated: tuple[int, ...]) -> tuple[list[bytes], list[int]]:
    """The constant text around the numbers of the rig's bone nodes when the bones at positions
    `rotated` carry a rotation, and which number goes into each gap: translation j is number j,
    the rotation of `rotated[k]` number n + k."""
    if rotated not in rig.pieces:
        rotation_number = {j: len(rig.names) + k for k, j in enumerate(rotated)}
        children = dict(rig.children)
        constants, order, text = [], [], b""
        for j, name in enumerate(rig.names):
            text += (b"," if j else b"") + b'{"name":' + orjson.dumps(name) + b',"translation":['
            constants.append(text)
            order.append(j)
            text = b"]"
            if j in rotation_number:
                constants.append(text + b',"rotation":[')
                order.append(rotation_number[j])
            if j in children:
                text += b',"children":' + orjson.dumps(children[j])
            text += b"}"
        constants.append(text)
        rig.pieces[rotated] = constants, order
    return rig.pieces[rotated]
