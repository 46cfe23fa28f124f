"""Reference frames are checked (issue 24): a [reference] frame whose limbs point away from the
named pose is refused, naming the worst bones and their angles; one that shows it imports."""

import re
from pathlib import Path

import pytest

from model.data.bvh import bvh_clips
from model.data.retarget import REFERENCE_BOUND_DEG

# A small world-aligned skeleton in a T-pose: Y-up, facing +Z, its left at +X.
# (name, parent, offset, End Site)
JOINTS = [
    ("Hips", None, (0, 0, 0), None),
    ("LeftUpLeg", "Hips", (1.5, -1.5, 0), None),
    ("LeftLeg", "LeftUpLeg", (0, -7, 0), (0, -7, 0)),
    ("RightUpLeg", "Hips", (-1.5, -1.5, 0), None),
    ("RightLeg", "RightUpLeg", (0, -7, 0), (0, -7, 0)),
    ("Spine", "Hips", (0, 2, 0), None),
    ("Chest", "Spine", (0, 4, 0), None),
    ("Head", "Chest", (0, 2, 0), (0, 1.5, 0)),
    ("LeftArm", "Chest", (3.4, 0, 0), None),
    ("LeftForeArm", "LeftArm", (5.4, 0, 0), (4.0, 0, 0)),
    ("RightArm", "Chest", (-3.4, 0, 0), None),
    ("RightForeArm", "RightArm", (-5.4, 0, 0), (-4.0, 0, 0)),
]
MAPPING = """
[axes]
up = "y"
forward = "z"

[joints]
Hips = "root"
Spine = ["spine05", "spine03"]
Chest = "spine01"
Head = "head"
LeftArm = "upperarm01.L"
LeftForeArm = "lowerarm01.L"
RightArm = "upperarm01.R"
RightForeArm = "lowerarm01.R"
LeftUpLeg = "upperleg01.L"
LeftLeg = "lowerleg01.L"
RightUpLeg = "upperleg01.R"
RightLeg = "lowerleg01.R"

[reference]
frame = 0
pose = "{pose}"
"""


def bvh_text(frames: list[dict[str, float]]) -> str:
    """Each frame gives {joint: Z rotation in degrees} (about the forward axis), zeros elsewhere;
    the root also has a Y rotation, `Hips.y`."""
    children = {name: [c for c, p, *_ in JOINTS if p == name] for name, *_ in JOINTS}

    def joint(name: str, depth: int) -> list[str]:
        _, parent, offset, end = next(j for j in JOINTS if j[0] == name)
        channels = ("Xposition Yposition Zposition " if parent is None else "") + \
            "Zrotation Xrotation Yrotation"
        lines = [f"{'ROOT' if parent is None else 'JOINT'} {name}", "{",
                 f"OFFSET {' '.join(map(str, offset))}",
                 f"CHANNELS {len(channels.split())} {channels}"]
        for child in children[name]:
            lines += joint(child, depth + 1)
        if end is not None:
            lines += ["End Site", "{", f"OFFSET {' '.join(map(str, end))}", "}"]
        return lines + ["}"]

    rows = []
    for frame in frames:
        values = []
        for name, parent, *_ in JOINTS:
            values += [0.0] * (3 if parent is None else 0)
            values += [frame.get(name, 0.0), 0.0, frame.get(f"{name}.y", 0.0)]
        rows.append(" ".join(f"{v:.6f}" for v in values))
    return "\n".join(["HIERARCHY", *joint("Hips", 0), "MOTION", f"Frames: {len(frames)}",
                      "Frame Time: 0.033333", *rows]) + "\n"


def import_clip(tmp_path: Path, template: dict, frames: list[dict], pose: str = "t-pose"):
    mapping = tmp_path / "mapping.toml"
    mapping.write_text(MAPPING.format(pose=pose))
    clip = tmp_path / "clip.bvh"
    clip.write_text(bvh_text(frames))
    return bvh_clips(clip, mapping, template)


def arms(degrees: float, turned: float = 0.0) -> dict[str, float]:
    """Both arms lowered by `degrees` from the T-pose, the character turned by `turned`."""
    return {"LeftArm": -degrees, "RightArm": degrees, "Hips.y": turned}


@pytest.mark.parametrize("lowered", [70.0, 30.0])
def test_a_reference_frame_off_the_named_pose_is_refused(tmp_path, fake_template, lowered):
    """Issue 24's defect: arms 65-75 degrees from the T-pose were taken on trust."""
    with pytest.raises(ValueError) as error:
        import_clip(tmp_path, fake_template, [arms(lowered), {}])
    message = str(error.value)
    assert "does not show the t-pose" in message and "frame 0" in message
    assert "'Making a reference frame'" in message and "\n" not in message
    named = dict(re.findall(r"(upperarm01\.[LR]) \(\w+\) (\d+)", message))
    assert set(named) == {"upperarm01.L", "upperarm01.R"}  # the worst bones, the arms
    assert all(abs(int(angle) - lowered) <= 1 for angle in named.values())
    assert "lowerleg" not in message and "upperleg" not in message  # the legs are fine


def test_a_reference_frame_within_the_bound_imports(tmp_path, fake_template):
    """Arms 10 degrees down, the character turned 90 degrees: the heading is not an error."""
    [(_, quats)] = import_clip(tmp_path, fake_template, [arms(10.0, turned=90.0), {}])
    assert quats.shape == (2, 20, 4)
    assert REFERENCE_BOUND_DEG < 45  # an A-pose is not taken for a T-pose


def test_an_a_pose_reference_is_checked_against_the_a_pose(tmp_path, fake_template):
    import_clip(tmp_path, fake_template, [arms(45.0), {}], pose="a-pose")
    with pytest.raises(ValueError, match=r"does not show the a-pose: 4 limb bones"):
        import_clip(tmp_path, fake_template, [arms(0.0), {}], pose="a-pose")


def test_the_bound_is_stated_in_the_docs():
    docs = (Path(__file__).resolve().parents[1] / "docs" / "bvh.md").read_text()
    assert "## Making a reference frame" in docs
    assert f"{REFERENCE_BOUND_DEG:g} degrees" in docs
