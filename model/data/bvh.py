"""BVH motion capture: a small parser, joint-name mapping files, and retargeting onto Anny.

A BVH file has a HIERARCHY (joints with rest OFFSETs and CHANNELS, leaf ends as `End Site`) and a
MOTION block (`Frames:`, `Frame Time:`, one line of channel values per frame). A joint's local
rotation is the product of its rotation channels in the order listed (intrinsic Euler angles in
degrees: channels `Zrotation Xrotation Yrotation` give Rz @ Rx @ Ry). Where the rest frames are
world-aligned, zero channels give the pose the offsets draw; where they are not (game-engine
exports: the joint orientations folded into the channels, every offset along its own local axis),
the mapping names a reference frame and the pose it shows, and the importer refuses such a file
without one. A mapping file (TOML, see docs/bvh.md and mappings/cmu.toml) names the source axes
and sends source joints to canonical Anny joints.
"""

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from model.data.retarget import (
    Motion,
    Reference,
    Retargeter,
    RetargetError,
    SourceSkeleton,
    axes_matrix,
    check_rest,
)
from model.io import read_text, read_toml
from model.rotations import euler_to_quat

CHANNELS = ("Xposition", "Yposition", "Zposition", "Xrotation", "Yrotation", "Zrotation")
CHANNEL_OF = {name.lower(): name for name in CHANNELS}
ZERO_LENGTH = 1e-6  # offsets shorter than this (in source units) give no bone direction


class BvhError(ValueError):
    pass


BvhMotion = Motion  # a parsed BVH file


@dataclass
class Mapping:
    """A joint-name mapping file: source axes and source joint -> chain of canonical joints."""

    up: str
    forward: str
    joints: dict[str, list[str]]
    scale: float = 1.0  # metres per source unit; rotations do not use it
    reference: Reference | None = None  # a frame showing a known pose (any rest convention)
    frame_rate: float | None = None  # frames per second where the format does not say (AMC)


@dataclass
class _Joint:
    name: str
    parent: int
    offset: np.ndarray
    channels: list[str] = field(default_factory=list)
    end_site: np.ndarray | None = None


class _Tokens:
    """Whitespace-separated tokens of the HIERARCHY block, each with its line number."""

    def __init__(self, path: Path, lines: list[str], start: int, stop: int):
        self.path = path
        self.items = [(token, number + 1) for number in range(start, stop)
                      for token in lines[number].split()]
        self.position = 0
        self.last_line = stop + 1  # the MOTION line

    def error(self, message: str, line: int | None = None) -> BvhError:
        line = line if line is not None else self.line()
        return BvhError(f"{self.path}, line {line}: {message}")

    def line(self) -> int:
        if self.position < len(self.items):
            return self.items[self.position][1]
        return self.last_line

    def peek(self) -> str | None:
        return self.items[self.position][0] if self.position < len(self.items) else None

    def next(self, what: str) -> str:
        if self.position >= len(self.items):
            raise self.error(f"unexpected end of HIERARCHY, expected {what} (unbalanced braces?)")
        token = self.items[self.position][0]
        self.position += 1
        return token

    def expect(self, word: str) -> None:
        line = self.line()
        token = self.next(repr(word))
        if token.upper() != word.upper():  # keywords in any case, as some exporters write them
            raise self.error(f"expected {word!r}, found {token!r}", line)

    def number(self, what: str) -> float:
        line = self.line()
        token = self.next(what)
        try:
            return float(token)
        except ValueError:
            raise self.error(f"expected a number for {what}, found {token!r}", line) from None


def read_bvh(path: Path | str) -> BvhMotion:
    """Parse a BVH file; raise BvhError naming the file (and line) if it is malformed."""
    path = Path(path)
    lines = read_text(path, BvhError).splitlines()
    starts = {line.strip().upper(): number for number, line in reversed(list(enumerate(lines)))}
    if "HIERARCHY" not in starts:
        raise BvhError(f"{path}: not a BVH file (no HIERARCHY line)")
    if "MOTION" not in starts:
        raise BvhError(f"{path}: no MOTION line after the HIERARCHY")
    hierarchy, motion = starts["HIERARCHY"], starts["MOTION"]
    if motion < hierarchy:
        raise BvhError(f"{path}, line {motion + 1}: MOTION comes before HIERARCHY")
    joints = _parse_hierarchy(_Tokens(path, lines, hierarchy + 1, motion))
    frames, frame_time = _parse_motion(path, lines, motion, sum(len(j.channels) for j in joints))
    local_quats, root_positions = _channel_values(joints, frames)
    return BvhMotion(_skeleton(joints), local_quats, frame_time, root_positions)


