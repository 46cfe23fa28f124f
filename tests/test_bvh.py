"""The BVH importer: parsing, Euler orders, mapping files, retargeting onto the Anny rig, CLI."""

import json
from pathlib import Path

import numpy as np
import pytest
import roma
import torch

import model.data
from model.data.__main__ import main
from model.data.bvh import BvhError, bvh_clips, read_bvh, read_mapping
from model.rig import CANONICAL_JOINTS, Rig
from model.rotations import quat_to_matrix, wxyz_to_xyzw

CMU_MAPPING = Path(model.data.__file__).parent / "mappings" / "cmu.toml"

# A CMU-like skeleton (cgspeed joint names and tree) in an exact T-pose: Y-up, facing +Z, the
# character's left at +X, legs straight down. (name, parent, offset, End Site offset or None).
CMU_JOINTS = [
    ("Hips", None, (0, 0, 0), None),
    ("LHipJoint", "Hips", (0, 0, 0), None),
    ("LeftUpLeg", "LHipJoint", (1.5, -1.5, 0), None),
    ("LeftLeg", "LeftUpLeg", (0, -7, 0), None),
    ("LeftFoot", "LeftLeg", (0, -7, 0), None),
    ("LeftToeBase", "LeftFoot", (0, -0.5, 2.2), (0, 0, 1)),
    ("RHipJoint", "Hips", (0, 0, 0), None),
    ("RightUpLeg", "RHipJoint", (-1.5, -1.5, 0), None),
    ("RightLeg", "RightUpLeg", (0, -7, 0), None),
    ("RightFoot", "RightLeg", (0, -7, 0), None),
    ("RightToeBase", "RightFoot", (0, -0.5, 2.2), (0, 0, 1)),
    ("LowerBack", "Hips", (0, 0, 0), None),
    ("Spine", "LowerBack", (0, 2, 0), None),
    ("Spine1", "Spine", (0, 2, 0), None),
    ("Neck", "Spine1", (0, 0, 0), None),
    ("Neck1", "Neck", (0, 1.7, 0), None),
    ("Head", "Neck1", (0, 1.5, 0), (0, 1.7, 0)),
    ("LeftShoulder", "Spine1", (0, 0, 0), None),
    ("LeftArm", "LeftShoulder", (3.4, 0, 0), None),
    ("LeftForeArm", "LeftArm", (5.4, 0, 0), None),
    ("LeftHand", "LeftForeArm", (2.4, 0, 0), None),
    ("LeftFingerBase", "LeftHand", (0, 0, 0), None),
    ("LeftHandIndex1", "LeftFingerBase", (0.7, 0, 0), (0.6, 0, 0)),
    ("LThumb", "LeftHand", (0, 0, 0), (0.6, 0, 0.6)),
    ("RightShoulder", "Spine1", (0, 0, 0), None),
    ("RightArm", "RightShoulder", (-3.4, 0, 0), None),
    ("RightForeArm", "RightArm", (-5.4, 0, 0), None),
    ("RightHand", "RightForeArm", (-2.4, 0, 0), None),
    ("RightFingerBase", "RightHand", (0, 0, 0), None),
    ("RightHandIndex1", "RightFingerBase", (-0.7, 0, 0), (-0.6, 0, 0)),
    ("RThumb", "RightHand", (0, 0, 0), (-0.6, 0, 0.6)),
]
CMU_ORDER = "ZYX"  # cgspeed writes CHANNELS 3 Zrotation Yrotation Xrotation
ROOT_POSITIONS = ["Xposition", "Yposition", "Zposition"]


def rotation_channels(order: str) -> list[str]:
    return [f"{axis}rotation" for axis in order]


