"""Poses cleared of the body they are put on (issue 24, item 3): a served human's arm or leg that
sinks into its own torso or thighs is turned outward at the shoulder or hip until it clears, inside
the learned limits, row by row; the rest of the pose, and every pose that sinks nothing, keep
their bits. The slow test measures the outcome with anny's own detector."""

import numpy as np
import pytest
import torch

from model import interpenetration
from model.bundle import load_bundle
from model.humans import HumanModel, Poses, Shapes
from model.interpenetration import CLEARING_TURNS, LIMB_JOINTS, MIN_POINTS
from model.rig import CANONICAL_JOINTS
from model.rotations import quat_to_matrix
from service.generate import SampleJob, draw

from helpers import DEFAULT_BUNDLE

SEEDS = list(range(5000, 5040))


def rows(shapes: Shapes, index: list[int]) -> Shapes:
    return Shapes(shapes.codes[index], shapes.rest_vertices[index], shapes.bone_heads[index],
                  {k: v[index] for k, v in shapes.measurements.items()})


@pytest.fixture(scope="module")
def default_humans() -> HumanModel:
    return HumanModel(load_bundle(DEFAULT_BUNDLE))


@pytest.fixture(scope="module")
def drawn(default_humans):
    humans = default_humans
    shapes = humans.decode_shapes(humans.shape_codes_from_seeds(SEEDS))
    poses = humans.sample_poses(SEEDS)
    cleared, turns = humans.clear_of_bodies(shapes, poses)
    return shapes, poses, cleared, turns


def sunk_counts(humans, shapes: Shapes, poses: Poses) -> np.ndarray:
    """(B, limbs) sunk points of each limb of pose b on body b."""
    parents = humans.rig.canonical_tree()[0]
    profiles = interpenetration.body_profiles(
        humans.limb_layout, shapes.bone_heads[:, humans.rig.canonical_bones],
        shapes.rest_vertices, parents)
    rotations = quat_to_matrix(poses.quats.double()).numpy()
    inside = interpenetration.sunk_points(rotations, humans.limb_layout, profiles, parents)
    return interpenetration.sunk_limbs(inside, humans.limb_layout)


def test_sunk_limbs_are_turned_until_they_clear_and_the_rest_keep_their_bits(default_humans,
                                                                               drawn):
    shapes, poses, cleared, turns = drawn
    before, after = sunk_counts(default_humans, shapes, poses), sunk_counts(default_humans,
                                                                            shapes, cleared)
    sunk = before >= MIN_POINTS
    assert 0.2 < sunk.any(1).mean() < 1.0  # the bundle's draws do sink limbs, not all
    # a limb is turned exactly when it was sunk (a turn of 0 where no turn helps)
    assert not (turns[~torch.from_numpy(sunk)] != 0).any()
    assert set(turns.unique().tolist()) <= {0.0, *CLEARING_TURNS}
    # ... and ends clear, or with fewer points sunk
    assert (after[sunk] <= before[sunk]).all()
    assert (after[sunk] < MIN_POINTS).mean() > 0.8, (before[sunk], after[sunk])
    untouched = turns.abs().sum(1) == 0
    assert torch.equal(cleared.quats[untouched], poses.quats[untouched])
    assert torch.equal(cleared.codes, poses.codes)
    # only the turned limbs' joints move
    moved = (cleared.quats - poses.quats).abs().amax(-1) > 0  # (B, C)
    limb_joints = [CANONICAL_JOINTS.index(j) for j in LIMB_JOINTS]
    assert not moved[:, [c for c in range(len(CANONICAL_JOINTS)) if c not in limb_joints]].any()


def test_a_turn_swings_the_limb_away_from_the_body(default_humans, drawn):
    shapes, poses, cleared, turns = drawn
    humans = default_humans
    wrists = [humans.rig.bone_names.index(f"wrist.{side}") for side in "LR"]
    spine = humans.rig.bone_names.index("spine03")
    for index, limb in ((0, 0), (1, 2)):  # the left and right arms
        turned = turns[:, limb] > 0
        assert turned.sum() >= 3
        distances = []
        for p in (poses, cleared):
            heads = humans.rig.posed_heads(shapes.bone_heads[turned],
                                           p.quats[turned])
            offset = heads[:, wrists[index], :2] - heads[:, spine, :2]  # horizontal
            distances.append(offset.norm(dim=-1))
        assert (distances[1] > distances[0]).all(), distances


def test_a_pose_is_cleared_alike_alone_and_in_any_batch(default_humans, drawn):
    shapes, poses, cleared, _ = drawn
    picked = [7, 3, 21]
    alone = [default_humans.clear_of_bodies(rows(shapes, [i]), Poses(poses.codes[[i]],
                                                                      poses.quats[[i]]))[0]
             for i in picked]
    for i, one in zip(picked, alone, strict=True):
        assert torch.equal(one.quats[0], cleared.quats[i])


def test_the_service_serves_each_human_in_its_cleared_pose(default_humans, drawn):
    shapes, poses, cleared, turns = drawn
    [served] = draw(default_humans, [SampleJob(what="human", seed=SEEDS[0], count=8)])
    assert torch.equal(served.poses.quats, cleared.quats[:8])
    assert (turns[:8].abs().sum(1) > 0).any()
    [pose_alone] = draw(default_humans, [SampleJob(what="pose", seed=SEEDS[0], count=8)])
    assert torch.equal(pose_alone.poses.quats, poses.quats[:8])  # a pose alone: as drawn


@pytest.mark.slow
def test_anny_finds_fewer_served_humans_crossing_themselves(default_humans):
    pytest.importorskip("anny")
    from anny.utils.collision import SelfInterpenetrationModule

    from model.data.shapes import load_anny

    humans = default_humans
    seeds = list(range(6000, 6120))
    shapes = humans.decode_shapes(humans.shape_codes_from_seeds(seeds))
    bmi = shapes.measurements["mass_kg"] / shapes.measurements["height_m"] ** 2
    heavy = torch.argsort(bmi, descending=True)[:40].tolist()  # the heaviest third
    shapes = rows(shapes, heavy)
    poses = humans.sample_poses([seeds[i] for i in heavy])
    cleared, _ = humans.clear_of_bodies(shapes, poses)
    detector = SelfInterpenetrationModule(load_anny())

    def crossing(p: Poses) -> float:
        vertices = humans.pose_vertices(shapes, p)
        share = [float((detector.detect_self_intersections(v.float()) >= 0).float().mean())
                 for v in vertices]
        return float(np.mean(np.array(share) > 0.005))

    before, after = crossing(poses), crossing(cleared)
    # these 40: 25% as drawn, 5% cleared (bench/penetration.py, heavy tercile of seeds
    # 5000-5299: 53% and 3%)
    assert before >= 0.15 and after <= min(0.1, before / 2), (before, after)
