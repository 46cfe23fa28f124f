"""The shape and pose data sets, the rig and skinning."""

import numpy as np
import pytest
import torch

from model.data.__main__ import main as data_cli
from model.data.poses import deepmimic_clips
from model.data.shapes import build_shapes, template_assets
from model.measure import measurements
from model.rig import CANONICAL_JOINTS, Rig, mirror_poses
from model.rotations import quat_to_matrix

TINY = 48


def rig_of(template) -> Rig:
    return Rig.from_assets(template, template["bone_names"])


def test_shapes_have_template_topology_in_metres(tiny_shapes):
    meta = tiny_shapes.meta
    assert tiny_shapes.vertices.shape == (TINY, 13718, 3)
    assert tiny_shapes.vertices.dtype == np.float32
    assert tiny_shapes.template["faces"].shape == (27420, 3)
    assert tiny_shapes.bone_heads.shape == (TINY, 104, 3)
    heights = tiny_shapes.params["height_m"]
    assert np.all((heights > 1.2) & (heights < 2.2)), heights
    assert meta["count"] == TINY and meta["bone_count"] == 104


def test_splits_are_disjoint_and_cover_everything(tiny_shapes):
    parts = [set(tiny_shapes.split(s).tolist()) for s in ("train", "val", "test")]
    assert sum(map(len, parts)) == TINY
    assert set.union(*parts) == set(range(TINY))
    assert all(len(parts[0] & p) == 0 for p in parts[1:])


def test_same_seed_same_bodies(anny_model, tiny_shapes, tmp_path):
    # Same parameters, and the same vertices to float rounding: anny's sums may round in another
    # order when an earlier test left torch on a different number of threads, so the bytes (the
    # fingerprint) can differ in the last bit.
    from model.data.shapes import ShapeData

    build_shapes(TINY, seed=3, out=tmp_path / "again", model=anny_model)
    again = ShapeData(tmp_path / "again")
    assert np.array_equal(again.params["local_changes"], tiny_shapes.params["local_changes"])
    np.testing.assert_allclose(again.vertices, tiny_shapes.vertices, atol=1e-6, rtol=0)
    other = build_shapes(TINY, seed=4, out=tmp_path / "other", model=anny_model)
    assert other["fingerprint"] != tiny_shapes.meta["fingerprint"]


def test_local_changes_are_symmetric_by_default(tiny_shapes):
    labels = list(tiny_shapes.params["local_change_labels"])
    local = tiny_shapes.params["local_changes"]
    pairs = [(labels.index(n), labels.index("r-" + n[2:])) for n in labels if n.startswith("l-")
             and "r-" + n[2:] in labels]
    assert len(pairs) > 50
    left, right = zip(*pairs, strict=True)
    np.testing.assert_array_equal(local[:, left], local[:, right])
    assert np.abs(local).max() > 0.05  # the changes are really there


def test_measurements_match_anny(anny_model, tiny_shapes):
    from anny import Anthropometry

    vertices = torch.from_numpy(np.array(tiny_shapes.vertices[:4]))
    expected = Anthropometry(anny_model)(vertices)
    ours = measurements(vertices, torch.from_numpy(tiny_shapes.template["faces"]).long(),
                        torch.from_numpy(tiny_shapes.template["waist_loop"]).long())
    torch.testing.assert_close(ours["height_m"], expected["height"])
    torch.testing.assert_close(ours["waist_m"], expected["waist_circumference"])
    torch.testing.assert_close(ours["mass_kg"], expected["mass"], rtol=1e-4, atol=1e-3)


@pytest.mark.slow
def test_regressor_predicts_test_bone_heads(anny_model, tmp_path):
    meta = build_shapes(160, seed=1, out=tmp_path / "shapes", model=anny_model)
    assert meta["regressor_error_mm"]["mean"] < 3.0, meta["regressor_error_mm"]


def test_count_zero_is_a_clear_error(capsys):
    assert data_cli(["shapes", "--count", "0", "--out", "/tmp/never"]) == 2
    assert "count must be at least 1" in capsys.readouterr().err


def test_poses_are_unit_quaternions_split_by_clip(tiny_poses):
    quats = tiny_poses.quats
    assert quats.shape == (3240, len(CANONICAL_JOINTS), 4)  # 1,620 frames and their mirrors
    np.testing.assert_allclose(np.linalg.norm(quats, axis=-1), 1.0, atol=1e-5)
    clips_of = {s: set(tiny_poses.clip[tiny_poses.split(s)]) for s in ("train", "val", "test")}
    assert all(clips_of.values())
    assert not (clips_of["train"] & clips_of["test"]) and not (clips_of["train"] & clips_of["val"])
    assert tiny_poses.mirrored.sum() == len(quats) // 2


