"""ASF/AMC motion capture (the CMU database's native format): parser and conversion to a `Motion`.

An ASF file is the skeleton: `:units` (`length` is the factor the lengths were multiplied by, CMU
writes 0.45 for inches, `angle` deg or rad), `:root` (`order` of the root's values in the AMC,
`axis` the order of its `orientation` angles), `:bonedata` (per bone: `direction` in world axes,
`length`, `axis ax ay az ORDER` the orientation of its local frame, `dof` the rotations it has, in
the order the AMC lists them) and `:hierarchy` (parent, then children, one line each). An AMC file
is the motion: a frame number, then one line per bone, `name value ...` in its `dof` order.

Rest frames are world-aligned in world terms: a bone with axis frame C and motion rotation M turns
its world rotation by C M C^-1 relative to its parent. Both C and M are Euler angles applied in the
order written (`axis ... XYZ` and `dof rx ry rz` turn about x first): C = Rz Ry Rx, extrinsic XYZ.
Converted to a `Motion`, a bone is a joint at its start (its parent's end) whose rotation turns its
own segment (`direction * length`); the root is a joint of no length at the root position.
"""

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from model.data.retarget import Motion, SourceSkeleton
from model.io import read_text
from model.rotations import euler_to_quat, quat_conj, quat_mul

ROTATIONS = ("rx", "ry", "rz")
TRANSLATIONS = ("tx", "ty", "tz")
DOFS = ROTATIONS + TRANSLATIONS + ("l",)
INCH = 0.0254  # metres


class AsfError(ValueError):
    pass


@dataclass
class Bone:
    name: str
    direction: np.ndarray  # (3,) unit vector, world axes at rest
    length: float  # in file units
    axis: np.ndarray = field(default_factory=lambda: np.zeros(3))  # degrees or radians
    axis_order: str = "XYZ"
    dofs: list[str] = field(default_factory=list)


@dataclass
class AsfSkeleton:
    """A parsed ASF file. Bones are listed parents first (the root is not a bone)."""

    path: Path
    bones: list[Bone]
    parents: list[int]  # index into bones, -1 for a child of the root
    root_order: list[str]  # e.g. ["tx", "ty", "tz", "rx", "ry", "rz"]
    root_axis: str  # the order of the root orientation's angles
    root_orientation: np.ndarray
    length_unit: float  # the `:units length` factor
    degrees: bool

    @property
    def metres_per_unit(self) -> float:
        """CMU lengths are inches times `length`: metres per file unit is 0.0254 / length."""
        return INCH / self.length_unit

    @property
    def names(self) -> list[str]:
        return [bone.name for bone in self.bones]


def _error(path: Path, line: int | None, message: str) -> AsfError:
    return AsfError(f"{path}, line {line}: {message}" if line else f"{path}: {message}")


def _numbers(path: Path, number: int, tokens: list[str], count: int, what: str) -> np.ndarray:
    try:
        values = np.array([float(t) for t in tokens[:count]])
    except ValueError:
        raise _error(path, number, f"{what} needs {count} numbers, found {' '.join(tokens)!r}") \
            from None
    if len(values) != count or not np.isfinite(values).all():
        raise _error(path, number, f"{what} needs {count} finite numbers, found "
                     f"{' '.join(tokens)!r}")
    return values


