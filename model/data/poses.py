"""Pose data: real motion capture retargeted onto the canonical joints of the Anny rig.

The default source is the 15 DeepMimic humanoid clips shipped in the pybullet wheel; BVH files
come in through `model.data.bvh`. Every pose is stored with its left/right mirror image.
"""

import json
import time
from pathlib import Path

import numpy as np
import torch

from model.data.io import atomic_directory, fingerprint, write_json
from model.data.retarget import Retargeter, SourceSkeleton, axes_matrix
from model.rig import CANONICAL_JOINTS, mirror_poses
from model.rotations import axis_angle_to_quat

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


def clip_splits(clips: list[str], seed: int, fractions=(0.8, 0.1, 0.1)) -> dict[str, str]:
    """Assign whole clips to train/val/test by seed (a clip's mirror goes with it)."""
    order = [clips[i] for i in np.random.default_rng(seed).permutation(len(clips))]
    n_test = max(1, round(fractions[2] * len(clips))) if len(clips) >= 3 else 0
    n_val = max(1, round(fractions[1] * len(clips))) if len(clips) >= 3 else 0
    split = {clip: "test" for clip in order[:n_test]}
    split.update({clip: "val" for clip in order[n_test:n_test + n_val]})
    split.update({clip: "train" for clip in order[n_test + n_val:]})
    return split


def build_poses(out: Path, template: dict, seed: int = 0, clips=None, mirror: bool = True) -> dict:
    """Retarget mocap clips and write the pose data set to `out` (atomically). Returns its meta.

    `template` holds the anny bone names, parents and rest bone heads (see `template_assets`).
    `clips` is a list of (name, canonical quats (F, C, 4)); the DeepMimic clips by default.
    """
    started = time.time()
    if clips is None:
        clips = deepmimic_clips(template)
    if not clips:
        raise ValueError("no motion clips to build poses from")
    split_of = clip_splits([name for name, _ in clips], seed)
    quats, clip_names, frame_index, mirrored = [], [], [], []
    for name, clip in clips:
        versions = [(clip, False)] + ([(mirror_poses(clip), True)] if mirror else [])
        for poses, is_mirror in versions:
            quats.append(poses.numpy().astype(np.float32))
            clip_names += [name] * len(poses)
            frame_index.append(np.arange(len(poses)))
            mirrored.append(np.full(len(poses), is_mirror))
    quats = np.concatenate(quats)
    clip_names = np.array(clip_names)
    splits = {s: np.flatnonzero([split_of[c] == s for c in clip_names]) for s in
              ("train", "val", "test")}
    with atomic_directory(out) as tmp:
        np.savez(tmp / "poses.npz", quats=quats, joints=np.array(CANONICAL_JOINTS),
                 clip=clip_names, frame=np.concatenate(frame_index),
                 mirrored=np.concatenate(mirrored), **splits)
        meta = {
            "kind": "poses",
            "count": len(quats),
            "seed": seed,
            "joints": CANONICAL_JOINTS,
            "clips": {name: split_of[name] for name, _ in clips},
            "splits": {name: len(index) for name, index in splits.items()},
            "mirrored": mirror,
            "fingerprint": fingerprint(quats),
            "seconds": round(time.time() - started, 1),
        }
        write_json(tmp / "meta.json", meta)
    return meta


def deepmimic_clips(template: dict) -> list[tuple[str, torch.Tensor]]:
    retarget = Retargeter(deepmimic_skeleton(), DEEPMIMIC_MAPPING,
                          axes_matrix(DEEPMIMIC_UP, DEEPMIMIC_FORWARD),
                          list(template["bone_names"]), template["bone_parents"],
                          template["template_bone_heads"])
    return [(path.stem.removeprefix("humanoid3d_"), retarget(read_deepmimic(path)))
            for path in deepmimic_clip_paths()]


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

    def split(self, name: str) -> np.ndarray:
        return self._splits[name]
