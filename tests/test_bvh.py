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
from model.rotations import quat_to_matrix, rotation_between, wxyz_to_xyzw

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
             root_channels: list[str] | None = None, frame_time: float = 1 / 120,
             spec: dict | None = None) -> str:
    """A BVH file of CMU_JOINTS; each frame gives {joint: {channel: value}}, zeros elsewhere.
    `spec` replaces the (offset, End Site) of the joints it names."""
    root_channels = root_channels or ROOT_POSITIONS + rotation_channels(order)
    channels = {name: root_channels if parent is None else rotation_channels(order)
                for name, parent, *_ in CMU_JOINTS}
    children = {name: [c for c, p, *_ in CMU_JOINTS if p == name] for name, *_ in CMU_JOINTS}
    spec = {name: (offset, end) for name, _, offset, end in CMU_JOINTS} | (spec or {})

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
    heads = rig.posed_heads(rest, quats.double())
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
                 str(shapes), "--out", str(out), "--fps", "0"])  # 0: keep the 120 fps
    assert code == 0, capsys.readouterr().err
    stored = np.load(out / "poses.npz")
    assert stored["quats"].shape == (4, 20, 4)  # two frames and their mirror images
    [(_, expected)] = bvh_clips(bvh, CMU_MAPPING, fake_template)
    np.testing.assert_allclose(stored["quats"][~stored["mirrored"]], expected.numpy(), atol=1e-6)
    assert set(stored["clip"]) == {"wave"}



# --- any rest convention: a reference frame, the degenerate zero pose, invariance -------------

NAMES = [name for name, *_ in CMU_JOINTS]
PARENT = {name: parent for name, parent, *_ in CMU_JOINTS}
CHILDREN = {name: [c for c, p, *_ in CMU_JOINTS if p == name] for name in NAMES}


def random_rotations(count: int, seed: int) -> torch.Tensor:
    quats = torch.randn(count, 4, generator=torch.Generator().manual_seed(seed),
                        dtype=torch.float64)
    return quat_to_matrix(quats / quats.norm(dim=-1, keepdim=True))


def random_motion(frames: int, seed: int, degrees: float = 35.0) -> torch.Tensor:
    """(F, J, 3, 3) local rotations of CMU_JOINTS: frame 0 the T-pose (identity), then random
    turns up to about `degrees` per joint."""
    generator = torch.Generator().manual_seed(seed)
    rotvec = (torch.rand(frames, len(NAMES), 3, generator=generator, dtype=torch.float64) * 2
              - 1) * np.radians(degrees)
    rotvec[0] = 0.0
    return roma.rotvec_to_rotmat(rotvec)


def world_positions(local: torch.Tensor, offsets: dict) -> torch.Tensor:
    world, heads = {}, {}
    for j, name in enumerate(NAMES):
        parent = PARENT[name]
        offset = torch.as_tensor(offsets[name], dtype=torch.float64)
        world[name] = local[:, j] if parent is None else world[parent] @ local[:, j]
        heads[name] = (offset.expand(len(local), 3) if parent is None
                       else heads[parent] + world[parent] @ offset)
    return torch.stack([heads[n] for n in NAMES], dim=1)


def rotated_frames(local: torch.Tensor, frames_of: dict[str, torch.Tensor]):
    """The same motion with joint j's frame turned by Q_j: offsets o' = Q_parent^T o, End Sites
    e' = Q_j^T e, channels L' = Q_parent^T L Q_j; world positions are unchanged."""
    eye = torch.eye(3, dtype=torch.float64)
    spec, rotated = {}, []
    for j, (name, parent, offset, end) in enumerate(CMU_JOINTS):
        q_parent = frames_of[parent] if parent else eye
        q = frames_of[name]
        offset = q_parent.T @ torch.tensor(offset, dtype=torch.float64)
        end = None if end is None else q.T @ torch.tensor(end, dtype=torch.float64)
        spec[name] = (offset.tolist(), None if end is None else end.tolist())
        rotated.append(q_parent.T @ local[:, j] @ q)
    return torch.stack(rotated, dim=1), spec


def channel_frames(local: torch.Tensor, order: str = CMU_ORDER) -> list[dict]:
    angles = roma.rotmat_to_euler(order, local, degrees=True)  # (F, J, 3)
    return [{name: {f"{axis}rotation": float(angles[f, j, k]) for k, axis in enumerate(order)}
             for j, name in enumerate(NAMES)} for f in range(len(local))]


REFERENCE = '[reference]\nframe = 0\npose = "t-pose"\n'


def with_reference(tmp_path: Path, text: str = REFERENCE) -> Path:
    return write(tmp_path / "reference.toml", CMU_MAPPING.read_text() + "\n" + text)


