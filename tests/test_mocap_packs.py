"""The motion capture packs (issue 24): the exp-map and glTF readers, the committed compact
packs, one copy of a CMU trial, categories served from enough clips and sources, splits dealt
by source."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from model.data.expmap import JOINTS, VALUES, ExpmapError, read_expmap
from model.data.packs import COMPACT_INDEX, PACKS, duplicates, height_distance, root_heights
from model.data.poses import CATEGORIES, MOCAP, clip_splits, read_categories
from model.rotations import axis_angle_to_matrix, quat_to_matrix

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "mocap"


def expmap_file(path: Path, frames: np.ndarray) -> Path:
    """A reference row of zeros, then the frames' 117 values each."""
    rows = [np.zeros(VALUES)] + list(frames)
    path.write_text("\n".join(",".join(f"{v:.8f}" for v in row) for row in rows) + "\n")
    return path


def repository_fk(values: np.ndarray) -> np.ndarray:
    """The exp-map repository's forward kinematics (row vectors), all 38 nodes."""
    xyz, frames = np.zeros((38, 3)), [None] * 38
    for j, (_, parent, offset) in enumerate(JOINTS):
        rotation = axis_angle_to_matrix(torch.tensor(values[3 + 3 * j:6 + 3 * j])).numpy()
        if parent < 0:
            frames[j] = rotation
        else:
            xyz[j] = np.array(offset) @ frames[parent] + xyz[parent]
            frames[j] = rotation @ frames[parent]
    return xyz


def test_expmap_reader_matches_the_repositorys_forward_kinematics(tmp_path):
    rng = np.random.default_rng(0)
    frames = rng.uniform(-0.6, 0.6, size=(3, VALUES))
    motion = read_expmap(expmap_file(tmp_path / "walk.txt", frames))
    assert motion.local_quats.shape[0] == 3 and motion.frame_time == pytest.approx(1 / 120)
    world = motion.skeleton.global_rotations(quat_to_matrix(motion.local_quats))
    positions = motion.skeleton.positions(world).numpy()
    named = [j for j, (name, _, _) in enumerate(JOINTS) if name != "end"]
    for f in range(3):
        np.testing.assert_allclose(positions[f], repository_fk(frames[f])[named], atol=1e-6)


@pytest.mark.parametrize("text, message", [
    ("1,2,3\n", "3 values, expected 117"), ("a,b\n", "not comma-separated numbers"),
    (",".join(["0"] * VALUES) + "\n", "at least one frame")])
def test_malformed_expmap_names_the_file(tmp_path, text, message):
    path = tmp_path / "bad.txt"
    path.write_text(text)
    with pytest.raises(ExpmapError, match=message) as error:
        read_expmap(path)
    assert str(path) in str(error.value)


def gltf_file(path: Path) -> Path:
    """A Blender-style skin: an armature node turned -90 degrees about X above three joints
    along their local +Y, one clip keying the middle joint (LINEAR, 24 fps)."""
    import pygltflib

    def turn(axis, degrees):
        half = np.radians(degrees) / 2
        return [float(v) for v in (np.array(axis) * np.sin(half))] + [float(np.cos(half))]

    times = np.array([0, 1 / 24, 2 / 24], dtype=np.float32)
    keys = np.array([turn((0, 0, 1), 0), turn((0, 0, 1), 30), turn((1, 0, 0), 60)],
                    dtype=np.float32)
    blob = times.tobytes() + keys.tobytes()
    document = pygltflib.GLTF2(
        scene=0, scenes=[pygltflib.Scene(nodes=[0])],
        nodes=[pygltflib.Node(name="Armature", rotation=turn((1, 0, 0), -90), children=[1]),
               pygltflib.Node(name="hips", translation=[0, 0, 1], children=[2]),
               pygltflib.Node(name="spine", translation=[0, 0.2, 0],
                              rotation=turn((0, 0, 1), 10), children=[3]),
               pygltflib.Node(name="head", translation=[0, 0.3, 0])],
        skins=[pygltflib.Skin(joints=[1, 2, 3])],
        buffers=[pygltflib.Buffer(byteLength=len(blob))],
        bufferViews=[pygltflib.BufferView(buffer=0, byteOffset=0, byteLength=12),
                     pygltflib.BufferView(buffer=0, byteOffset=12, byteLength=48)],
        accessors=[pygltflib.Accessor(bufferView=0, componentType=5126, count=3, type="SCALAR",
                                      min=[0.0], max=[float(times[-1])]),
                   pygltflib.Accessor(bufferView=1, componentType=5126, count=3, type="VEC4")],
        animations=[pygltflib.Animation(name="Nod", channels=[pygltflib.AnimationChannel(
            sampler=0, target=pygltflib.AnimationChannelTarget(node=2, path="rotation"))],
            samplers=[pygltflib.AnimationSampler(input=0, output=1, interpolation="LINEAR")])])
    document.set_binary_blob(blob)
    document.save_binary(str(path))
    return path