def read_asf(path: Path | str) -> AsfSkeleton:
    """Parse an ASF skeleton; raise AsfError naming the file (and line) if it is malformed."""
    path = Path(path)
    lines = read_text(path, AsfError).splitlines()
    section, bones, bone, links = None, [], None, []
    units = {"length": 1.0, "angle": "deg"}
    root = {"order": ["tx", "ty", "tz", "rx", "ry", "rz"], "axis": "XYZ",
            "orientation": np.zeros(3)}
    for number, raw in enumerate(lines, 1):
        tokens = raw.split("#")[0].split()
        if not tokens:
            continue
        key = tokens[0].lower()
        if key.startswith(":"):
            section = key
            if section in (":version", ":name"):
                section = None
            continue
        if section == ":units" and len(tokens) >= 2:
            units[key] = tokens[1]
        elif section == ":root":
            if key == "order":
                root["order"] = [t.lower() for t in tokens[1:]]
            elif key == "axis":
                root["axis"] = tokens[1].upper() if len(tokens) > 1 else ""
            elif key == "orientation":
                root["orientation"] = _numbers(path, number, tokens[1:], 3, "orientation")
        elif section == ":bonedata":
            if key == "begin":
                if bone is not None:
                    raise _error(path, number, "'begin' inside a bone (missing 'end')")
                bone = {"line": number}
            elif key == "end":
                if bone is None:
                    raise _error(path, number, "'end' without 'begin'")
                bones.append(_bone(path, bone))
                bone = None
            elif bone is None:
                raise _error(path, number, f"{tokens[0]!r} outside a begin ... end bone")
            elif key in ("name", "direction", "length", "axis", "dof"):
                bone[key] = (number, tokens[1:])
        elif section == ":hierarchy" and key not in ("begin", "end"):
            links.append((number, tokens))
    if bone is not None:
        raise _error(path, bone["line"], "bone without 'end'")
    if not bones:
        raise _error(path, None, "no bones (no :bonedata section with begin ... end)")
    try:
        length_unit = float(units["length"])
    except ValueError:
        length_unit = -1.0
    if not length_unit > 0:
        raise _error(path, None, f":units length must be a positive number, not "
                     f"{units['length']!r}")
    angle = str(units["angle"]).lower()
    if angle not in ("deg", "rad"):
        raise _error(path, None, f":units angle must be deg or rad, not {units['angle']!r}")
    order = root["order"]
    if sorted(d for d in order if d in ROTATIONS) != list(ROTATIONS) or \
            not set(order) <= set(DOFS):
        raise _error(path, None, f":root order must list tx ty tz rx ry rz, not {order!r}")
    _check_axis(path, None, root["axis"], ":root axis")
    return _ordered(path, bones, links, order, root, length_unit, angle == "deg")


def _check_axis(path: Path, number: int | None, order: str, what: str) -> None:
    if sorted(order) != ["X", "Y", "Z"]:
        raise _error(path, number, f"{what} order must be a permutation of XYZ, not {order!r}")


def _bone(path: Path, fields: dict) -> Bone:
    start = fields["line"]
    for key in ("name", "direction", "length"):
        if key not in fields:
            raise _error(path, start, f"bone without {key!r}")
    name = fields["name"][1][0] if fields["name"][1] else ""
    if not name:
        raise _error(path, fields["name"][0], "bone without a name")
    direction = _numbers(path, *fields["direction"], 3, "direction")
    length = _numbers(path, *fields["length"], 1, "length")[0]
    if length < 0:
        raise _error(path, fields["length"][0], f"bone {name!r} has a negative length")
    norm = np.linalg.norm(direction)
    direction = direction / norm if norm > 0 else direction
    axis, axis_order = np.zeros(3), "XYZ"
    if "axis" in fields:
        number, tokens = fields["axis"]
        axis = _numbers(path, number, tokens, 3, "axis")
        axis_order = tokens[3].upper() if len(tokens) > 3 else "XYZ"
        _check_axis(path, number, axis_order, f"bone {name!r} axis")
    dofs = []
    if "dof" in fields:
        number, tokens = fields["dof"]
        dofs = [t.lower() for t in tokens]
        unknown = [t for t in dofs if t not in DOFS]
        if unknown or len(set(dofs)) != len(dofs):
            raise _error(path, number, f"bone {name!r}: dof must list distinct tokens of "
                         f"{' '.join(DOFS)}, not {' '.join(tokens)!r}")
    return Bone(name, direction, float(length), axis, axis_order, dofs)


def _ordered(path, bones, links, order, root, length_unit, degrees) -> AsfSkeleton:
    """Bones parents first by the :hierarchy (breadth-first from the root)."""
    by_name = {bone.name: bone for bone in bones}
    if len(by_name) != len(bones):
        raise _error(path, None, "two bones have the same name")
    children: dict[str, list[str]] = {}
    parent_of: dict[str, str] = {}
    for number, tokens in links:
        parent, kids = tokens[0], tokens[1:]
        for name in [parent] + kids:
            if name != "root" and name not in by_name:
                raise _error(path, number, f":hierarchy names {name!r}, which is not a bone")
        for kid in kids:
            if kid in parent_of:
                raise _error(path, number, f"bone {kid!r} has two parents in the :hierarchy")
            parent_of[kid] = parent
        children.setdefault(parent, []).extend(kids)
    ordered, queue = [], list(children.get("root", []))
    while queue:
        name = queue.pop(0)
        ordered.append(name)
        queue += children.get(name, [])
    missing = [bone.name for bone in bones if bone.name not in ordered]
    if missing:
        raise _error(path, None, f"bones not reached from the root in the :hierarchy: "
                     f"{', '.join(missing)}")
    index = {name: i for i, name in enumerate(ordered)}
    parents = [index[parent_of[name]] if parent_of[name] != "root" else -1 for name in ordered]
    return AsfSkeleton(path, [by_name[n] for n in ordered], parents, order, root["axis"],
                       root["orientation"], length_unit, degrees)


