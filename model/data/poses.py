"""Pose data: real motion capture retargeted onto the canonical joints of the Anny rig.

The default set, resampled to 30 fps: the 15 DeepMimic humanoid clips shipped in the pybullet
wheel, CMU subjects 01-03 (28 clips, compact ASF/AMC in `model/data/mocap/cmu`) and the packs of
../shared/mocap imported once by `model.data.packs` (retargeted, in `model/data/mocap/PACK`): see
its README for provenance, terms and the acknowledgement. Every clip is labelled with a category
(`model/data/mocap/categories.toml`); whole clips go to one split, stratified by category and
by source. BVH, ASF/AMC, exp-map text and glTF come in through `model.data.bvh`, `.asf`,
`.expmap` and `.gltf`. Every pose is stored with its left/right mirror image.
"""

import json
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch

from model.data.retarget import Retargeter, SourceSkeleton, axes_matrix, resample
from model.io import atomic_directory, fingerprint, read_toml, write_json
from model.rig import CANONICAL_JOINTS, mirror_poses
from model.rotations import axis_angle_to_quat

MOCAP = Path(__file__).parent / "mocap"  # the committed compact pose sources
CMU_COMPACT = MOCAP / "cmu"
CATEGORIES = MOCAP / "categories.toml"
CMU_ASF_MAPPING = Path(__file__).parent / "mappings" / "cmu-asf.toml"
FRAME_RATE = 30.0  # frames per second of the default set
# The packs imported once by model.data.packs, in model/data/mocap/NAME: an index and the poses
PACK_FOLDERS = ("cmu-expmap", "cmu-daz-bvh", "mesh2motion")
COMPACT_INDEX = "clips.json"
COMPACT_POSES = "poses.npz"
UNLABELLED = "other"


class Clip(NamedTuple):
    """A retargeted clip: (F, C, 4) canonical quaternions, its category and where it came from."""

    name: str
    quats: torch.Tensor
    category: str = UNLABELLED
    source: str = ""


def read_categories(path: Path | str = CATEGORIES) -> tuple[dict[str, str], list[str]]:
    """({clip: category}, the upright everyday categories) from a TOML file with a [clips] table
    and an optional `everyday` list; raise ValueError naming the file if it is malformed."""
    path = Path(path)
    data = read_toml(path, "the categories")
    clips = data.get("clips")
    if not isinstance(clips, dict) or not all(isinstance(v, str) and v for v in clips.values()):
        raise ValueError(f'{path}: needs a [clips] table of clip = "category", e.g. walk = "walk"')
    everyday = data.get("everyday", [])
    if not isinstance(everyday, list) or not all(isinstance(v, str) for v in everyday):
        raise ValueError(f"{path}: everyday must be a list of category names")
    unknown = sorted(set(everyday) - set(clips.values()))
    if unknown:
        raise ValueError(f"{path}: everyday names categories no clip has: {', '.join(unknown)}")
    return dict(clips), list(everyday)