def bvh_text(frames: list[dict[str, dict[str, float]]], order: str = CMU_ORDER,
             root_channels: list[str] | None = None, frame_time: float = 1 / 120) -> str:
    """A BVH file of CMU_JOINTS; each frame gives {joint: {channel: value}}, zeros elsewhere."""
    root_channels = root_channels or ROOT_POSITIONS + rotation_channels(order)
    channels = {name: root_channels if parent is None else rotation_channels(order)
                for name, parent, *_ in CMU_JOINTS}
    children = {name: [c for c, p, *_ in CMU_JOINTS if p == name] for name, *_ in CMU_JOINTS}
    spec = {name: (offset, end) for name, _, offset, end in CMU_JOINTS}

    def joint(name: str, depth: int) -> list[str]:
        pad = "\t" * depth
        offset, end = spec[name]
        lines = [f"{pad}{'ROOT' if depth == 0 else 'JOINT'} {name}", f"{pad}{{",
                 f"{pad}\tOFFSET {' '.join(f'{v:.5f}' for v in offset)}",
                 f"{pad}\tCHANNELS {len(channels[name])} {' '.join(channels[name])}"]
        for child in children[name]:
            lines += joint(child, depth + 1)
        if end is not None:
            lines += [f"{pad}\tEnd Site", f"{pad}\t{{",
                      f"{pad}\t\tOFFSET {' '.join(f'{v:.5f}' for v in end)}", f"{pad}\t}}"]
        return lines + [f"{pad}}}"]

    rows = [" ".join(f"{frame.get(name, {}).get(channel, 0.0):.9f}"
                     for name, *_ in CMU_JOINTS for channel in channels[name]) for frame in frames]
    return "\n".join(["HIERARCHY", *joint("Hips", 0), "MOTION", f"Frames: {len(frames)}",
                      f"Frame Time: {frame_time:.6f}", *rows]) + "\n"


def write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def retarget(tmp_path: Path, template: dict, frames: list[dict]) -> torch.Tensor:
    """Canonical pose quaternions (F, 20, 4) of a CMU-like BVH clip, with the shipped mapping."""
    bvh = write(tmp_path / "clip.bvh", bvh_text(frames))
    [(name, quats)] = bvh_clips(bvh, CMU_MAPPING, template)
    assert name == "clip"
    return quats


def posed_heads(template: dict, quats: torch.Tensor) -> dict[str, np.ndarray]:
    """Posed bone heads (F, 3) by name: forward kinematics of the template rest skeleton."""
    names = list(template["bone_names"])
    rig = Rig(names, torch.as_tensor(template["bone_parents"]).long(), torch.eye(len(names)))
    rest = torch.as_tensor(template["template_bone_heads"]).double()
    rest = rest.expand(len(quats), -1, -1)
    _, heads = rig.forward_kinematics(rest, rig.bone_rotations(quats.double()))
    return {name: heads[:, i].numpy() for i, name in enumerate(names)}


def direction(heads: dict, start: str, end: str) -> np.ndarray:
    vector = heads[end] - heads[start]
    return vector / np.linalg.norm(vector, axis=-1, keepdims=True)


def assert_direction(heads: dict, start: str, end: str, expected, atol: float = 1e-5):
    expected = np.asarray(expected, dtype=float)
    expected = expected / np.linalg.norm(expected)
    np.testing.assert_allclose(direction(heads, start, end), np.broadcast_to(expected, (len(
        heads[start]), 3)), atol=atol, err_msg=f"{start} -> {end}")


def same_rotation(p: torch.Tensor, q: torch.Tensor, atol: float = 1e-5):
    """Quaternions equal up to sign."""
    dot = (p.double() * q.double()).sum(-1).abs()
    np.testing.assert_allclose(dot.numpy(), 1.0, atol=atol)


def test_t_pose_frame_gives_horizontal_arms_and_straight_legs(tmp_path, fake_template):
    heads = posed_heads(fake_template, retarget(tmp_path, fake_template, [{}]))
    for side, out in (("L", 1.0), ("R", -1.0)):
        # The template's arms hang 45 degrees down; the T-pose source raises them to horizontal.
        assert_direction(heads, f"upperarm01.{side}", f"lowerarm01.{side}", (out, 0, 0))
        assert_direction(heads, f"lowerarm01.{side}", f"wrist.{side}", (out, 0, 0))
        # The hand follows the source's finger joints, not the template's hanging hand.
        assert_direction(heads, f"wrist.{side}", f"finger3-1.{side}", (out, 0, 0))
        # Template legs are slightly apart at the feet; the source legs are straight down.
        assert_direction(heads, f"upperleg01.{side}", f"lowerleg01.{side}", (0, 0, -1))
        assert_direction(heads, f"lowerleg01.{side}", f"foot.{side}", (0, 0, -1))
        # Source toes point forward (+Z) and down (-Y): Anny's forward is -Y, down is -Z.
        assert_direction(heads, f"foot.{side}", f"toe3-1.{side}", (0, -2.2, -0.5))
    assert_direction(heads, "spine01", "neck01", (0, 0, 1))