def node_world(rotations: list[np.ndarray], offsets: list) -> np.ndarray:
    """World positions of a chain: each node's offset in its parent's turned frame."""
    turn, position, out = np.eye(3), np.zeros(3), []
    for rotation, offset in zip(rotations, offsets, strict=True):
        position = position + turn @ np.array(offset, dtype=float)
        turn = turn @ rotation
        out.append(position)
    return np.array(out)


def test_gltf_clips_on_world_aligned_frames_keep_every_joint_where_the_file_puts_it(tmp_path):
    from model.data.gltf import GltfAnimations

    document = GltfAnimations(gltf_file(tmp_path / "nod.glb"))
    assert document.names == ["hips", "spine", "head"] and document.clips == ["Nod"]
    motion = document.motion("Nod")
    assert motion.local_quats.shape == (3, 3, 4) and motion.frame_time == pytest.approx(1 / 24)
    world = motion.skeleton.global_rotations(quat_to_matrix(motion.local_quats))
    found = motion.skeleton.positions(world).numpy()
    x = axis_angle_to_matrix(torch.tensor([-np.pi / 2, 0, 0], dtype=torch.float64)).numpy()
    keys = [np.eye(3), axis_angle_to_matrix(torch.tensor([0, 0, np.radians(30)])).numpy(),
            axis_angle_to_matrix(torch.tensor([np.radians(60), 0, 0])).numpy()]
    for f, key in enumerate(keys):
        expected = node_world([x, np.eye(3), key, np.eye(3)],
                              [(0, 0, 0), (0, 0, 1), (0, 0.2, 0), (0, 0.3, 0)])[1:]
        np.testing.assert_allclose(found[f], expected - expected[0], atol=1e-6)


def test_a_duplicate_trial_is_found_by_its_root_height_curve():
    rng = np.random.default_rng(1)
    walk = 0.9 + 0.02 * np.sin(np.arange(300) / 5) + rng.normal(0, 0.003, 300)
    other = 0.9 + 0.02 * np.sin(np.arange(300) / 5 + 1) + rng.normal(0, 0.003, 300)
    copy = walk[10:] + 0.03  # another skeleton fit, trimmed by a third of a second
    assert height_distance(copy, walk) < 1e-9 and height_distance(other, walk) > 0.002
    found = duplicates({"pack/walk": copy, "pack/other": other}, {"02_01": walk})
    assert list(found) == ["pack/walk"] and found["pack/walk"][0] == "02_01"


def committed() -> dict[str, dict]:
    return {pack.name: json.loads((MOCAP / pack.name / COMPACT_INDEX).read_text())
            for pack in PACKS}


def test_the_committed_packs_are_small_labelled_and_acknowledged():
    indexes = committed()
    size = sum(p.stat().st_size for p in MOCAP.rglob("*") if p.is_file())
    assert size < 30e6, f"model/data/mocap is {size / 1e6:.1f} MB"
    labels, everyday = read_categories(CATEGORIES)
    assert everyday == ["stand", "walk", "run", "gesture"]
    clips = {name for index in indexes.values() for name in index["clips"]}
    assert clips <= set(labels) and len(clips) > 200
    # The CMU trial both the ASF/AMC set and the exp-map pack hold is kept once.
    assert indexes["cmu-expmap"]["duplicates"]["cmu-expmap/train/walking_1"]["copy_of"] == "02_01"
    assert "cmu-expmap/train/walking_1" not in clips
    readme = " ".join((MOCAP / "README.md").read_text().split())
    assert ("The data used in this project was obtained from mocap.cs.cmu.edu. The database was "
            "created with funding from NSF EIA-0196217.") in readme
    for terms in ("CC0 1.0", "MIT", "may not resell"):
        assert terms in readme