# DeepMimic humanoid3d: joint, parent, number of values in a frame (4 = quaternion w, x, y, z;
# 1 = revolute angle about z), rest offset from the parent (from pybullet's humanoid.urdf).
DEEPMIMIC_JOINTS = [
    ("root", None, 4, (0.0, 0.0, 0.0)),
    ("chest", "root", 4, (0.0, 0.944604, 0.0)),
    ("neck", "chest", 4, (0.0, 0.895576, 0.0)),
    ("right_hip", "root", 4, (0.0, 0.0, 0.339548)),
    ("right_knee", "right_hip", 1, (0.0, -1.686184, 0.0)),
    ("right_ankle", "right_knee", 4, (0.0, -1.639480, 0.0)),
    ("right_shoulder", "chest", 4, (-0.0962, 0.974, 0.73244)),
    ("right_elbow", "right_shoulder", 1, (0.0, -1.099152, 0.0)),
    ("left_hip", "root", 4, (0.0, 0.0, -0.339548)),
    ("left_knee", "left_hip", 1, (0.0, -1.686184, 0.0)),
    ("left_ankle", "left_knee", 4, (0.0, -1.639480, 0.0)),
    ("left_shoulder", "chest", 4, (-0.0962, 0.974, -0.73244)),
    ("left_elbow", "left_shoulder", 1, (0.0, -1.099152, 0.0)),
]
# Leaf ends: the foot box centre and the wrist; the head (neck joint) keeps Anny's rest tilt.
DEEPMIMIC_TIPS = {
    "right_ankle": (0.18, -0.09, 0.0), "left_ankle": (0.18, -0.09, 0.0),
    "right_elbow": (0.0, -1.035788, 0.0), "left_elbow": (0.0, -1.035788, 0.0),
}
DEEPMIMIC_MAPPING = {
    "root": ["root"],
    "chest": ["spine05", "spine03", "spine01"],
    "neck": ["neck01"],
    "right_hip": ["upperleg01.R"], "right_knee": ["lowerleg01.R"], "right_ankle": ["foot.R"],
    "right_shoulder": ["upperarm01.R"], "right_elbow": ["lowerarm01.R"],
    "left_hip": ["upperleg01.L"], "left_knee": ["lowerleg01.L"], "left_ankle": ["foot.L"],
    "left_shoulder": ["upperarm01.L"], "left_elbow": ["lowerarm01.L"],
}
DEEPMIMIC_UP, DEEPMIMIC_FORWARD = "y", "x"  # Y-up, facing +X, right side at +Z


def deepmimic_skeleton() -> SourceSkeleton:
    names = [name for name, *_ in DEEPMIMIC_JOINTS]
    parents = [names.index(p) if p else -1 for _, p, _, _ in DEEPMIMIC_JOINTS]
    offsets = np.array([offset for *_, offset in DEEPMIMIC_JOINTS])
    tips = {name: np.array(tip) for name, tip in DEEPMIMIC_TIPS.items()}
    return SourceSkeleton(names, parents, offsets, tips)


def deepmimic_clip_paths() -> list[Path]:
    import pybullet_data

    root = Path(pybullet_data.getDataPath()) / "data" / "motions"
    return sorted(root.glob("humanoid3d_*.txt"))


def deepmimic_frame_time(path: Path) -> float:
    """Seconds per frame of a DeepMimic clip (each frame starts with its duration)."""
    frames = json.loads(Path(path).read_text())["Frames"]
    return float(np.median([frame[0] for frame in frames[:-1]] or [frames[0][0]]))


def read_deepmimic(path: Path) -> torch.Tensor:
    """A DeepMimic motion file -> (F, 13, 4) local joint quaternions (w, x, y, z)."""
    try:
        frames = np.array(json.loads(Path(path).read_text())["Frames"], dtype=np.float64)
    except (ValueError, KeyError) as error:
        raise ValueError(f"{path}: not a DeepMimic motion file ({error})") from None
    expected = 4 + sum(size for _, _, size, _ in DEEPMIMIC_JOINTS)
    if frames.ndim != 2 or frames.shape[1] != expected:
        raise ValueError(f"{path}: frames have {frames.shape[-1]} values, expected {expected}")
    column = 4  # duration and root position come first
    quats = []
    for _, _, size, _ in DEEPMIMIC_JOINTS:
        values = torch.from_numpy(frames[:, column:column + size])
        if size == 4:
            quats.append(values / values.norm(dim=1, keepdim=True))
        else:
            quats.append(axis_angle_to_quat(values * values.new_tensor([0.0, 0.0, 1.0])))
        column += size
    return torch.stack(quats, dim=1)