def _parse_hierarchy(tokens: _Tokens) -> list[_Joint]:
    tokens.expect("ROOT")
    joints: list[_Joint] = []
    _parse_joint(tokens, joints, parent=-1)
    if tokens.peek() is not None:
        raise tokens.error(f"unexpected {tokens.peek()!r} after the ROOT joint's closing '}}' "
                           "(unbalanced braces, or a second ROOT, which is not supported)")
    return joints


def _parse_joint(tokens: _Tokens, joints: list[_Joint], parent: int) -> None:
    """Parse `name { OFFSET ... CHANNELS ... children }` (the ROOT/JOINT keyword is consumed)."""
    line = tokens.line()
    name = tokens.next("a joint name")
    if name == "{":
        raise tokens.error("joint without a name", line)
    if any(joint.name == name for joint in joints):
        raise tokens.error(f"joint name {name!r} is used twice", line)
    tokens.expect("{")
    joint = _Joint(name, parent, _offset(tokens))
    index = len(joints)
    joints.append(joint)
    if (tokens.peek() or "").upper() == "CHANNELS":
        joint.channels = _channels(tokens)
    while (token := tokens.peek()) != "}":
        if token is None:
            raise tokens.error(f"joint {name!r} has no closing '}}' (unbalanced braces)")
        line = tokens.line()
        tokens.next("JOINT, End Site or }")
        if token.upper() == "JOINT":
            _parse_joint(tokens, joints, parent=index)
        elif token.upper() == "END":
            tokens.expect("Site")
            tokens.expect("{")
            end = _offset(tokens)
            tokens.expect("}")
            joint.end_site = end if joint.end_site is None else joint.end_site
        else:
            raise tokens.error(f"expected JOINT, End Site or '}}' in joint {name!r}, "
                               f"found {token!r}", line)
    tokens.next("'}'")


def _offset(tokens: _Tokens) -> np.ndarray:
    tokens.expect("OFFSET")
    return np.array([tokens.number("OFFSET") for _ in range(3)])


def _channels(tokens: _Tokens) -> list[str]:
    tokens.expect("CHANNELS")
    line = tokens.line()
    count = tokens.next("the channel count")
    if not count.isdigit():
        raise tokens.error(f"expected a channel count after CHANNELS, found {count!r}", line)
    names = []
    for _ in range(int(count)):
        line = tokens.line()
        token = tokens.next("a channel name")
        name = CHANNEL_OF.get(token.lower())
        if name is None:
            raise tokens.error(f"unknown channel {token!r} (CHANNELS {count}); channels are "
                               f"{', '.join(CHANNELS)}", line)
        if name in names:
            raise tokens.error(f"channel {name} is listed twice", line)
        names.append(name)
    return names


def _parse_motion(path: Path, lines: list[str], motion: int,
                  channel_count: int) -> tuple[np.ndarray, float]:
    """The (F, channel_count) frame values and the frame time of the MOTION block."""
    frames_line = _next_line(lines, motion)
    time_line = _next_line(lines, frames_line)
    count = _header_value(path, lines, frames_line, "Frames:")
    if not count.isdigit():
        raise BvhError(f"{path}, line {frames_line + 1}: 'Frames:' needs a whole number, "
                       f"found {count!r}")
    if int(count) == 0:
        raise BvhError(f"{path}, line {frames_line + 1}: the file has no frames")
    frame_time = _header_value(path, lines, time_line, "Frame Time:")
    try:
        seconds = float(frame_time)
    except ValueError:
        seconds = -1.0
    if not seconds > 0:
        raise BvhError(f"{path}, line {time_line + 1}: 'Frame Time:' needs a positive number "
                       f"of seconds, found {frame_time!r}")
    rows = [(number + 1, line.split()) for number, line in enumerate(lines)
            if number > time_line and line.strip()]
    if len(rows) != int(count):
        raise BvhError(f"{path}: 'Frames: {count}' but the file has {len(rows)} frame lines")
    wrong = [(number, len(values)) for number, values in rows if len(values) != channel_count]
    if wrong:
        number, found = wrong[0]
        raise BvhError(f"{path}, line {number}: {found} values in a frame, expected "
                       f"{channel_count} (one per channel of the HIERARCHY)")
    try:
        values = np.array([values for _, values in rows], dtype=np.float64)
    except ValueError:
        number, token = _first_non_number(rows)
        raise BvhError(f"{path}, line {number}: {token!r} is not a number") from None
    if not np.isfinite(values).all():
        number = rows[int(np.flatnonzero(~np.isfinite(values).all(axis=1))[0])][0]
        raise BvhError(f"{path}, line {number}: a frame value is not finite")
    return values.reshape(len(rows), channel_count), seconds