def test_every_served_category_has_five_clips_from_two_sources():
    labels, _ = read_categories(CATEGORIES)
    sources: dict[str, set] = {}
    count: dict[str, int] = {}
    for index in committed().values():
        for name, entry in index["clips"].items():
            sources.setdefault(labels[name], set()).add(entry["source"].split(":")[0])
            count[labels[name]] = count.get(labels[name], 0) + 1
    for name, category in labels.items():
        if "/" not in name:  # DeepMimic and CMU 01-03
            source = "deepmimic" if not name[:2].isdigit() else f"cmu{name[:2]}"
            sources.setdefault(category, set()).add(source)
            count[category] = count.get(category, 0) + 1
    assert {"stand", "walk", "run", "jump", "dance", "fight", "sports", "gesture", "sit",
            "ground", "acrobatics"} <= set(count)
    for category, clips in count.items():
        assert clips >= 5 and len(sources[category]) >= 2, category


def test_splits_deal_a_category_over_its_sources():
    categories = {f"a{i:02}": "walk" for i in range(30)} | {f"b{i}": "walk" for i in range(3)} \
        | {f"c{i}": "walk" for i in range(3)}
    sources = {clip: clip[0] for clip in categories}
    split = clip_splits(sorted(categories), seed=0, categories=categories, sources=sources)
    test = sorted(clip for clip, s in split.items() if s == "test")
    val = sorted(clip for clip, s in split.items() if s == "val")
    assert len(test) == 4 and {clip[0] for clip in test} == {"a", "b", "c"}
    assert len(val) == 4 and {clip[0] for clip in val} == {"a", "b", "c"}
    # One source: the splits of before (the tiny DeepMimic set keeps its splits).
    same = clip_splits(sorted(categories), seed=0, categories=categories)
    assert same == clip_splits(sorted(categories), seed=0, categories=categories,
                               sources={clip: "one" for clip in categories})


@pytest.mark.slow  # one file out of a 23 MB tar.xz: 9 s
@pytest.mark.skipif(not (SHARED / "cmu-expmap").is_dir(), reason=f"{SHARED} is absent")
def test_the_exp_map_walk_is_cmu_02_01(tmp_path):
    """The shared pack's walking_1 and the committed 02_01 are one trial: one root height curve."""
    import tarfile

    from model.data.asf import read_compact
    from model.data.poses import CMU_COMPACT

    member = "data/cmu_mocap/train/walking/walking_1.txt"
    with tarfile.open(SHARED / "cmu-expmap" / "data.tar.xz", "r:xz") as archive:
        archive.extract(member, tmp_path, filter="data")
    walk = root_heights(read_expmap(tmp_path / member), 0.056444)
    cmu = {name: motion for name, _, motion in read_compact(CMU_COMPACT)}
    assert height_distance(walk, root_heights(cmu["02_01"], 0.056444)) < 1e-4
    assert height_distance(walk, root_heights(cmu["02_02"], 0.056444)) > 1e-3


@pytest.mark.slow  # anny's template and a BVH file of 2,000 frames: 20 s
@pytest.mark.skipif(not (SHARED / "cmu-daz-bvh").is_dir(), reason=f"{SHARED} is absent")
def test_the_committed_packs_are_the_shared_clips_retargeted(tmp_path, anny_model):
    """Two clips re-read from the shared packs give the committed poses: the compact form is
    what `python -m model.data packs` writes."""
    import tarfile

    from model.data.packs import Pack, read_pack
    from model.data.shapes import template_assets

    template = template_assets(anny_model)
    for pack, key, name in [
            ("cmu-expmap", "data/cmu_mocap/train/running/running_2.txt",
             "cmu-expmap/train/running_2"),
            ("cmu-daz-bvh", "train_data_bvh/martial/04.bvh", "cmu-daz-bvh/martial/04")]:
        folder = tmp_path / pack
        (folder / "files").mkdir(parents=True)
        with tarfile.open(SHARED / pack / "data.tar.xz", "r:xz") as archive:
            archive.extract(key, folder / "files", filter="data")
        (folder / "categories.toml").write_text(f'[clips]\n"{key}" = "x"\n')
        kind = next(p.kind for p in PACKS if p.name == pack)
        [(clip, _)] = read_pack(Pack(pack, kind, cmu=True), folder, folder / "files", template)
        assert clip.name == name
        stored = np.load(MOCAP / pack / "poses.npz")[name]
        np.testing.assert_allclose(clip.quats.numpy(), stored, atol=1e-5)


def test_the_packs_read_are_the_packs_imported():
    from model.data.poses import PACK_FOLDERS

    assert tuple(pack.name for pack in PACKS) == PACK_FOLDERS