def read_amc(path: Path | str, skeleton: AsfSkeleton) -> dict[str, np.ndarray]:
    """Parse an AMC motion for `skeleton`: {"root": (F, 6), bone: (F, len(dof))} in file order.

    CMU files list every bone in the same order in every frame; such a file is read as one array
    (about 20 times faster than line by line); other files, line by line."""
    path = Path(path)
    text = read_text(path, AsfError)
    lines = text.splitlines()
    degrees = skeleton.degrees
    start = 0
    for number, line in enumerate(lines):
        stripped = line.strip()
        if not stripped or stripped.startswith("#"):
            continue
        if stripped.startswith(":"):
            degrees = {":DEGREES": True, ":RADIANS": False}.get(stripped.upper(), degrees)
            continue
        start = number
        break
    else:
        raise _error(path, None, "no frames")
    sizes = {"root": len(skeleton.root_order)} | {b.name: len(b.dofs) for b in skeleton.bones}
    values = _amc_block(lines, start, sizes) or _amc_lines(path, lines, start, sizes)
    missing = [name for name, size in sizes.items() if size and name not in values]
    if missing:
        raise _error(path, None, f"no values for {', '.join(missing)}")
    if not degrees:
        values = {name: np.degrees(v) if name != "root" else v for name, v in values.items()}
        root = values["root"].copy()
        rotation = [i for i, d in enumerate(skeleton.root_order) if d in ROTATIONS]
        root[:, rotation] = np.degrees(root[:, rotation])
        values["root"] = root
    return values


def _amc_block(lines: list[str], start: int, sizes: dict[str, int]) -> dict | None:
    """The fast path: every frame has the first frame's layout. None where it does not."""
    tokens = " ".join(lines[start:]).split()
    if not tokens or not tokens[0].isdigit():
        return None
    layout, position = [], 1
    while position < len(tokens) and not tokens[position].isdigit():
        name = tokens[position]
        if name not in sizes:
            return None
        layout.append(name)
        position += 1 + sizes[name]
    per_frame = position
    if len(tokens) % per_frame:
        return None
    table = np.array(tokens, dtype=object).reshape(-1, per_frame)
    columns, column = {}, 1
    for name in layout:
        if not (table[:, column] == name).all():
            return None
        columns[name] = list(range(column + 1, column + 1 + sizes[name]))
        column += 1 + sizes[name]
    try:
        numbers = table[:, [c for cs in columns.values() for c in cs]].astype(np.float64)
        frames = table[:, 0].astype(np.int64)
    except ValueError:
        return None
    if not np.isfinite(numbers).all() or not (np.diff(frames) == 1).all():
        return None
    values, offset = {}, 0
    for name, cs in columns.items():
        values[name] = numbers[:, offset:offset + len(cs)]
        offset += len(cs)
    return values


def _amc_lines(path: Path, lines: list[str], start: int, sizes: dict[str, int]) -> dict:
    frames: list[dict[str, np.ndarray]] = []
    for number, line in enumerate(lines[start:], start + 1):
        tokens = line.split()
        if not tokens:
            continue
        if len(tokens) == 1 and tokens[0].isdigit():
            if int(tokens[0]) != len(frames) + 1:
                raise _error(path, number, f"frame {tokens[0]} after frame {len(frames)}")
            frames.append({})
            continue
        if not frames:
            raise _error(path, number, f"{tokens[0]!r} before the first frame number")
        name = tokens[0]
        if name not in sizes:
            raise _error(path, number, f"{name!r} is not a bone of the skeleton")
        if len(tokens) - 1 != sizes[name]:
            raise _error(path, number, f"{name} has {len(tokens) - 1} values, its dof lists "
                         f"{sizes[name]}")
        frames[-1][name] = _numbers(path, number, tokens[1:], sizes[name], name)
    if not frames:
        raise _error(path, None, "no frames")
    for index, frame in enumerate(frames, 1):
        if set(frame) != set(frames[0]):
            raise _error(path, None, f"frame {index} lists other bones than frame 1")
    return {name: np.stack([frame[name] for frame in frames]) for name in frames[0]}