def clip_splits(clips: list[str], seed: int, fractions=(0.8, 0.1, 0.1),
                categories: dict[str, str] | None = None,
                sources: dict[str, str] | None = None) -> dict[str, str]:
    """Assign whole clips to train/val/test by seed (a clip's mirror goes with it), stratified by
    category: a category of three clips or more gives round(10%) of them (at least one) to the
    test split, so that every such category is evaluated on clips never trained on; then the
    val split takes round(10%) of all clips, one from each category in order of the clips it
    has left (never its last two; where that leaves the val split empty, one clip from the
    largest category, never its last). Within a category the clips are dealt by `sources`
    (clip -> source): the test split takes one clip of each source before a second of any,
    and so does the val split after it."""
    categories, sources = categories or {}, sources or {}
    rng = np.random.default_rng(seed)
    by_category: dict[str, list[str]] = {}
    for clip in sorted(clips):
        by_category.setdefault(categories.get(clip, UNLABELLED), []).append(clip)
    split, left = {}, {}
    for category in sorted(by_category):
        members = by_category[category]
        order = _deal_by_source([members[i] for i in rng.permutation(len(members))], sources)
        n_test = max(1, round(fractions[2] * len(order))) if len(order) >= 3 else 0
        split.update({clip: "test" for clip in order[:n_test]})
        several = len({sources.get(clip, "") for clip in order}) > 1
        # The val split pops from the end: with several sources, the deal continues there.
        left[category] = order[n_test:][::-1] if several else order[n_test:]
    n_val = max(1, round(fractions[1] * len(clips))) if len(clips) >= 3 else 0
    keep = 2
    while n_val > 0:
        takers = [c for c in sorted(left, key=lambda c: (-len(left[c]), c))
                  if len(left[c]) > keep]
        if not takers and keep == 2 and "val" not in split.values():
            keep, n_val = 1, 1
            continue
        if not takers:
            break
        for category in takers[:n_val]:
            split[left[category].pop()] = "val"
            n_val -= 1
    split.update({clip: "train" for members in left.values() for clip in members})
    return split


def _deal_by_source(order: list[str], sources: dict[str, str]) -> list[str]:
    """Clips in a shuffled order -> dealt round-robin over their sources (each source's clips in
    their shuffled order, sources in order of their first clip): the first clips are one of
    each source. With one source, the shuffled order itself."""
    rank, turn = {}, {}
    for clip in order:
        source = sources.get(clip, "")
        turn.setdefault(source, len(turn))
        rank[clip] = sum(1 for other in rank if sources.get(other, "") == source)
    return sorted(order, key=lambda clip: (rank[clip], turn[sources.get(clip, "")]))


def build_poses(out: Path, template: dict, seed: int = 0, clips=None, mirror: bool = True,
                frame_rate: float | None = None, everyday: list[str] | None = None) -> dict:
    """Retarget mocap clips and write the pose data set to `out` (atomically). Returns its meta.

    `template` holds the anny bone names, parents and rest bone heads (see `template_assets`).
    `clips` is a list of `Clip`s (or (name, quats) pairs, category "other"); the DeepMimic clips
    at their own rates by default (`default_clips` gives the default set). `frame_rate` and
    `everyday` (the upright everyday categories a human is drawn from) go into the meta.
    """
    started = time.time()
    if clips is None:
        labels, known_everyday = read_categories()
        everyday = known_everyday if everyday is None else everyday
        clips = [Clip(name, quats, labels.get(name, UNLABELLED), "deepmimic")
                 for name, quats in deepmimic_clips(template)]
    clips = [clip if isinstance(clip, Clip) else Clip(*clip) for clip in clips]
    if not clips:
        raise ValueError("no motion clips to build poses from")
    names = [clip.name for clip in clips]
    if len(set(names)) != len(names):
        twice = sorted({n for n in names if names.count(n) > 1})
        raise ValueError(f"clip names must be unique; used twice: {', '.join(twice)}")
    category_of = {clip.name: clip.category for clip in clips}
    category_names = sorted(set(category_of.values()))
    source_of = {clip.name: source_group(clip.source) for clip in clips}
    split_of = clip_splits(names, seed, categories=category_of, sources=source_of)
    quats, clip_names, frame_index, mirrored = [], [], [], []
    for clip in clips:
        versions = [(clip.quats, False)] + ([(mirror_poses(clip.quats), True)] if mirror else [])
        for poses, is_mirror in versions:
            quats.append(poses.numpy().astype(np.float32))
            clip_names += [clip.name] * len(poses)
            frame_index.append(np.arange(len(poses)))
            mirrored.append(np.full(len(poses), is_mirror))
    quats = np.concatenate(quats)
    clip_names = np.array(clip_names)
    category = np.array([category_names.index(category_of[c]) for c in clip_names],
                        dtype=np.int64)
    splits = {s: np.flatnonzero([split_of[c] == s for c in clip_names]) for s in
              ("train", "val", "test")}
    with atomic_directory(out) as tmp:
        np.savez(tmp / "poses.npz", quats=quats, joints=np.array(CANONICAL_JOINTS),
                 clip=clip_names, frame=np.concatenate(frame_index),
                 mirrored=np.concatenate(mirrored), category=category,
                 category_names=np.array(category_names), **splits)
        meta = {
            "kind": "poses",
            "count": len(quats),
            "seed": seed,
            "joints": CANONICAL_JOINTS,
            "clips": {clip.name: split_of[clip.name] for clip in clips},
            "clip_info": {clip.name: {"split": split_of[clip.name], "category": clip.category,
                                      "frames": len(clip.quats), "source": clip.source}
                          for clip in clips},
            "categories": category_table(clips, split_of),
            "sources": source_table(clips),
            "everyday": [c for c in (everyday or []) if c in category_names],
            "frame_rate": frame_rate,
            "splits": {name: len(index) for name, index in splits.items()},
            "mirrored": mirror,
            "fingerprint": fingerprint(quats),
            "seconds": round(time.time() - started, 1),
        }
        write_json(tmp / "meta.json", meta)
    return meta