def test_t_pose_upper_arm_quaternion(tmp_path, fake_template):
    """The T-pose upper arm rotation is the one taking the template's A-pose arm onto +X: a
    45-degree turn about -Y (its parents, clavicle and spine, line up with the source's)."""
    quats = retarget(tmp_path, fake_template, [{}])[0]
    half = np.pi / 8
    expected = torch.tensor([np.cos(half), 0.0, -np.sin(half), 0.0])
    same_rotation(quats[CANONICAL_JOINTS.index("upperarm01.L")], expected)
    same_rotation(quats[CANONICAL_JOINTS.index("upperarm01.R")],
                  torch.tensor([np.cos(half), 0.0, np.sin(half), 0.0]))
    for joint in ("root", "spine05", "clavicle.L", "lowerarm01.L", "head"):
        same_rotation(quats[CANONICAL_JOINTS.index(joint)], torch.tensor([1.0, 0, 0, 0]))


def test_elbow_bend_points_the_forearm_forward(tmp_path, fake_template):
    # Y is the source's up axis; -90 degrees about it turns +X (left) onto +Z (forward).
    frames = [{"LeftForeArm": {"Yrotation": -90.0}}]
    heads = posed_heads(fake_template, retarget(tmp_path, fake_template, frames))
    assert_direction(heads, "upperarm01.L", "lowerarm01.L", (1, 0, 0))
    assert_direction(heads, "lowerarm01.L", "wrist.L", (0, -1, 0))  # Anny faces -Y
    assert_direction(heads, "lowerarm01.R", "wrist.R", (-1, 0, 0))


def test_raised_arm_raises_the_same_side(tmp_path, fake_template):
    # +90 degrees about Z turns the left arm (+X) up (+Y); -90 turns the right arm (-X) up.
    frames = [{"LeftArm": {"Zrotation": 90.0}}, {"RightArm": {"Zrotation": -90.0}}]
    heads = posed_heads(fake_template, retarget(tmp_path, fake_template, frames))
    left = direction(heads, "upperarm01.L", "lowerarm01.L")
    right = direction(heads, "upperarm01.R", "lowerarm01.R")
    np.testing.assert_allclose(left, [(0, 0, 1), (1, 0, 0)], atol=1e-5)
    np.testing.assert_allclose(right, [(-1, 0, 0), (0, 0, 1)], atol=1e-5)
    np.testing.assert_allclose(direction(heads, "lowerarm01.L", "wrist.L")[0], (0, 0, 1),
                               atol=1e-5)
    assert heads["upperarm01.L"][0, 0] > 0.1  # the raised arm is the one on Anny's left


def test_channels_compose_as_intrinsic_euler_angles(tmp_path):
    """Channels `Zrotation Xrotation Yrotation` (a, b, c) give Rz(a) @ Rx(b) @ Ry(c)."""
    def axis_matrix(axis: str, degrees: float) -> np.ndarray:
        c, s = np.cos(np.radians(degrees)), np.sin(np.radians(degrees))
        i, j = {"X": (1, 2), "Y": (2, 0), "Z": (0, 1)}[axis]
        matrix = np.eye(3)
        matrix[i, i], matrix[i, j], matrix[j, i], matrix[j, j] = c, -s, s, c
        return matrix

    frames = [{"LeftArm": {"Zrotation": 30.0, "Xrotation": 40.0, "Yrotation": 50.0}}]
    motion = read_bvh(write(tmp_path / "euler.bvh", bvh_text(frames, order="ZXY")))
    local = quat_to_matrix(motion.local_quats[0, motion.skeleton.names.index("LeftArm")])
    expected = axis_matrix("Z", 30) @ axis_matrix("X", 40) @ axis_matrix("Y", 50)
    np.testing.assert_allclose(local.numpy(), expected, atol=1e-9)