def _next_line(lines: list[str], number: int) -> int:
    """The number of the next non-blank line after `number` (len(lines) if none)."""
    number += 1
    while number < len(lines) and not lines[number].strip():
        number += 1
    return number


def _header_value(path: Path, lines: list[str], number: int, label: str) -> str:
    line = lines[number].strip() if number < len(lines) else ""
    if not line.lower().startswith(label.lower()):
        raise BvhError(f"{path}, line {number + 1}: expected {label!r} after MOTION, "
                       f"found {line[:40]!r}")
    return line[len(label):].strip()


def _first_non_number(rows: list[tuple[int, list[str]]]) -> tuple[int, str]:
    for number, values in rows:  # only on the error path, to name the culprit
        for token in values:
            try:
                float(token)
            except ValueError:
                return number, token
    return rows[0][0], ""


def _channel_values(joints: list[_Joint],
                    frames: np.ndarray) -> tuple[torch.Tensor, np.ndarray]:
    """(F, J, 4) local quaternions from the rotation channels; (F, 3) root positions."""
    values = torch.from_numpy(frames)
    identity = values.new_tensor([1.0, 0.0, 0.0, 0.0]).expand(len(frames), 4)
    quats, column = [], 0
    root_positions = np.zeros((len(frames), 3))
    for j, joint in enumerate(joints):
        columns = {name: column + k for k, name in enumerate(joint.channels)}
        column += len(joint.channels)
        rotations = [name for name in joint.channels if name.endswith("rotation")]
        if rotations:
            order = "".join(name[0] for name in rotations)  # intrinsic, e.g. "ZXY"
            angles = values[:, [columns[name] for name in rotations]]
            quats.append(euler_to_quat(order, angles))
        else:
            quats.append(identity)
        if j == 0:
            for axis, name in enumerate(("Xposition", "Yposition", "Zposition")):
                if name in columns:
                    root_positions[:, axis] = frames[:, columns[name]]
    return torch.stack(quats, dim=1), root_positions


def _skeleton(joints: list[_Joint]) -> SourceSkeleton:
    names = [joint.name for joint in joints]
    parents = [joint.parent for joint in joints]
    offsets = np.stack([joint.offset for joint in joints])
    return SourceSkeleton(names, parents, offsets, _tips(joints))


def _tips(joints: list[_Joint]) -> dict[str, np.ndarray]:
    """Rest bone ends for joints whose children give no direction.

    A leaf's end is its End Site. A joint whose children all sit on it (zero offsets, as CMU's
    hand, whose finger and thumb joints start at the wrist) ends where its subtree first leaves
    it, searched breadth-first in file order: without this the retargeter would keep Anny's rest
    direction for such a bone.
    """
    children = {j: [c for c, joint in enumerate(joints) if joint.parent == j]
                for j in range(len(joints))}
    tips = {}
    for j, joint in enumerate(joints):
        if any(np.linalg.norm(joints[c].offset) > ZERO_LENGTH for c in children[j]):
            continue
        frontier = [(j, np.zeros(3))]
        while frontier and joint.name not in tips:
            ends = []
            for k, start in frontier:
                if joints[k].end_site is not None:
                    ends.append(start + joints[k].end_site)
                ends += [start + joints[c].offset for c in children[k]]
            ahead = [end for end in ends if np.linalg.norm(end) > ZERO_LENGTH]
            if ahead:
                tips[joint.name] = ahead[0]
            frontier = [(c, start + joints[c].offset) for k, start in frontier
                        for c in children[k]]
    return tips