def _euler(order: str, angles: torch.Tensor) -> torch.Tensor:
    """Rotations applied in the order written (`XYZ`: about x first): extrinsic Euler angles,
    `angles[..., k]` about axis `order[k]`."""
    return euler_to_quat(order.lower(), angles)


def _axis_frame(order: str, angles: np.ndarray, scale: float) -> torch.Tensor:
    """An ASF `axis ax ay az ORDER` (or the root's orientation): the angles are given x, y, z
    whatever the order they are applied in."""
    xyz = torch.as_tensor(np.asarray(angles, dtype=np.float64) * scale)
    return _euler(order, xyz[["XYZ".index(axis) for axis in order.upper()]])


def asf_motion(skeleton: AsfSkeleton, values: dict[str, np.ndarray],
               frame_time: float) -> Motion:
    """A parsed ASF skeleton and its AMC values -> a Motion with world-aligned rest frames.

    Joint 0 is the root; joint i + 1 is bone i, placed at its parent's end."""
    frames = len(values["root"])
    for name, array in values.items():
        if len(array) != frames:
            raise AsfError(f"{skeleton.path}: {name} has {len(array)} frames, the root {frames}")
    scale = 1.0 if skeleton.degrees else float(np.degrees(1.0))
    root = torch.from_numpy(np.asarray(values["root"], dtype=np.float64))
    order = skeleton.root_order
    rotation = [d for d in order if d in ROTATIONS]
    root_m = _euler("".join(d[1] for d in rotation), root[:, [order.index(d) for d in rotation]])
    root_c = _axis_frame(skeleton.root_axis, skeleton.root_orientation, scale)
    root_c = root_c.expand(frames, 4)
    quats = [quat_mul(quat_mul(root_c, root_m), quat_conj(root_c))]
    identity = torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=torch.float64).expand(frames, 4)
    for bone in skeleton.bones:
        rotations = [d for d in bone.dofs if d in ROTATIONS]
        if rotations:
            angles = torch.from_numpy(np.asarray(values[bone.name], dtype=np.float64))
            angles = angles[:, [bone.dofs.index(d) for d in rotations]]
            motion = _euler("".join(d[1] for d in rotations), angles)
        else:
            motion = identity
        c = _axis_frame(bone.axis_order, bone.axis, scale)
        c = c.expand(frames, 4)
        quats.append(quat_mul(quat_mul(c, motion), quat_conj(c)))
    names = ["root"] + skeleton.names
    parents = [-1] + [p + 1 for p in skeleton.parents]  # a child of the root: joint 0
    segments = [bone.direction * bone.length for bone in skeleton.bones]
    offsets = np.stack([np.zeros(3)] + [np.zeros(3) if p < 0 else segments[p]
                                         for p in skeleton.parents])
    tips = {bone.name: segments[i] for i, bone in enumerate(skeleton.bones)}
    positions = np.zeros((frames, 3))
    for axis, token in enumerate(TRANSLATIONS):
        if token in order:
            positions[:, axis] = values["root"][:, order.index(token)]
    return Motion(SourceSkeleton(names, parents, offsets, tips), torch.stack(quats, dim=1),
                  frame_time, positions)


def read_asf_amc(asf: Path | str, amc: Path | str, frame_rate: float) -> Motion:
    """One clip: its skeleton file, its motion file and the frame rate (AMC does not store it)."""
    skeleton = read_asf(asf)
    return asf_motion(skeleton, read_amc(amc, skeleton), 1.0 / frame_rate)