def test_two_euler_orders_give_the_same_pose(tmp_path, fake_template):
    generator = torch.Generator().manual_seed(0)
    quats = torch.randn(2, len(CMU_JOINTS), 4, generator=generator, dtype=torch.float64)
    quats = quats / quats.norm(dim=-1, keepdim=True)
    names = [name for name, *_ in CMU_JOINTS]

    def frames(order: str) -> list[dict]:
        angles = roma.unitquat_to_euler(order, wxyz_to_xyzw(quats), degrees=True)
        angles = torch.stack(angles, dim=-1) if isinstance(angles, (list, tuple)) else angles
        return [{name: {f"{axis}rotation": float(angles[f, j, k]) for k, axis in
                        enumerate(order)} for j, name in enumerate(names)} for f in range(2)]

    zxy = write(tmp_path / "zxy.bvh", bvh_text(frames("ZXY"), order="ZXY"))
    # Rotations before positions in the root: channel order is free.
    xyz = write(tmp_path / "xyz.bvh", bvh_text(frames("XYZ"), order="XYZ",
                                               root_channels=rotation_channels("XYZ")
                                               + ROOT_POSITIONS))
    same_rotation(read_bvh(zxy).local_quats, quats, atol=1e-7)
    same_rotation(read_bvh(xyz).local_quats, quats, atol=1e-7)
    [(_, from_zxy)] = bvh_clips(zxy, CMU_MAPPING, fake_template)
    [(_, from_xyz)] = bvh_clips(xyz, CMU_MAPPING, fake_template)
    same_rotation(from_zxy, from_xyz, atol=1e-5)
    assert not torch.allclose(from_zxy[:, 1:].abs(), torch.tensor([1.0, 0, 0, 0]), atol=0.1)


def test_read_bvh_keeps_timing_root_positions_and_tips(tmp_path):
    frames = [{"Hips": {"Xposition": 1.0, "Yposition": 35.0, "Zposition": -2.0}}, {}]
    motion = read_bvh(write(tmp_path / "timed.bvh", bvh_text(frames, frame_time=0.008333)))
    assert motion.frame_time == pytest.approx(0.008333)
    np.testing.assert_allclose(motion.root_positions, [[1.0, 35.0, -2.0], [0, 0, 0]])
    assert motion.local_quats.shape == (2, len(CMU_JOINTS), 4)
    skeleton = motion.skeleton
    assert skeleton.names == [name for name, *_ in CMU_JOINTS]
    assert skeleton.parents[skeleton.names.index("LeftArm")] == skeleton.names.index(
        "LeftShoulder")
    np.testing.assert_allclose(skeleton.offsets[skeleton.names.index("LeftForeArm")], (5.4, 0, 0))
    np.testing.assert_allclose(skeleton.tips["Head"], (0, 1.7, 0))  # End Site
    np.testing.assert_allclose(skeleton.tips["LeftHand"], (0.7, 0, 0))  # via LeftFingerBase


def test_bvh_clips_reads_a_folder(tmp_path, fake_template):
    folder = tmp_path / "clips"
    folder.mkdir()
    write(folder / "walk.bvh", bvh_text([{}, {}]))
    write(folder / "jump.bvh", bvh_text([{"LeftArm": {"Zrotation": 90.0}}] * 3))
    write(folder / "notes.txt", "not a clip")
    clips = bvh_clips(folder, CMU_MAPPING, fake_template)
    assert [name for name, _ in clips] == ["jump", "walk"]
    assert [tuple(quats.shape) for _, quats in clips] == [(3, 20, 4), (2, 20, 4)]
    assert all(quats.dtype == torch.float32 for _, quats in clips)
    jump, walk = clips[0][1], clips[1][1]
    assert not torch.allclose(jump[0], walk[0], atol=1e-3)


GOOD = bvh_text([{}, {"LeftArm": {"Zrotation": 45.0}}])
GOOD_LINES = GOOD.splitlines()
FIRST_FRAME = GOOD_LINES.index("MOTION") + 4  # 1-based number of the first frame line


