"""The motion capture packs of ../shared/mocap, imported once into the compact retargeted form
the default pose set reads offline (`model/data/mocap/<pack>/`).

`python -m model.data packs --shared ../shared/mocap` unpacks each pack's `data.tar.xz` into a
temporary folder, reads its clips (BVH, exp-map text, glTF animations) through a mapping file,
resamples them to 30 fps, retargets them onto the canonical joints and keeps one copy of every
CMU trial (`duplicates`: against the committed CMU clips and the packs before). Written per
pack: `poses.npz` (clip name -> (F, 20, 4) float32 canonical quaternions, not mirrored) and
`clips.json` (per clip its source file, group, frames before and after, and the trials dropped
as copies). Categories are in `mocap/categories.toml`.
"""

import tarfile
import tempfile
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from model.data.poses import (
    COMPACT_INDEX,
    COMPACT_POSES,
    FRAME_RATE,
    MOCAP,
    Clip,
    mocap_clips,
)
from model.data.retarget import Motion

MAPPINGS = Path(__file__).parent / "mappings"


@dataclass(frozen=True)
class Pack:
    """A pack of ../shared/mocap and the reader of its files."""

    name: str
    kind: str  # "bvh", "expmap" or "gltf"
    cmu: bool  # holds CMU trials, checked against the earlier CMU clips for copies


PACKS = [
    Pack("cmu-expmap", "expmap", cmu=True),
    Pack("cmu-daz-bvh", "bvh", cmu=True),
    Pack("mesh2motion", "gltf", cmu=False),
]
# Not motion: the packs' reference and rest poses.
SKIPPED = {
    "train_data_bvh/standard.bvh",
    "static/animations/human-base-animations.glb#A_TPose",
    "static/animations/human-base-animations.glb#T-Pose",
    "static/animations/human-addon-animations.glb#Rest Pose",
}
SALSA_FPS = 60.0  # the salsa headers say 120; the upstream readme and CMU's listing say 60
STILL_KEYS = 2  # a glTF clip of two keyframes is a still pose: kept as one frame
DUPLICATE_MM = 0.5  # RMS root height difference below which two clips are one trial


def clip_name(pack: str, key: str) -> tuple[str, str]:
    """(clip name, group) of a pack's clip key; the group is the source for the splits."""
    if pack == "cmu-expmap":  # data/cmu_mocap/train/walking/walking_1.txt
        _, _, part, _, stem = key.removesuffix(".txt").split("/")
        return f"cmu-expmap/{part}/{stem}", pack
    if pack == "cmu-daz-bvh":  # train_data_bvh/salsa/01.bvh
        _, style, stem = key.removesuffix(".bvh").split("/")
        return f"cmu-daz-bvh/{style}/{stem}", pack
    file, clip = key.split("#")  # static/animations/human-base-animations.glb#Idle_Loop
    part = Path(file).stem.removeprefix("human-").removesuffix("-animations")
    return f"mesh2motion/{part}/{clip}", f"mesh2motion-{part}"


def pack_keys(folder: Path) -> list[str]:
    """The clip keys of a pack (its categories.toml), less the reference poses."""
    table = tomllib.loads((folder / "categories.toml").read_text(encoding="utf-8"))["clips"]
    return sorted(key for key in table if key not in SKIPPED)


def read_pack(pack: Pack, folder: Path, files: Path, template: dict,
              frame_rate: float = FRAME_RATE) -> list[tuple[Clip, dict]]:
    """Read and retarget one pack's clips (its files unpacked under `files`): [(clip, its
    source frames and rate, root heights)]."""
    keys = pack_keys(folder)
    from model.data.bvh import read_mapping

    by_mapping: dict[Path, list[tuple[str, str, Path, Motion]]] = {}
    if pack.kind == "expmap":
        from model.data.expmap import read_expmap

        for key in keys:
            by_mapping.setdefault(MAPPINGS / "cmu.toml", []).append(
                (*clip_name(pack.name, key), files / key, read_expmap(files / key)))
    elif pack.kind == "bvh":
        from model.data.bvh import read_bvh

        for key in keys:
            motion = read_bvh(files / key)
            if "/salsa/" in key:
                motion.frame_time = 1.0 / SALSA_FPS
            by_mapping.setdefault(MAPPINGS / "cmu-daz.toml", []).append(
                (*clip_name(pack.name, key), files / key, motion))
    else:
        from model.data.gltf import GltfAnimations

        documents: dict[str, GltfAnimations] = {}
        for key in keys:
            file, animation = key.split("#")
            if file not in documents:  # pygltflib takes 45 s to load one of these files
                documents[file] = GltfAnimations(files / file)
            document = documents[file]
            motion = document.motion(animation)
            name, group = clip_name(pack.name, key)
            if len(motion.local_quats) == STILL_KEYS:
                motion.local_quats = motion.local_quats[:1]
                motion.root_positions = motion.root_positions[:1]
            by_mapping.setdefault(MAPPINGS / f"{group}.toml", []).append(
                (name, group, files / key, motion))
    clips = []
    for mapping, entries in by_mapping.items():
        motions = [(name, file, motion) for name, _, file, motion in entries]
        scale = read_mapping(mapping).scale
        info = [{"source_frames": len(motion.local_quats),
                 "source_fps": round(1.0 / motion.frame_time, 3),
                 "heights": root_heights(motion, scale)[1 if pack.kind == "bvh" else 0:]}
                for *_, motion in entries]
        retargeted = mocap_clips(motions, mapping, template, frame_rate, {}, "")
        for (name, group, file, _), clip, extra in zip(entries, retargeted, info, strict=True):
            quats = clip.quats
            if pack.kind == "bvh" and len(quats) > 1:
                quats = quats[1:]  # frame 0: the rest pose, the reference frame, not motion
            clips.append((Clip(name, quats, "", f"{group}:{file.relative_to(files)}"), extra))
    return sorted(clips, key=lambda pair: pair[0].name)