def amc_paths(path: Path | str) -> list[tuple[Path, Path]]:
    """(ASF, AMC) pairs under a folder (or of one AMC file): each AMC takes the ASF of its folder,
    the one whose stem starts its name where there are several (CMU: 01/01.asf, 01/01_02.amc)."""
    path = Path(path)
    amcs = [path] if path.is_file() else sorted(
        p for p in path.rglob("*") if p.suffix.lower() == ".amc" and p.is_file())
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such AMC file or folder")
    if not amcs:
        raise FileNotFoundError(f"{path}: no .amc files in this folder")
    pairs, stems = [], {}
    for amc in amcs:
        candidates = sorted(p for p in amc.parent.iterdir() if p.suffix.lower() == ".asf")
        if len(candidates) > 1:
            candidates = [p for p in candidates if amc.stem.startswith(p.stem)]
        if len(candidates) != 1:
            raise FileNotFoundError(f"{amc}: no single .asf skeleton beside it "
                                    f"(found {len(candidates)}; CMU: NN/NN.asf for NN/NN_MM.amc)")
        if amc.stem in stems:
            raise ValueError(f"{amc} and {stems[amc.stem]}: two clips named {amc.stem!r}")
        stems[amc.stem] = amc
        pairs.append((candidates[0], amc))
    return pairs


# --- the compact form: AMC values at a lower frame rate, the skeletons beside them ----------

COMPACT_INDEX = "clips.json"
COMPACT_VALUES = "motion.npz"


def write_compact(source: Path | str, out: Path | str, source_rate: float, frame_rate: float,
                  provenance: str = "") -> dict:
    """Keep every k-th frame (k = source_rate / frame_rate, a whole number: Euler angles are not
    interpolated) of the AMC clips under `source` as float32, with copies of their ASF files.
    Written atomically; returns the index."""
    from model.io import atomic_directory, fingerprint, write_json

    step = source_rate / frame_rate
    if abs(step - round(step)) > 1e-9 or round(step) < 1:
        raise ValueError(f"the source rate {source_rate:g} must be a whole multiple of "
                         f"{frame_rate:g} fps (AMC Euler angles are not interpolated)")
    step = round(step)
    source = Path(source)
    arrays, clips, skeletons = {}, {}, {}
    for asf, amc in amc_paths(source):
        skeleton = read_asf(asf)
        values = read_amc(amc, skeleton)
        skeletons[asf.name] = asf
        frames = len(values["root"])
        for bone, array in values.items():
            arrays[f"{amc.stem}.{bone}"] = array[::step].astype(np.float32)
        clips[amc.stem] = {"skeleton": asf.name, "frames": len(range(0, frames, step)),
                           "source": str(amc.relative_to(source)) if source.is_dir() else amc.name,
                           "source_frames": frames}
    index = {"frame_rate": frame_rate, "source_frame_rate": source_rate, "clips": clips,
             "provenance": provenance,
             "fingerprint": fingerprint(*[arrays[k] for k in sorted(arrays)])}
    with atomic_directory(Path(out)) as tmp:
        for name, asf in skeletons.items():
            (tmp / name).write_bytes(asf.read_bytes())
        np.savez_compressed(tmp / COMPACT_VALUES, **arrays)
        write_json(tmp / COMPACT_INDEX, index)
    return index


def read_compact(root: Path | str) -> list[tuple[str, Path, Motion]]:
    """[(clip name, source path, Motion)] of a compact set written by `write_compact`."""
    import json

    root = Path(root)
    try:
        index = json.loads((root / COMPACT_INDEX).read_text())
        arrays = np.load(root / COMPACT_VALUES)
    except (OSError, ValueError) as error:
        raise FileNotFoundError(f"{root}: not a compact ASF/AMC set ({error})") from None
    skeletons: dict[str, AsfSkeleton] = {}
    motions = []
    for clip, entry in index["clips"].items():
        name = entry["skeleton"]
        if name not in skeletons:
            skeletons[name] = read_asf(root / name)
        skeleton = skeletons[name]
        bones = ["root"] + [b.name for b in skeleton.bones if b.dofs]
        values = {bone: arrays[f"{clip}.{bone}"].astype(np.float64) for bone in bones}
        motions.append((clip, root / entry["source"],
                        asf_motion(skeleton, values, 1.0 / index["frame_rate"])))
    return motions


def read_mapping_rate(mapping_path: Path | str) -> float:
    """The `frame_rate` of a mapping file for AMC clips (the format does not store one)."""
    from model.data.bvh import read_mapping

    rate = read_mapping(mapping_path).frame_rate
    if rate is None:
        raise ValueError(f"{mapping_path}: AMC files do not store a frame rate; add "
                         "frame_rate = 120 (CMU's) or your capture's to the mapping")
    return rate