def replace_line(number: int, new: str) -> str:
    lines = list(GOOD_LINES)
    lines[number - 1] = new
    return "\n".join(lines) + "\n"


def frame_values(number: int) -> list[str]:
    return GOOD_LINES[number - 1].split()


def channel_line() -> int:
    return next(i for i, line in enumerate(GOOD_LINES, 1) if "CHANNELS 3" in line)


MALFORMED = {
    "no hierarchy": (GOOD.replace("HIERARCHY\n", ""), "no HIERARCHY"),
    "no motion": (GOOD.split("MOTION")[0], "no MOTION"),
    "too few values": (replace_line(FIRST_FRAME + 1, " ".join(frame_values(FIRST_FRAME + 1)[:-1])),
                       f"line {FIRST_FRAME + 1}: {len(frame_values(FIRST_FRAME)) - 1} values"),
    "not a number": (replace_line(FIRST_FRAME, " ".join(["1.0", "abc"]
                                                        + frame_values(FIRST_FRAME)[2:])),
                     f"line {FIRST_FRAME}: 'abc' is not a number"),
    "missing brace": (GOOD.replace("\t\t}\n", "\n", 1), "unbalanced braces"),
    "extra brace": (GOOD.replace("MOTION", "}\nMOTION"), "unbalanced braces"),
    "unknown channel": (replace_line(channel_line(), GOOD_LINES[channel_line() - 1].replace(
        "Xrotation", "Wrotation")), f"line {channel_line()}: unknown channel 'Wrotation'"),
    "zero frames": (GOOD.split("Frames:")[0] + "Frames: 0\nFrame Time: 0.01\n", "no frames"),
    "frame count": (GOOD.replace("Frames: 2", "Frames: 3"), "'Frames: 3' but the file has 2"),
    "bad offset": (GOOD.replace("OFFSET 0.00000 0.00000 0.00000", "OFFSET 0.0 zero 0.0", 1),
                   "line 4: expected a number for OFFSET, found 'zero'"),
    "bad frame time": (GOOD.replace("Frame Time: 0.008333", "Frame Time: fast"), "Frame Time"),
}


@pytest.mark.parametrize("kind", list(MALFORMED))
def test_malformed_bvh_raises_a_clear_error(tmp_path, kind):
    text, message = MALFORMED[kind]
    path = write(tmp_path / f"bad_{kind.replace(' ', '_')}.bvh", text)
    with pytest.raises(BvhError) as error:
        read_bvh(path)
    assert str(path) in str(error.value)
    assert message in str(error.value)
    assert "\n" not in str(error.value)


def test_the_good_bvh_of_the_malformed_tests_reads(tmp_path):
    assert read_bvh(write(tmp_path / "good.bvh", GOOD)).local_quats.shape[0] == 2


def mapping_text(joints: str, axes: str = '[axes]\nup = "y"\nforward = "z"\n') -> str:
    return axes + "[joints]\n" + joints


@pytest.mark.parametrize("joints, message", [
    ('Hips = "root"\nLeftArm = "upperarm99.L"\n', "unknown joint 'upperarm99.L'"),
    ('Hips = "root"\nLeftWing = "clavicle.L"\n', "'LeftWing', which the skeleton does not have"),
    ('Hips = "root"\nSpine = "spine03"\nSpine1 = "spine03"\n', "'spine03' is mapped twice"),
    ('Spine = "spine03"\n', "'root'"),
])
def test_bad_mapping_names_the_file_and_the_joint(tmp_path, fake_template, joints, message):
    mapping = write(tmp_path / "mine.toml", mapping_text(joints))
    bvh = write(tmp_path / "clip.bvh", GOOD)
    with pytest.raises(ValueError) as error:
        bvh_clips(bvh, mapping, fake_template)
    assert message in str(error.value)
    assert str(mapping) in str(error.value) and str(bvh) in str(error.value)