def category_table(clips: list[Clip], split_of: dict[str, str]) -> dict[str, dict]:
    """Per category: clips and frames in all and per split (frames before mirroring)."""
    table: dict[str, dict] = {}
    for clip in clips:
        entry = table.setdefault(clip.category, {"clips": 0, "frames": 0, "splits": {
            s: {"clips": 0, "frames": 0} for s in ("train", "val", "test")}})
        for counts in (entry, entry["splits"][split_of[clip.name]]):
            counts["clips"] += 1
            counts["frames"] += len(clip.quats)
    return dict(sorted(table.items()))


def source_group(source: str) -> str:
    """The source a clip counts for in the splits and tables: "cmu:01/01_01.amc" -> "cmu"."""
    return source.split(":", 1)[0]


def source_table(clips: list[Clip]) -> dict[str, dict]:
    """Per source: clips and frames (before mirroring), in all and per category."""
    table: dict[str, dict] = {}
    for clip in clips:
        entry = table.setdefault(source_group(clip.source),
                                 {"clips": 0, "frames": 0, "categories": {}})
        counts = entry["categories"].setdefault(clip.category, {"clips": 0, "frames": 0})
        for counter in (entry, counts):
            counter["clips"] += 1
            counter["frames"] += len(clip.quats)
    return dict(sorted(table.items()))


def deepmimic_clips(template: dict) -> list[tuple[str, torch.Tensor]]:
    """The DeepMimic clips at their own frame rates: [(name, (F, C, 4) canonical quats)]."""
    return [(name, quats) for name, quats, _ in _deepmimic(template, None)]


def _deepmimic(template: dict, frame_rate: float | None):
    retarget = Retargeter(deepmimic_skeleton(), DEEPMIMIC_MAPPING,
                          axes_matrix(DEEPMIMIC_UP, DEEPMIMIC_FORWARD),
                          list(template["bone_names"]), template["bone_parents"],
                          template["template_bone_heads"])
    clips = []
    for path in deepmimic_clip_paths():
        local = read_deepmimic(path)
        if frame_rate is not None:
            local = resample(local, deepmimic_frame_time(path), frame_rate)
        clips.append((path.stem.removeprefix("humanoid3d_"), retarget(local), path.name))
    return clips


