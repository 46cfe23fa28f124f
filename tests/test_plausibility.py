"""The plausibility check that the prior's samples pass: the same answers as the evaluation's
full-skeleton checks, and redraws that depend on nothing but the sample's own attempts."""

import numpy as np
import torch

from model import realism
from model.plausibility import PlausibilityCheck, learned_limits, redraw_implausible
from model.rig import CANONICAL_JOINTS, Rig
from model.rotations import axis_angle_to_quat, matrix_to_quat, quat_to_axis_angle, quat_to_matrix


def random_rotations(count: int, scale: float, seed: int = 0) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    rotvecs = torch.randn(count, len(CANONICAL_JOINTS), 3, generator=generator) * scale
    return quat_to_matrix(axis_angle_to_quat(rotvecs))


def test_check_agrees_with_full_skeleton_capsules_and_limits(tiny_shapes):
    names = [str(n) for n in tiny_shapes.template["bone_names"]]
    rig = Rig.from_assets(tiny_shapes.template, names)
    heads = torch.from_numpy(tiny_shapes.bone_heads[0])
    vertices = torch.from_numpy(np.array(tiny_shapes.vertices[0]))
    train = random_rotations(500, 0.3, seed=1)
    check = PlausibilityCheck(learned_limits(train), rig, heads, vertices)

    poses = random_rotations(400, 0.6, seed=2)  # wild enough that both checks fire often
    capsules = realism.build_capsules(names, heads, vertices)
    # The references in float64, as the kernel computes: in float32 a pose within a rounding
    # of a threshold (a joint 1e-7 rad from its limit) could go either way, depending on the
    # order of operations and the CPU's vector path, not on the check.
    quats = matrix_to_quat(poses.double())
    full_heads = rig.posed_heads(heads.double()[None].expand(len(poses), -1, -1), quats)
    expected_penetration = capsules.penetrating(full_heads)
    assert 0.05 < expected_penetration.double().mean() < 0.95
    assert torch.equal(check.penetrating(poses), expected_penetration)

    low, high = realism.rotation_limits(rotvecs(train), margin_rad=float(np.deg2rad(5.0)))
    expected_beyond = realism.beyond_limits(rotvecs(poses.double()), low.double(), high.double())
    assert 0.05 < expected_beyond.double().mean() < 1.0
    assert torch.equal(check.beyond_limits(poses), expected_beyond)
    assert not check.beyond_limits(train).any()


def rotvecs(rotations: torch.Tensor) -> torch.Tensor:
    return quat_to_axis_angle(matrix_to_quat(rotations))


def test_redraws_keep_the_first_passing_attempt_of_each_row():
    # Row r passes from attempt r % 3 on; its value records the attempt it was drawn at.
    def draw(rows: torch.Tensor, attempt: int) -> torch.Tensor:
        return torch.stack([rows.double(), torch.full_like(rows, attempt).double()], 1)

    def implausible(samples: torch.Tensor) -> torch.Tensor:
        return samples[:, 1] < samples[:, 0] % 3

    samples = redraw_implausible(draw, implausible, 10)
    assert samples[:, 1].tolist() == [r % 3 for r in range(10)]
    # A row that never passes keeps its last draw.
    stuck = redraw_implausible(draw, lambda s: torch.ones(len(s), dtype=torch.bool), 4, redraws=2)
    assert stuck[:, 1].tolist() == [2, 2, 2, 2]