@pytest.mark.parametrize("text, message", [
    ('[joints]\nHips = "root"\n', "[axes]"),
    ('[axes]\nup = "y"\nforward = "z"\n', "[joints]"),
    ('[axes]\nup = "y"\n[joints]\nHips = "root"\n', "[axes]"),
    (mapping_text("Hips = 3\n"), "'Hips' must map to a canonical joint name"),
    (mapping_text('Hips = "root"\n', axes='[axes]\nup = "y"\nforward = "y"\n'), "must differ"),
    (mapping_text('Hips = "root"\n', axes='[axes]\nup = "w"\nforward = "z"\n'), "unknown axis"),
    ("scale = -1\n" + mapping_text('Hips = "root"\n'), "scale must be a positive number"),
    ("[axes\nup = y", "not a valid TOML"),
])
def test_malformed_mapping_raises_a_clear_error(tmp_path, fake_template, text, message):
    mapping = write(tmp_path / "mine.toml", text)
    with pytest.raises(ValueError) as error:
        bvh_clips(write(tmp_path / "clip.bvh", GOOD), mapping, fake_template)
    assert message in str(error.value) and str(mapping) in str(error.value)


def test_chains_share_a_rotation(tmp_path, fake_template):
    mapping = write(tmp_path / "chain.toml", mapping_text(
        'Hips = "root"\nSpine = ["spine05", "spine03", "spine01"]\n'))
    frames = [{"Spine": {"Xrotation": 60.0}}]
    [(_, quats)] = bvh_clips(write(tmp_path / "bend.bvh", bvh_text(frames)), mapping,
                             fake_template)
    third = torch.tensor([np.cos(np.radians(10)), np.sin(np.radians(10)), 0.0, 0.0])
    for joint in ("spine05", "spine03", "spine01"):
        same_rotation(quats[0, CANONICAL_JOINTS.index(joint)], third)
    same_rotation(quats[0, CANONICAL_JOINTS.index("upperarm01.L")], torch.tensor([1.0, 0, 0, 0]))


def test_cmu_mapping_file_reads():
    mapping = read_mapping(CMU_MAPPING)
    assert (mapping.up, mapping.forward) == ("y", "z")
    targets = [joint for chain in mapping.joints.values() for joint in chain]
    assert sorted(targets) == sorted(CANONICAL_JOINTS)
    assert mapping.joints["LeftArm"] == ["upperarm01.L"]


def fake_shape_data(root: Path, template: dict) -> Path:
    """The files ShapeData opens, with the fake template (the CLI takes the rest skeleton there)."""
    root.mkdir()
    (root / "meta.json").write_text(json.dumps({"kind": "shapes", "count": 1}))
    np.save(root / "vertices.npy", np.zeros((1, 1, 3), dtype=np.float32))
    np.save(root / "bone_heads.npy", template["template_bone_heads"][None])
    np.savez(root / "shapes.npz", train=np.arange(1))
    np.savez(root / "template.npz", **template)
    return root


def test_cli_reports_a_malformed_bvh(tmp_path, fake_template, capsys):
    shapes = fake_shape_data(tmp_path / "shapes", fake_template)
    bad = write(tmp_path / "bad.bvh", MALFORMED["not a number"][0])
    code = main(["poses", "--bvh", str(bad), "--mapping", str(CMU_MAPPING), "--shapes",
                 str(shapes), "--out", str(tmp_path / "poses")])
    err = capsys.readouterr().err
    assert code == 2
    assert err.startswith("error: ") and str(bad) in err and "'abc' is not a number" in err
    assert "Traceback" not in err
    assert not (tmp_path / "poses").exists()


def test_cli_builds_poses_from_bvh(tmp_path, fake_template, capsys):
    shapes = fake_shape_data(tmp_path / "shapes", fake_template)
    bvh = write(tmp_path / "wave.bvh", GOOD)
    out = tmp_path / "poses"
    code = main(["poses", "--bvh", str(bvh), "--mapping", str(CMU_MAPPING), "--shapes",
                 str(shapes), "--out", str(out)])
    assert code == 0, capsys.readouterr().err
    stored = np.load(out / "poses.npz")
    assert stored["quats"].shape == (4, 20, 4)  # two frames and their mirror images
    [(_, expected)] = bvh_clips(bvh, CMU_MAPPING, fake_template)
    np.testing.assert_allclose(stored["quats"][~stored["mirrored"]], expected.numpy(), atol=1e-6)
    assert set(stored["clip"]) == {"wave"}