def test_mirroring_twice_is_identity(tiny_poses):
    quats = torch.from_numpy(tiny_poses.quats[:200])
    once = mirror_poses(quats)
    assert not torch.allclose(once, quats)
    torch.testing.assert_close(mirror_poses(once), quats)


def test_mirror_of_left_arm_raise_is_right_arm_raise(tiny_shapes):
    rig, heads = rig_of(tiny_shapes.template), torch.from_numpy(tiny_shapes.bone_heads[:1])
    quats = torch.zeros(1, len(CANONICAL_JOINTS), 4)
    quats[..., 0] = 1.0
    quats[0, CANONICAL_JOINTS.index("upperarm01.L")] = torch.tensor([0.9238795, 0, -0.3826834, 0])
    names = list(tiny_shapes.template["bone_names"])

    def hand_height(q, side):
        posed = rig.posed_heads(heads, q)
        return posed[0, names.index(f"wrist.{side}"), 2].item()

    raised, mirrored = hand_height(quats, "L"), hand_height(mirror_poses(quats), "R")
    assert raised > hand_height(quats, "R") + 0.1  # the left hand went up
    assert mirrored == pytest.approx(raised, abs=1e-5)


def rest_bodies(tiny_shapes, count: int):
    """The data set's rig, its first `count` rest bodies and heads, and identity poses."""
    rest = torch.from_numpy(np.array(tiny_shapes.vertices[:count]))
    heads = torch.from_numpy(tiny_shapes.bone_heads[:count])
    identity = torch.zeros(count, len(CANONICAL_JOINTS), 4)
    identity[..., 0] = 1.0
    return rig_of(tiny_shapes.template), rest, heads, identity


def test_skinning_with_identity_returns_rest(tiny_shapes):
    rig, rest, heads, identity = rest_bodies(tiny_shapes, 3)
    posed = rig.skin(rest, heads, identity, on_ground=False)
    torch.testing.assert_close(posed, rest, atol=1e-5, rtol=0)
    grounded = rig.skin(rest, heads, identity)
    torch.testing.assert_close(grounded[..., 2].amin(-1), torch.zeros(3), atol=1e-6, rtol=0)


def test_root_tilt_moves_the_body_rigidly(tiny_shapes):
    rig, rest, heads, quats = rest_bodies(tiny_shapes, 1)
    quats[0, 0] = torch.tensor([0.7071068, 0.7071068, 0.0, 0.0])  # lie down: 90 deg about X
    posed = rig.skin(rest, heads, quats, on_ground=False)
    rotation = quat_to_matrix(quats[0, 0])
    root = heads[0, 0]
    expected = (rest[0] - root) @ rotation.T + root
    torch.testing.assert_close(posed[0], expected, atol=1e-5, rtol=0)


def test_deepmimic_rest_frame_hangs_the_arms_down(tiny_shapes):
    clips = dict(deepmimic_clips(tiny_shapes.template))
    assert len(clips) == 15
    assert sum(len(c) for c in clips.values()) == 1620
    # A pose whose source quaternions are all identity: DeepMimic's rest, arms straight down.
    rest_quats = torch.zeros(1, 13, 4)
    rest_quats[..., 0] = 1.0
    from model.data.poses import (
        DEEPMIMIC_FORWARD,
        DEEPMIMIC_MAPPING,
        DEEPMIMIC_UP,
        deepmimic_skeleton,
    )
    from model.data.retarget import Retargeter, axes_matrix

    template = tiny_shapes.template
    retarget = Retargeter(deepmimic_skeleton(), DEEPMIMIC_MAPPING,
                          axes_matrix(DEEPMIMIC_UP, DEEPMIMIC_FORWARD),
                          list(template["bone_names"]),
                          template["bone_parents"], template["template_bone_heads"])
    quats = retarget(rest_quats)
    rig, heads = rig_of(template), torch.from_numpy(template["template_bone_heads"])[None]
    posed = rig.posed_heads(heads, quats)
    names = list(template["bone_names"])
    for side in "LR":
        arm = (posed[0, names.index(f"lowerarm01.{side}")]
               - posed[0, names.index(f"upperarm01.{side}")])
        assert (arm / arm.norm())[2] < -0.99  # straight down
    # The anny template itself holds its arms out at about 45 degrees.
    arm = heads[0, names.index("lowerarm01.L")] - heads[0, names.index("upperarm01.L")]
    assert (arm / arm.norm())[2] > -0.9


def test_template_assets_are_consistent(anny_model):
    assets = template_assets(anny_model)
    assert assets["skin_indices"].shape == assets["skin_weights"].shape == (13718, 9)
    np.testing.assert_allclose(assets["skin_weights"].sum(1), 1.0, atol=1e-4)
    parents = assets["bone_parents"]
    assert parents[0] == -1 and np.all(parents[1:] < np.arange(1, len(parents)))
    assert set(CANONICAL_JOINTS) <= set(assets["bone_names"])