def mocap_clips(motions, mapping_path: Path | str, template: dict,
                frame_rate: float | None, labels: dict[str, str], source: str) -> list[Clip]:
    """Retarget parsed clips [(name, file, Motion)] with a mapping file, resampled to
    `frame_rate` (None keeps each clip's own), labelled by `labels` (else "other")."""
    from model.data.bvh import read_mapping, retarget_motions

    mapping = read_mapping(mapping_path)
    if frame_rate is not None:
        for _, _, motion in motions:
            motion.local_quats = resample(motion.local_quats, motion.frame_time, frame_rate)
            motion.root_positions = motion.root_positions[:0]  # not resampled; not used
            motion.frame_time = 1.0 / frame_rate
    retargeted = retarget_motions(motions, mapping, mapping_path, template)
    return [Clip(name, quats, labels.get(name, UNLABELLED), f"{source}:{file}")
            for (name, quats, _), (_, file, _) in zip(retargeted, motions, strict=True)]


def read_packs(root: Path = MOCAP) -> list[Clip]:
    """The committed packs' clips (uncategorised: `default_clips` labels them)."""
    clips = []
    for name in PACK_FOLDERS:
        folder = Path(root) / name
        try:
            index = json.loads((folder / COMPACT_INDEX).read_text())
            arrays = np.load(folder / COMPACT_POSES)
        except (OSError, ValueError) as error:
            raise FileNotFoundError(f"{folder}: not a compact pose pack ({error}); rebuild it "
                                    "with python -m model.data packs") from None
        for name, entry in index["clips"].items():
            clips.append(Clip(name, torch.from_numpy(arrays[name]), "", entry["source"]))
    return clips


def default_clips(template: dict, frame_rate: float = FRAME_RATE,
                  categories: Path | str = CATEGORIES,
                  packs: bool = True) -> tuple[list[Clip], list[str]]:
    """The default set: DeepMimic, the committed CMU clips and (`packs`) the committed packs at
    `frame_rate`, labelled; and the everyday categories."""
    from model.data.asf import read_compact

    labels, everyday = read_categories(categories)
    clips = [Clip(name, quats, labels.get(name, UNLABELLED), f"deepmimic:{file}")
             for name, quats, file in _deepmimic(template, frame_rate)]
    clips += mocap_clips(read_compact(CMU_COMPACT), CMU_ASF_MAPPING, template, frame_rate,
                         labels, "cmu")
    if packs:
        if frame_rate != FRAME_RATE:
            raise ValueError(f"the packs are kept at {FRAME_RATE:g} fps (model/data/mocap); "
                             f"rebuild them for {frame_rate:g}")
        clips += [clip._replace(category=labels.get(clip.name, UNLABELLED))
                  for clip in read_packs()]
    missing = sorted(clip.name for clip in clips if clip.name not in labels)
    if missing:
        raise ValueError(f"{categories}: no category for the clips {', '.join(missing)}")
    return clips, everyday


class PoseData:
    """A built pose data set."""

    def __init__(self, root: Path):
        root = Path(root)
        if not (root / "meta.json").exists():
            raise FileNotFoundError(f"{root}: not a pose data set (no meta.json); build it with "
                                    f"`python -m model.data poses --out {root}`")
        self.root = root
        self.meta = json.loads((root / "meta.json").read_text())
        arrays = np.load(root / "poses.npz")
        self.quats = arrays["quats"]
        self.clip = arrays["clip"]
        self.frame = arrays["frame"]
        self.mirrored = arrays["mirrored"]
        self.joints = list(arrays["joints"])
        self._splits = {s: arrays[s] for s in ("train", "val", "test")}
        # Data sets from before categories: one category for every pose.
        self.category_names = (list(arrays["category_names"]) if "category_names" in arrays
                               else [UNLABELLED])
        self.category = (arrays["category"] if "category" in arrays
                         else np.zeros(len(self.quats), dtype=np.int64))
        self.everyday = list(self.meta.get("everyday", []))
        # Each pose's source (`source_group`); "" for data sets from before sources were kept.
        clips, inverse = np.unique(self.clip, return_inverse=True)
        info = self.meta.get("clip_info", {})
        self.source = np.array([source_group(info.get(clip, {}).get("source", ""))
                                for clip in clips.tolist()], dtype=str)[inverse]

    def split(self, name: str) -> np.ndarray:
        return self._splits[name]