def root_heights(motion: Motion, scale: float, up: int = 1,
                 frame_rate: float = FRAME_RATE) -> np.ndarray:
    """The root's height (metres) at `frame_rate` (every k-th frame), a trial's signature."""
    step = max(1, round(1.0 / motion.frame_time / frame_rate))
    return motion.root_positions[::step, up] * scale


def height_distance(a: np.ndarray, b: np.ndarray, max_lag: int = 60) -> float:
    """The smallest RMS difference (metres) between two root height curves, less their mean
    difference, over shifts of up to `max_lag` frames that overlap 90% of the shorter."""
    best = float("inf")
    for lag in range(-max_lag, max_lag + 1):
        x, y = a[max(lag, 0):], b[max(-lag, 0):]
        n = min(len(x), len(y))
        if n < 0.9 * min(len(a), len(b)) or n < 2:
            continue
        d = x[:n] - y[:n]
        best = min(best, float(np.sqrt(np.mean((d - d.mean()) ** 2))))
    return best


def duplicates(heights: dict[str, np.ndarray], earlier: dict[str, np.ndarray]
               ) -> dict[str, tuple[str, float]]:
    """{clip: (the clip it copies, RMS height difference in mm)} for each clip of `heights` that
    is a copy of a trial in `earlier` or of an earlier clip of `heights`. Two conversions of one
    trial keep its root height curve to within DUPLICATE_MM (0.0 measured: exp-map walking_1
    and CMU 02_01) once a constant offset (another skeleton fit) is removed; poses do not tell
    (two walks of one walker retarget within 2-3 degrees of each other at the best shift).
    Clips of lengths within 10% are compared."""
    kept = dict(earlier)
    found = {}
    for name, curve in heights.items():
        match = None
        for other, other_curve in kept.items():
            if abs(len(other_curve) - len(curve)) > 0.1 * max(len(curve), 1):
                continue
            distance = height_distance(curve, other_curve) * 1000
            if distance < DUPLICATE_MM and (match is None or distance < match[1]):
                match = (other, round(distance, 2))
        if match is None:
            kept[name] = curve
        else:
            found[name] = match
    return found


def unpack(folder: Path, into: Path) -> Path:
    """Extract a pack's data.tar.xz into `into` (a temporary folder, never the repository)."""
    with tarfile.open(folder / "data.tar.xz", "r:xz") as archive:
        archive.extractall(into, filter="data")
    return into


def write_pack(out: Path, clips: list[Clip], info: dict[str, dict],
               dropped: dict[str, tuple[str, float]], provenance: str) -> dict:
    from model.io import atomic_directory, fingerprint, write_json

    arrays = {clip.name: clip.quats.numpy().astype(np.float32) for clip in clips}
    index = {
        "frame_rate": FRAME_RATE,
        "joints": "model.rig.CANONICAL_JOINTS",
        "clips": {clip.name: {"source": clip.source, "frames": len(clip.quats),
                              **info[clip.name]} for clip in clips},
        "duplicates": {name: {"copy_of": of, "root_height_rms_mm": mm}
                       for name, (of, mm) in sorted(dropped.items())},
        "provenance": provenance,
        "fingerprint": fingerprint(*[arrays[k] for k in sorted(arrays)]),
    }
    with atomic_directory(out) as tmp:
        np.savez_compressed(tmp / COMPACT_POSES, **arrays)
        write_json(tmp / COMPACT_INDEX, index)
    return index


def import_packs(shared: Path, template: dict, out: Path = MOCAP,
                 names: list[str] | None = None) -> dict[str, dict]:
    """Import the packs under `shared` (../shared/mocap) into `out`/<pack>; returns the indexes."""
    from model.data.asf import read_compact
    from model.data.bvh import read_mapping
    from model.data.poses import CMU_ASF_MAPPING, CMU_COMPACT

    earlier = {name: root_heights(motion, read_mapping(CMU_ASF_MAPPING).scale)
               for name, _, motion in read_compact(CMU_COMPACT)}
    indexes = {}
    for pack in PACKS:
        if names and pack.name not in names:
            continue
        folder = Path(shared) / pack.name
        with tempfile.TemporaryDirectory(prefix=f"{pack.name}-") as tmp:
            read = read_pack(pack, folder, unpack(folder, Path(tmp)), template)
        clips, info = [clip for clip, _ in read], {clip.name: extra for clip, extra in read}
        heights = {name: extra.pop("heights") for name, extra in info.items()}
        dropped = duplicates(heights, earlier) if pack.cmu else {}
        clips = [clip for clip in clips if clip.name not in dropped]
        if pack.cmu:
            earlier |= {clip.name: heights[clip.name] for clip in clips}
        indexes[pack.name] = write_pack(Path(out) / pack.name, clips, info, dropped,
                                        f"python -m model.data packs from {folder}")
    return indexes