def angle_deg(p: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """The angle between rotations, from the chord |p - q| = 2 sin(angle / 4) (acos of the dot
    product would turn float32 rounding into 0.04 degrees)."""
    p, q = p.double(), q.double()
    q = torch.where((p * q).sum(-1, keepdim=True) < 0, -q, q)
    return torch.rad2deg(4 * torch.arcsin(((p - q).norm(dim=-1) / 2).clamp(max=1.0)))


def test_randomly_rotated_joint_frames_import_to_the_same_poses(tmp_path, fake_template):
    """The invariance test of issue 11: each joint's frame turned at random (offsets, End Sites
    and channels re-expressed so that every world position is unchanged), imported with the
    mapping's reference frame, gives the canonical poses of the world-aligned file within 0.1
    degree (measured: at most 2e-4 over ten seeds of 40 frames)."""
    local = random_motion(40, seed=1)
    frames_of = dict(zip(NAMES, random_rotations(len(NAMES), seed=2), strict=True))
    rotated, spec = rotated_frames(local, frames_of)
    offsets = {name: offset for name, _, offset, _ in CMU_JOINTS}
    np.testing.assert_allclose(world_positions(rotated, {n: spec[n][0] for n in NAMES}),
                               world_positions(local, offsets), atol=1e-9)
    mapping = with_reference(tmp_path)
    plain = write(tmp_path / "plain.bvh", bvh_text(channel_frames(local)))
    turned = write(tmp_path / "turned.bvh", bvh_text(channel_frames(rotated), spec=spec))
    [(_, expected)] = bvh_clips(plain, mapping, fake_template)
    [(_, found)] = bvh_clips(turned, mapping, fake_template)
    error = angle_deg(found, expected)
    assert error.max() <= 0.1, f"largest error {error.max():.4f} degrees"
    # The poses move: a test of equal identities would prove nothing.
    assert angle_deg(expected[1:], expected[:1]).mean() > 10.0
    # On a world-aligned T-pose file the reference frame and the rest offsets agree (the feet
    # apart: the T-pose keeps Anny's rest foot, the rest offsets turn it onto the source toes).
    [(_, from_rest)] = bvh_clips(plain, CMU_MAPPING, fake_template)
    feet = [CANONICAL_JOINTS.index(f) for f in ("foot.L", "foot.R")]
    others = [j for j in range(len(CANONICAL_JOINTS)) if j not in feet]
    assert angle_deg(from_rest[:, others], expected[:, others]).max() <= 0.1


def local_axis_export(local: torch.Tensor, seed: int):
    """The game-engine convention: every joint's frame has its main child's offset along +X (a
    random twist about it), head and hand End Sites of zero length."""
    twists = random_rotations(len(NAMES), seed)
    rest = world_positions(torch.eye(3, dtype=torch.float64).expand(1, len(NAMES), 3, 3),
                           {name: offset for name, _, offset, _ in CMU_JOINTS})[0]
    frames_of = {}
    for j, name in enumerate(NAMES):
        moving = [c for c in CHILDREN[name] if rest[NAMES.index(c)].sub(rest[j]).norm() > 1e-6]
        if moving:
            along = rest[NAMES.index(moving[0])] - rest[j]
            turn = roma.rotvec_to_rotmat(torch.tensor([1.0, 0, 0], dtype=torch.float64)
                                         * float(torch.rand(1, generator=torch.Generator()
                                                            .manual_seed(seed + j)) * 6))
            frames_of[name] = rotation_between(torch.tensor([1.0, 0, 0], dtype=torch.float64),
                                               along) @ turn
        else:
            frames_of[name] = twists[j]
    rotated, spec = rotated_frames(local, frames_of)
    for name in ("Head", "LeftHandIndex1", "RightHandIndex1", "LThumb", "RThumb"):
        spec[name] = (spec[name][0], [0.0, 0.0, 0.0])
    return rotated, spec


def test_a_local_axis_skeleton_is_refused_without_a_reference(tmp_path, fake_template):
    local = random_motion(5, seed=3)
    rotated, spec = local_axis_export(local, seed=4)
    export = write(tmp_path / "export.bvh", bvh_text(channel_frames(rotated), spec=spec))
    with pytest.raises(ValueError) as error:
        bvh_clips(export, CMU_MAPPING, fake_template)
    message = str(error.value)
    assert "[reference]" in message and 'pose = "t-pose"' in message
    assert str(export) in message and "\n" not in message
    # With the reference frame it imports, and right.
    [(_, found)] = bvh_clips(export, with_reference(tmp_path), fake_template)
    plain = write(tmp_path / "plain.bvh", bvh_text(channel_frames(local)))
    [(_, expected)] = bvh_clips(plain, with_reference(tmp_path), fake_template)
    assert angle_deg(found, expected).max() <= 0.1


@pytest.mark.parametrize("spec, message", [
    ({"Head": ((0, 1.5, 0), (0, 0, 0))}, "zero length in the rest pose (Head)"),
    ({name: ((abs(sum(offset)) or 0.0, 0, 0), None if end is None else (1.0, 0, 0))
      for name, _, offset, end in CMU_JOINTS}, "lie along one line"),
])
def test_degenerate_zero_poses_name_the_option(tmp_path, fake_template, spec, message):
    bvh = write(tmp_path / "degenerate.bvh", bvh_text([{}], spec=spec))
    with pytest.raises(ValueError) as error:
        bvh_clips(bvh, CMU_MAPPING, fake_template)
    assert message in str(error.value) and "[reference]" in str(error.value)


def test_a_lying_zero_pose_is_refused(tmp_path, fake_template):
    # The right skeleton with the wrong up axis: the spine lies along the forward axis.
    mapping = write(tmp_path / "lying.toml", CMU_MAPPING.read_text().replace(
        'up = "y"\nforward = "z"', 'up = "z"\nforward = "-y"'))
    with pytest.raises(ValueError, match="not upright"):
        bvh_clips(write(tmp_path / "clip.bvh", GOOD), mapping, fake_template)


def test_reference_poses_and_the_heading_of_the_reference_frame(tmp_path, fake_template):
    """An A-pose reference frame: its arms come out 45 degrees down (the fake template's own
    rest), and a character turned 90 degrees at the reference frame changes nothing."""
    local = random_motion(6, seed=5)
    a_pose = {"LeftArm": -45.0, "RightArm": 45.0}  # about the source's forward axis (Z)
    for name, degrees in a_pose.items():
        local[0, NAMES.index(name)] = roma.rotvec_to_rotmat(
            torch.tensor([0, 0, np.radians(degrees)], dtype=torch.float64))
    mapping = with_reference(tmp_path, '[reference]\npose = "a-pose"\n')
    plain = write(tmp_path / "apose.bvh", bvh_text(channel_frames(local)))
    [(_, quats)] = bvh_clips(plain, mapping, fake_template)
    for joint in ("upperarm01.L", "lowerarm01.R", "spine03", "head"):
        same_rotation(quats[0, CANONICAL_JOINTS.index(joint)], torch.tensor([1.0, 0, 0, 0]))
    turned = local.clone()
    turned[:, 0] = roma.rotvec_to_rotmat(torch.tensor([0, np.pi / 2, 0],
                                                      dtype=torch.float64)) @ local[:, 0]
    [(_, from_turned)] = bvh_clips(write(tmp_path / "turned.bvh",
                                         bvh_text(channel_frames(turned))), mapping, fake_template)
    assert angle_deg(from_turned, quats).max() <= 0.1


@pytest.mark.parametrize("text, message", [
    ('[reference]\npose = "y-pose"\n', "reference pose must be one of"),
    ('[reference]\nframe = -1\n', "frame number >= 0"),
    ('[reference]\nframes = 0\n', "takes pose, frame and clip"),
    ('[reference]\nframe = 9\n', "frame 9 is past the end"),
    ('[reference]\nclip = "nope"\n', "clip 'nope' is not among"),
])
def test_bad_reference_is_a_clear_error(tmp_path, fake_template, text, message):
    with pytest.raises(ValueError, match=message):
        bvh_clips(write(tmp_path / "clip.bvh", GOOD), with_reference(tmp_path, text),
                  fake_template)


def test_reference_clip_serves_every_clip(tmp_path, fake_template):
    folder = tmp_path / "clips"
    folder.mkdir()
    local = random_motion(4, seed=6)
    write(folder / "tpose.bvh", bvh_text(channel_frames(local[:1])))
    write(folder / "moves.bvh", bvh_text(channel_frames(local[1:])))
    mapping = with_reference(tmp_path, '[reference]\nclip = "tpose"\n')
    clips = dict(bvh_clips(folder, mapping, fake_template))
    [(_, whole)] = bvh_clips(write(tmp_path / "whole.bvh", bvh_text(channel_frames(local))),
                             with_reference(tmp_path), fake_template)
    assert angle_deg(clips["moves"], whole[1:]).max() <= 0.1


def test_resampling_slerps_each_joint_and_keeps_whole_ratios_exact():
    """A joint turning at a constant 90 degrees a second, at 60 fps: 30 fps keeps every other
    frame exactly, 45 fps lands between frames on the same constant turn."""
    from model.data.retarget import resample
    from model.rotations import axis_angle_to_quat

    times = torch.arange(61, dtype=torch.float64) / 60
    axis = torch.tensor([0.3, -0.5, 0.8], dtype=torch.float64)
    axis = axis / axis.norm()
    quats = axis_angle_to_quat(times[:, None] * np.radians(90) * axis)[:, None].repeat(1, 2, 1)
    half = resample(quats, 1 / 60, 30)
    assert torch.equal(half, quats[::2])
    other = resample(quats, 1 / 60, 45)
    assert other.shape == (46, 2, 4)
    expected = axis_angle_to_quat((torch.arange(46, dtype=torch.float64) / 45)[:, None]
                                  * np.radians(90) * axis)[:, None]
    assert angle_deg(other, expected.expand_as(other)).max() < 1e-6