def read_mapping(path: Path | str) -> Mapping:
    """Read a TOML joint-name mapping; raise ValueError naming the file if it is malformed."""
    path = Path(path)
    data = read_toml(path, "the mapping file", "TOML mapping file")
    axes, joints = data.get("axes"), data.get("joints")
    if not isinstance(axes, dict) or not all(isinstance(axes.get(k), str)
                                             for k in ("up", "forward")):
        raise ValueError(f"{path}: needs an [axes] table with up and forward, "
                         'e.g. up = "y" and forward = "z"')
    if not isinstance(joints, dict) or not joints:
        raise ValueError(f"{path}: needs a [joints] table sending source joints to canonical "
                         'joints, e.g. Hips = "root"')
    chains = {}
    for source, target in joints.items():
        chain = [target] if isinstance(target, str) else target
        if not isinstance(chain, list) or not chain or not all(isinstance(t, str) for t in chain):
            raise ValueError(f"{path}: joint {source!r} must map to a canonical joint name or a "
                             f"non-empty list of them, not {target!r}")
        chains[source] = chain
    scale, frame_rate = data.get("scale", 1.0), data.get("frame_rate")
    for key, value in (("scale", scale), ("frame_rate", frame_rate)):
        if value is not None and (isinstance(value, bool) or not isinstance(value, (int, float))
                                  or not value > 0):
            raise ValueError(f"{path}: {key} must be a positive number, not {value!r}")
    reference = data.get("reference")
    if reference is not None:
        if not isinstance(reference, dict) or set(reference) - {"pose", "frame", "clip"}:
            raise ValueError(f"{path}: [reference] takes pose, frame and clip, e.g. "
                             '[reference] frame = 0, pose = "t-pose"')
        try:
            reference = Reference(**reference)
        except (RetargetError, TypeError) as error:
            raise ValueError(f"{path}: [reference]: {error}") from None
    return Mapping(axes["up"], axes["forward"], chains, float(scale), reference,
                   None if frame_rate is None else float(frame_rate))


def bvh_paths(path: Path | str) -> list[Path]:
    """A BVH file, or the .bvh files under a folder (recursively, sorted)."""
    path = Path(path)
    if path.is_file():
        return [path]
    if not path.is_dir():
        raise FileNotFoundError(f"{path}: no such BVH file or folder")
    paths = sorted(p for p in path.rglob("*") if p.suffix.lower() == ".bvh" and p.is_file())
    if not paths:
        raise FileNotFoundError(f"{path}: no .bvh files in this folder")
    stems: dict[str, Path] = {}
    for p in paths:
        if p.stem in stems:
            raise ValueError(f"{p} and {stems[p.stem]}: two clips named {p.stem!r}; clip names "
                             "(file stems) must be unique")
        stems[p.stem] = p
    return paths


def bvh_clips(path: Path | str, mapping_path: Path | str,
              template: dict) -> list[tuple[str, torch.Tensor]]:
    """Retarget BVH clips: a file or a folder of them -> [(file stem, (F, 20, 4) quats)]."""
    motions = [(bvh.stem, bvh, read_bvh(bvh)) for bvh in bvh_paths(path)]
    return [(name, quats) for name, quats, _ in
            retarget_motions(motions, read_mapping(mapping_path), mapping_path, template)]


def retarget_motions(motions: list[tuple[str, Path, Motion]], mapping: Mapping,
                     mapping_path: Path | str,
                     template: dict) -> list[tuple[str, torch.Tensor, float]]:
    """[(clip name, file, motion)] -> [(clip name, (F, 20, 4) canonical quats, frame time)].

    Without a [reference], every skeleton's zero pose must be a rest pose (`check_rest`); with
    one, each clip's corrections come from its reference frame (or the named clip's)."""
    try:
        axes = axes_matrix(mapping.up, mapping.forward)
    except RetargetError as error:
        raise RetargetError(f"{mapping_path}: {error}") from None
    up = np.linalg.inv(axes) @ np.array([0.0, 0.0, 1.0])  # the up axis in source axes
    reference = mapping.reference
    shared = None
    if reference is not None and reference.clip is not None:
        found = [motion for name, _, motion in motions if name == reference.clip]
        if not found:
            raise RetargetError(f"{mapping_path}: [reference] clip {reference.clip!r} is not "
                                f"among the clips ({', '.join(n for n, _, _ in motions)})")
        shared = found[0]
    clips = []
    for name, file, motion in motions:
        try:
            source = shared if shared is not None else motion
            reference_quats = None
            if reference is not None:
                if shared is not None and shared.skeleton.names != motion.skeleton.names:
                    raise RetargetError(f"the reference clip {reference.clip!r} has another "
                                        "skeleton (joint names differ)")
                if reference.frame >= len(source.local_quats):
                    raise RetargetError(f"[reference] frame {reference.frame} is past the end "
                                        f"of the clip ({len(source.local_quats)} frames)")
                reference_quats = source.local_quats[reference.frame]
            retarget = Retargeter(motion.skeleton, mapping.joints, axes,
                                  list(template["bone_names"]), template["bone_parents"],
                                  template["template_bone_heads"],
                                  reference=reference,
                                  reference_quats=reference_quats)
            if reference is None:
                check_rest(motion.skeleton, mapping.joints, up)
        except RetargetError as error:
            raise RetargetError(f"{mapping_path} (for {file}): {error}") from None
        clips.append((name, retarget(motion.local_quats), motion.frame_time))
    return clips
