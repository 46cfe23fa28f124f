"""The ASF/AMC importer: per-bone axis frames, dof order, units, the root's order, the CMU files,
the committed compact CMU set and the default pose set's categories."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

import model.data
from model.data.__main__ import main
from model.data.asf import (
    AsfError,
    amc_paths,
    read_amc,
    read_asf,
    read_asf_amc,
    read_compact,
)
from model.data.bvh import read_mapping
from model.data.poses import CATEGORIES, CMU_COMPACT, clip_splits, read_categories
from model.rig import CANONICAL_JOINTS
from model.rotations import quat_to_matrix

MAPPINGS = Path(model.data.__file__).parent / "mappings"
CMU_ASF = MAPPINGS / "cmu-asf.toml"
RAW_CMU = Path(__file__).resolve().parents[1].parent / "shared" / "mocap" / "cmu"
needs_raw_cmu = pytest.mark.skipif(not RAW_CMU.is_dir(),
                                   reason=f"{RAW_CMU} is absent (a clone has no ../shared)")


def rot(axis: str, degrees: float) -> np.ndarray:
    c, s = np.cos(np.radians(degrees)), np.sin(np.radians(degrees))
    return {"x": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]),
            "y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
            "z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])}[axis]


def asf_text(bones: str, units: str = "  length 0.45\n  angle deg\n",
             root: str = "   order TX TY TZ RX RY RZ\n   axis XYZ\n", hierarchy: str = "") -> str:
    return (":version 1.10\n:name test\n:units\n  mass 1.0\n" + units
            + ":root\n" + root + "   position 0 0 0\n   orientation 0 0 0\n"
            + ":bonedata\n" + bones + ":hierarchy\n  begin\n" + hierarchy + "  end\n")


def bone(name: str, direction: str, length: float, axis: str, dof: str = "") -> str:
    return (f"  begin\n     id 1\n     name {name}\n     direction {direction}\n"
            f"     length {length}\n     axis {axis}\n" + (f"    dof {dof}\n" if dof else "")
            + "  end\n")


def write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def ends(motion, skeleton) -> dict[str, np.ndarray]:
    """(F, 3) world end of every bone, root at its AMC position: the known answers."""
    world = motion.skeleton.global_rotations(quat_to_matrix(motion.local_quats))
    heads = motion.skeleton.positions(world).numpy() + motion.root_positions[:, None]
    result = {}
    for i, b in enumerate(skeleton.bones):
        segment = torch.as_tensor(b.direction * b.length)
        result[b.name] = heads[:, i + 1] + (world[:, i + 1] @ segment).numpy()
    return result


# Two bones along +X: `upper` with its local frame turned 90 degrees about Z (its local x axis
# is world +Y), `lower` with world-aligned axes and the dofs in the order rz, rx.
TWO_BONES = asf_text(
    bone("upper", "1 0 0", 2.0, "0 0 90 XYZ", "rx")
    + bone("lower", "1 0 0", 1.0, "0 0 0 XYZ", "rz rx"),
    hierarchy="    root upper\n    upper lower\n")


def amc(frames: list[str], header: str = ":FULLY-SPECIFIED\n:DEGREES\n") -> str:
    return header + "".join(f"{k}\n{frame}" for k, frame in enumerate(frames, 1))


def test_axis_frames_turn_the_dofs(tmp_path):
    """rx of a bone whose axis frame is turned 90 degrees about Z turns about world +Y: the
    bone along +X goes to -Z. Zero values give the rest pose the directions draw."""
    asf = write(tmp_path / "t.asf", TWO_BONES)
    motion_file = write(tmp_path / "t_01.amc", amc([
        "root 0 0 0 0 0 0\nupper 0\nlower 0 0\n",
        "root 1 2 3 0 0 0\nupper 90\nlower 0 0\n"]))
    skeleton = read_asf(asf)
    motion = read_asf_amc(asf, motion_file, frame_rate=120)
    found = ends(motion, skeleton)
    np.testing.assert_allclose(found["upper"], [[2, 0, 0], [1, 2, 3 - 2]], atol=1e-9)
    np.testing.assert_allclose(found["lower"], [[3, 0, 0], [1, 2, 3 - 3]], atol=1e-9)
    assert motion.frame_time == pytest.approx(1 / 120)
    assert skeleton.metres_per_unit == pytest.approx(0.0254 / 0.45)


def test_dof_order_is_the_order_of_the_values_and_of_the_turns(tmp_path):
    """`dof rz rx` lists rz first in the AMC and turns about z first: M = Rx(b) Rz(a)."""
    asf = write(tmp_path / "t.asf", TWO_BONES)
    motion = read_asf_amc(asf, write(tmp_path / "t_01.amc", amc(
        ["root 0 0 0 0 0 0\nupper 0\nlower 30 50\n"])), frame_rate=120)
    lower = motion.skeleton.names.index("lower")
    np.testing.assert_allclose(quat_to_matrix(motion.local_quats[0, lower]).numpy(),
                               rot("x", 50) @ rot("z", 30), atol=1e-12)


def test_axis_order_and_radians(tmp_path):
    """`axis 10 20 30 ZYX` applies z first: C = Rx(10) Ry(20) Rz(30); `angle rad` reads the
    axis in radians; the bone turns by C M C^-1."""
    text = asf_text(bone("b", "0 1 0", 1.0, f"{np.radians(10)} {np.radians(20)} "
                         f"{np.radians(30)} ZYX", "ry"),
                    units="  length 1\n  angle rad\n", hierarchy="    root b\n")
    asf = write(tmp_path / "t.asf", text)
    motion = read_asf_amc(asf, write(tmp_path / "t_01.amc", amc(
        ["root 0 0 0 0 0 0\nb 40\n"])), frame_rate=30)
    c = rot("x", 10) @ rot("y", 20) @ rot("z", 30)
    np.testing.assert_allclose(quat_to_matrix(motion.local_quats[0, 1]).numpy(),
                               c @ rot("y", 40) @ c.T, atol=1e-12)


def test_root_order_and_radian_motion(tmp_path):
    """The root's `order` says where each value is and in what order the turns apply; an AMC
    marked :RADIANS has its angles in radians (positions untouched)."""
    text = asf_text(bone("b", "1 0 0", 1.0, "0 0 0 XYZ", "rx"), hierarchy="    root b\n",
                    root="   order RZ RX TX TY TZ RY\n   axis XYZ\n")
    asf = write(tmp_path / "t.asf", text)
    values = f"root {np.radians(30)} {np.radians(20)} 5 6 7 {np.radians(10)}\nb 0\n"
    motion = read_asf_amc(asf, write(tmp_path / "t_01.amc", amc(
        [values], header=":FULLY-SPECIFIED\n:RADIANS\n")), frame_rate=30)
    np.testing.assert_allclose(motion.root_positions, [[5, 6, 7]])
    np.testing.assert_allclose(quat_to_matrix(motion.local_quats[0, 0]).numpy(),
                               rot("y", 10) @ rot("x", 20) @ rot("z", 30), atol=1e-12)


def test_amc_fast_and_line_paths_agree(tmp_path):
    """A file whose frames list the bones in different orders takes the line-by-line path."""
    asf = write(tmp_path / "t.asf", TWO_BONES)
    skeleton = read_asf(asf)
    regular = read_amc(write(tmp_path / "a.amc", amc(
        ["root 0 0 0 1 2 3\nupper 4\nlower 5 6\n"] * 2)), skeleton)
    shuffled = read_amc(write(tmp_path / "b.amc", amc(
        ["root 0 0 0 1 2 3\nupper 4\nlower 5 6\n", "lower 5 6\nroot 0 0 0 1 2 3\nupper 4\n"])),
        skeleton)
    for name in regular:
        np.testing.assert_array_equal(regular[name], shuffled[name])


@pytest.mark.parametrize("text, message", [
    (TWO_BONES.replace("length 2.0", "length two"), "length needs 1 numbers"),
    (TWO_BONES.replace("  end\n  begin", "  begin", 1), "'begin' inside a bone"),
    (TWO_BONES.replace("0 0 90 XYZ", "0 0 90 XYY"), "permutation of XYZ"),
    (TWO_BONES.replace("dof rz rx", "dof rz rw"), "dof must list distinct tokens"),
    (TWO_BONES.replace("    upper lower\n", ""),
     "not reached from the root in the :hierarchy: lower"),
    (TWO_BONES.replace("    upper lower\n", "    upper lower elbow\n"), "'elbow', which is not"),
    (TWO_BONES.replace("length 0.45", "length 0"), ":units length must be a positive"),
    (TWO_BONES.replace("order TX TY TZ RX RY RZ", "order TX TY TZ RX RY"), ":root order"),
])
def test_malformed_asf_raises_a_clear_error(tmp_path, text, message):
    path = write(tmp_path / "bad.asf", text)
    with pytest.raises(AsfError) as error:
        read_asf(path)
    assert str(path) in str(error.value) and message in str(error.value)


@pytest.mark.parametrize("frames, message", [
    ("1\nroot 0 0 0 0 0 0\nupper 0 1\nlower 0 0\n", "upper has 2 values, its dof lists 1"),
    ("1\nroot 0 0 0 0 0 0\nupper x\nlower 0 0\n", "upper needs 1 numbers"),
    ("1\nroot 0 0 0 0 0 0\nwing 0\nlower 0 0\n", "'wing' is not a bone"),
    ("1\nroot 0 0 0 0 0 0\nlower 0 0\n", "no values for upper"),
    ("1\nroot 0 0 0 0 0 0\nupper 0\nlower 0 0\n3\nroot 0 0 0 0 0 0\nupper 0\nlower 0 0\n",
     "frame 3 after frame 1"),
    ("", "no frames"),
])
def test_malformed_amc_raises_a_clear_error(tmp_path, frames, message):
    skeleton = read_asf(write(tmp_path / "t.asf", TWO_BONES))
    path = write(tmp_path / "bad.amc", ":FULLY-SPECIFIED\n:DEGREES\n" + frames)
    with pytest.raises(AsfError) as error:
        read_amc(path, skeleton)
    assert str(path) in str(error.value) and message in str(error.value)


def test_cmu_asf_mapping_maps_every_canonical_joint():
    mapping = read_mapping(CMU_ASF)
    assert (mapping.up, mapping.forward, mapping.frame_rate) == ("y", "z", 120)
    assert sorted(t for chain in mapping.joints.values() for t in chain) == \
        sorted(CANONICAL_JOINTS)


def test_cli_builds_poses_from_asf(tmp_path, fake_template, capsys):
    """A tiny CMU-like skeleton through `python -m model.data poses --asf`."""
    from tests.test_bvh import fake_shape_data

    folder = tmp_path / "mocap" / "07"
    folder.mkdir(parents=True)
    asf = (RAW_CMU / "01" / "01.asf").read_text() if RAW_CMU.is_dir() else None
    if asf is None:
        pytest.skip("needs a CMU skeleton")
    write(folder / "07.asf", asf)
    skeleton = read_asf(folder / "07.asf")
    line = "".join(f"{b.name} {' '.join(['0'] * len(b.dofs))}\n" for b in skeleton.bones
                   if b.dofs)
    write(folder / "07_01.amc", amc([f"root 0 17 0 0 0 0\n{line}"] * 8))
    categories = write(tmp_path / "labels.toml", '[clips]\n"07_01" = "stand"\n')
    shapes = fake_shape_data(tmp_path / "shapes", fake_template)
    out = tmp_path / "poses"
    code = main(["poses", "--asf", str(tmp_path / "mocap"), "--mapping", str(CMU_ASF),
                 "--categories", str(categories), "--shapes", str(shapes), "--out", str(out)])
    assert code == 0, capsys.readouterr().err
    meta = json.loads((out / "meta.json").read_text())
    assert meta["frame_rate"] == 30 and meta["count"] == 2 * 2  # 8 frames at 120 fps: 2 at 30
    assert meta["categories"]["stand"]["frames"] == 2
    stored = np.load(out / "poses.npz")
    assert list(stored["category_names"]) == ["stand"]


# --- the real CMU files (../shared/mocap/cmu) and the committed compact set -----------------

@needs_raw_cmu
def test_raw_cmu_clips_parse_with_their_skeletons():
    pairs = amc_paths(RAW_CMU)
    assert len(pairs) == 28
    assert {asf.name for asf, _ in pairs} == {"01.asf", "02.asf", "03.asf"}
    skeleton = read_asf(RAW_CMU / "02" / "02.asf")
    assert len(skeleton.bones) == 30 and skeleton.length_unit == 0.45
    assert skeleton.bones[skeleton.names.index("lhumerus")].dofs == ["rx", "ry", "rz"]
    values = read_amc(RAW_CMU / "02" / "02_01.amc", skeleton)
    assert values["root"].shape == (343, 6) and values["ltibia"].shape == (343, 1)


@needs_raw_cmu
def test_raw_cmu_walk_keeps_its_feet_on_the_ground():
    """The known answer of real data: in a level walk (02_01) the lower foot stays on the floor
    and does not slide. Measured: it moves at 0.08 m/s (median); reading `dof rx ry rz` as
    intrinsic angles gives 0.33, ignoring the axis frames 0.21, inverting them 0.53."""
    asf = RAW_CMU / "02" / "02.asf"
    skeleton = read_asf(asf)
    motion = read_asf_amc(asf, RAW_CMU / "02" / "02_01.amc", frame_rate=120)
    found = ends(motion, skeleton)
    metres = skeleton.metres_per_unit
    lowest = np.minimum(found["lfoot"][:, 1], found["rfoot"][:, 1]) * metres
    assert np.percentile(lowest, 95) - np.percentile(lowest, 5) < 0.06
    planted = np.where((found["lfoot"][:, 1] < found["rfoot"][:, 1])[:, None], found["lfoot"],
                       found["rfoot"]) * metres
    speed = np.linalg.norm(np.diff(planted[:, [0, 2]], axis=0), axis=1) * 120
    assert np.median(speed) < 0.12
    head = found["head"][:, 1] * metres - lowest
    assert 1.45 < np.median(head) < 1.75  # the head's top bone end above the floor
    # The walk goes somewhere, and the left foot stays on the walker's left (up x forward).
    heading = motion.root_positions[-1] - motion.root_positions[0]
    heading[1] = 0.0
    assert np.linalg.norm(heading) * metres > 2.5  # 2.9 s at 1.2 m/s
    left = np.cross([0.0, 1.0, 0.0], heading / np.linalg.norm(heading))
    assert np.median((found["lfoot"] - found["rfoot"]) @ left) * metres > 0.05


@needs_raw_cmu
@pytest.mark.slow  # 28 raw clips read at 120 fps: 22 s
def test_compact_set_is_the_raw_clips_at_30_fps():
    raw = {amc.stem: (asf, amc) for asf, amc in amc_paths(RAW_CMU)}
    compact = read_compact(CMU_COMPACT)
    assert sorted(name for name, _, _ in compact) == sorted(raw)
    for name, _, motion in compact[::9]:
        asf, amc_file = raw[name]
        full = read_asf_amc(asf, amc_file, frame_rate=120)
        np.testing.assert_allclose(motion.local_quats, full.local_quats[::4], atol=1e-5)
        assert motion.frame_time == pytest.approx(1 / 30)


def test_compact_set_is_small_labelled_and_acknowledged():
    index = json.loads((CMU_COMPACT / "clips.json").read_text())
    assert len(index["clips"]) == 28 and index["frame_rate"] == 30
    size = sum(p.stat().st_size for p in CMU_COMPACT.iterdir())
    assert size < 12e6
    labels, everyday = read_categories(CATEGORIES)
    assert set(index["clips"]) <= set(labels)
    assert everyday == ["stand", "walk", "run", "gesture"]
    readme = (CMU_COMPACT.parent / "README.md").read_text()
    assert ("The data used in this project was obtained from mocap.cs.cmu.edu. The database was "
            "created with funding from NSF EIA-0196217.") in " ".join(readme.split())


def test_clip_splits_are_stratified_by_category():
    categories = {f"w{i}": "walk" for i in range(7)} | {f"r{i}": "run" for i in range(2)} | \
        {f"c{i}": "climb" for i in range(13)} | {f"s{i}": "stand" for i in range(3)}
    split = clip_splits(sorted(categories), seed=0, categories=categories)
    test = {categories[c] for c, s in split.items() if s == "test"}
    assert test == {"walk", "climb", "stand"}  # every category with three clips or more
    assert all(s == "train" for c, s in split.items() if categories[c] == "run")
    for category in ("walk", "climb", "stand", "run"):
        assert sum(1 for c, s in split.items() if categories[c] == category
                   and s == "train") >= 2
    assert sum(s == "val" for s in split.values()) == round(0.1 * len(categories))
    assert split == clip_splits(sorted(categories), seed=0, categories=categories)
