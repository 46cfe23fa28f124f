"""The bone nodes of a file of humans, written as JSON text for the whole batch at once.

Every human carries one node per exported bone: 104 for the full skeleton, 6,656 in a count=64
file, a cost no level of detail shrinks. Built as dicts of tuples and written by orjson, they
took a quarter to a third of a lod=2 crowd's encode time; as orjson's text of the batch's
numbers split and set between each body's constant text, a sixth. Here a kernel fills each
body's constant text (names, children; cached per body position in the file) with its numbers
in fixed decimals (`model.kernels.json_template`), the bodies split over the cores: a count=64
file's skeletons in 0.5-0.7 ms against 1.7-2.3.
"""

from dataclasses import dataclass, field

import numpy as np
import orjson

from model import bulk, kernels
from service.gltf.template import Skin

# Bone translations (m) and rotations (unit quaternions) are written to 1e-8 (kernels.
# JSON_DECIMALS): finer than the float32 engines keep them in (6e-8 at 1 m), in half the text of
# float64's shortest form.
LARGEST = 1e9  # a number's whole part takes at most 9 digits
NUMBER_LENGTH = 1 + 9 + 1 + kernels.JSON_DECIMALS + 1  # sign, whole part, point, fraction, comma


@dataclass
class BodyRig:
    """What one body's rig nodes share with the same body of every other file: its holder node
    index, the bone node names and humanoid rows (with the body's prefix), the joints' node
    indices, (bone, children's node indices) for every bone with children, and the constant
    JSON text of its bone nodes (`_template`)."""

    holder: int
    holder_children: tuple[int]
    names: list[str]
    humanoid: list[dict]
    joints: tuple[int, ...]
    children: list[tuple[int, tuple[int, ...]]]
    templates: dict = field(default_factory=dict, repr=False)
    skins: dict = field(default_factory=dict, repr=False)

    def skin(self, root: int, fit: str, bind: str) -> dict:
        """The body's skin but for its bind matrices, its JSON written once (`orjson.Fragment`:
        a count=64 file's skins were a third of its JSON text): joints, skeleton root, and
        extras naming the humanoid bones, how the weights were fitted (`fit`) and a T `bind`."""
        key = (root, fit, bind)
        if key not in self.skins:
            extras = {"humanoid_bones": self.humanoid, "weights": fit,
                      **({"bind": "t"} if bind == "t" else {})}
            self.skins[key] = {"joints": orjson.Fragment(orjson.dumps(self.joints)),
                               "skeleton": self.joints[root],
                               "extras": orjson.Fragment(orjson.dumps(extras))}
        return self.skins[key]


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
    `rotated`, then the children; the numbers in `kernels.JSON_DECIMALS`
    fixed decimals."""
    bones, rotated = translations.shape[1], tuple(rotated)
    rows = np.zeros((len(rigs), bones + len(rotated), 4))
    rows[:, :bones, :3] = translations
    rows[:, bones:] = rotations
    if not np.abs(rows).max(initial=0.0) < LARGEST:
        raise ValueError(f"bone translations and rotations must lie below {LARGEST:g}")
    templates = [_template(rig, rotated if body_posed else ())
                 for rig, body_posed in zip(rigs, posed, strict=True)]
    starts = np.cumsum([0] + [template.longest for template in templates])
    out, ends = np.empty(starts[-1], np.uint8), np.empty(len(templates), np.int64)

    def fill(first: int, stop: int) -> None:
        for i in range(first, stop):
            template = templates[i]
            ends[i] = kernels.json_template(template.text, template.ends, template.gaps,
                                            template.widths, rows[i], out, starts[i])

    bulk.run(fill, len(templates))  # the kernel runs without the GIL
    return [out[start:end].tobytes() for start, end in zip(starts[:-1], ends, strict=True)]


@dataclass
class _Template:
    """A body's bone nodes as constant text with gaps for numbers (`model.kernels.
    json_template`): the pieces' `text` and `ends`, after piece k the first `widths[k]` numbers
    of the body's row `gaps[k]`; `longest` bounds the filled text."""

    text: np.ndarray
    ends: np.ndarray
    gaps: np.ndarray
    widths: np.ndarray
    longest: int


def _template(rig: BodyRig, rotated: tuple[int, ...]) -> _Template:
    """The `_Template` of the rig's bone nodes when the bones at positions `rotated` carry a
    rotation: translation j is row j of the body's numbers, the rotation of `rotated[k]` row
    n + k (n bones)."""
    if rotated not in rig.templates:
        rotation_row = {j: len(rig.names) + k for k, j in enumerate(rotated)}
        children = dict(rig.children)
        pieces, gaps, widths, text = [], [], [], b""
        for j, name in enumerate(rig.names):
            pieces.append(text + (b"," if j else b"") + b'{"name":' + orjson.dumps(name)
                          + b',"translation":[')
            gaps.append(j)
            widths.append(3)
            text = b"]"
            if j in rotation_row:
                pieces.append(text + b',"rotation":[')
                gaps.append(rotation_row[j])
                widths.append(4)
            if j in children:
                text += b',"children":' + orjson.dumps(children[j])
            text += b"}"
        pieces.append(text)
        joined = b"".join(pieces)
        rig.templates[rotated] = _Template(
            np.frombuffer(joined, np.uint8), np.cumsum([len(piece) for piece in pieces]),
            np.array(gaps, np.int64), np.array(widths, np.int64),
            len(joined) + sum(widths) * NUMBER_LENGTH)
    return rig.templates[rotated]
