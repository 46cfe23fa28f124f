"""The realism metrics on toy sets with known answers."""

import math

import numpy as np
import pytest
import torch
from scipy.spatial import Delaunay

from model import realism


def cloud(n: int, dim: int = 8, seed: int = 0, shift: float = 0.0) -> torch.Tensor:
    return torch.randn(n, dim, generator=torch.Generator().manual_seed(seed)) + shift


def test_identical_sets_have_full_precision_recall_and_coverage():
    x = cloud(300)
    metrics = realism.distribution_metrics(x, x.clone(), k=5, bandwidth=1.0)
    assert metrics["precision"] == 1.0 and metrics["recall"] == 1.0
    assert metrics["coverage"] == 1.0
    assert metrics["density"] >= 1.0  # each point sits in its own ball and in its neighbours'
    # The unbiased estimate leaves out only the within-set diagonals, so for a set against
    # itself it falls a little below zero: -2 (1 - mean kernel) / (n - 1).
    assert -2.0 / 299 < metrics["mmd"] <= 0.0


def test_far_disjoint_sets_score_zero():
    real, fake = cloud(200, seed=1), cloud(200, seed=2, shift=100.0)
    metrics = realism.distribution_metrics(real, fake, k=5, bandwidth=1.0)
    assert [metrics[m] for m in ("precision", "recall", "density", "coverage")] == [0.0] * 4
    # No cross-set kernel mass: the MMD is the mean within-set kernel of both sets.
    assert metrics["mmd"] > 0.01


def test_two_samples_of_one_distribution_score_near_the_ideal():
    real, fake = cloud(1000, seed=3), cloud(1000, seed=4)
    metrics = realism.distribution_metrics(real, fake, k=5, bandwidth=realism.median_distance(real))
    for name in ("precision", "recall", "coverage"):
        assert metrics[name] > 0.85, name
    assert 0.8 < metrics["density"] < 1.2
    assert abs(metrics["mmd"]) < 0.01


def test_a_collapsed_generator_keeps_precision_and_loses_recall():
    real = cloud(1000, seed=5)
    collapsed = cloud(1000, seed=6) * 0.1  # all samples near the mode
    metrics = realism.distribution_metrics(real, collapsed, k=5, bandwidth=1.0)
    assert metrics["precision"] > 0.9
    assert metrics["recall"] < 0.1 and metrics["coverage"] < 0.3


def test_mmd_of_two_point_masses_is_known():
    a, b = torch.zeros(50, 3), torch.tensor([[3.0, 4.0, 0.0]]).expand(40, 3)  # 5 apart
    bandwidth = 2.0
    expected = 2.0 - 2.0 * math.exp(-25.0 / (2 * bandwidth**2))
    assert realism.mmd2(a, b, bandwidth) == pytest.approx(expected, rel=1e-9)


def test_knn_radii_exclude_the_point_itself():
    points = torch.tensor([[0.0], [1.0], [3.0], [7.0]])
    assert realism.knn_radii(points, 1).tolist() == [1.0, 1.0, 2.0, 4.0]
    assert realism.knn_radii(points, 2).tolist() == [3.0, 2.0, 3.0, 6.0]


def plane_mesh(n: int = 400, seed: int = 0, bump: float = 0.0):
    """A randomly triangulated unit square, tilted out of the axes, optionally bumpy."""
    rng = np.random.default_rng(seed)
    uv = rng.uniform(0, 1, (n, 2))
    faces = Delaunay(uv).simplices
    height = bump * rng.standard_normal(n)
    points = np.column_stack([uv, height])
    tilt = np.linalg.qr(rng.standard_normal((3, 3)))[0]
    vertices = torch.from_numpy(points @ tilt.T).float()[None]
    return vertices, torch.from_numpy(faces).long()


def test_a_flat_plane_has_zero_surface_noise_and_a_bumpy_one_does_not():
    vertices, faces = plane_mesh()
    laplacian = realism.umbrella_operator(faces, vertices.shape[1])
    flat = realism.surface_noise_mm(vertices, faces, laplacian)
    assert flat.abs().max().item() < 1e-3  # mm, float32 rounding on a metre-sized plane
    bumpy = realism.surface_noise_mm(*plane_mesh(bump=0.005)[:1], faces, laplacian)
    assert bumpy.mean().item() > 1.0


def test_umbrella_operator_rows_sum_to_zero():
    _, faces = plane_mesh(50)
    laplacian = realism.umbrella_operator(faces, 50).to_dense()
    assert torch.allclose(laplacian.sum(1), torch.zeros(50), atol=1e-6)
    assert torch.all(laplacian.diagonal() == 1.0)


def test_asymmetry_is_zero_for_a_mirror_symmetric_body_and_measures_a_shift():
    rng = np.random.default_rng(0)
    left = rng.uniform([0.1, -1, -1], [1, 1, 1], (100, 3))
    body = np.concatenate([left, left * [-1, 1, 1]])
    mirror = realism.mirror_index(body)
    assert np.array_equal(mirror[:100], np.arange(100, 200))
    vertices = torch.from_numpy(body).float()[None]
    assert realism.asymmetry_mm(vertices, torch.from_numpy(mirror)).item() == pytest.approx(0.0)
    moved = vertices.clone()
    moved[:, :100, 2] += 0.01  # the left side 1 cm up: every vertex is 1 cm from its twin
    assert realism.asymmetry_mm(moved, torch.from_numpy(mirror)).item() == pytest.approx(10.0,
                                                                                          rel=1e-4)


def test_segment_distances_of_known_configurations():
    def d(p0, p1, q0, q1):
        return realism.segment_distances(*(torch.tensor(x, dtype=torch.float64)
                                           for x in (p0, p1, q0, q1))).item()

    assert d([0, 0, 0], [1, 0, 0], [0.5, -1, 1], [0.5, 1, 1]) == pytest.approx(1.0)  # crossing
    assert d([0, 0, 0], [1, 0, 0], [0, 2, 0], [1, 2, 0]) == pytest.approx(2.0)  # parallel
    assert d([0, 0, 0], [1, 0, 0], [3, 0, 0], [4, 0, 0]) == pytest.approx(2.0)  # collinear gap
    assert d([0, 0, 0], [1, 0, 0], [2, 1, 0], [2, 5, 0]) == pytest.approx(math.sqrt(2))  # ends
    assert d([0, 0, 0], [0, 0, 0], [1, 1, 0], [1, -1, 0]) == pytest.approx(1.0)  # a point


def test_average_pairwise_distance_of_two_poses():
    points = torch.zeros(2, 4, 3)
    points[1, :, 0] = 0.5  # every joint half a metre away
    assert realism.average_pairwise_distance(points) == pytest.approx(0.5)


def test_rotation_limits_flag_only_what_leaves_the_box():
    train = torch.tensor([[[0.0, 0.0, 0.0]], [[1.0, -1.0, 0.5]]])
    low, high = realism.rotation_limits(train, margin_rad=0.1)
    inside = torch.tensor([[[1.05, -1.05, 0.2]]])
    outside = torch.tensor([[[0.5, 0.0, 0.7]]])
    assert realism.beyond_limits(torch.cat([inside, outside]), low, high).tolist() == [False, True]


def test_inside_ranges_needs_every_value_inside():
    values = {"a": torch.tensor([1.0, 2.0, 3.0]), "b": torch.tensor([0.0, 0.0, 9.0])}
    mask = realism.inside_ranges(values, {"a": (1.5, 3.0), "b": (-1.0, 1.0)})
    assert mask.tolist() == [False, True, False]


def test_capsules_pass_the_rest_pose_and_catch_limbs_through_the_body(tiny_shapes):
    from model.rig import CANONICAL_JOINTS, Rig
    from model.rotations import axis_angle_to_quat

    names = [str(n) for n in tiny_shapes.template["bone_names"]]
    rig = Rig.from_assets(tiny_shapes.template, names)
    heads = torch.from_numpy(tiny_shapes.bone_heads[0])
    vertices = torch.from_numpy(np.array(tiny_shapes.vertices[0]))
    capsules = realism.build_capsules(names, heads, vertices)
    assert torch.all(capsules.radii > 0.01) and torch.all(capsules.radii < 0.2)

    def posed(quats):
        return rig.posed_heads(heads[None].expand(len(quats), -1, -1), quats)

    rest = torch.zeros(1, len(CANONICAL_JOINTS), 4)
    rest[..., 0] = 1.0
    assert not capsules.penetrating(posed(rest)).item()
    # The left leg swung 45 degrees inwards about the front-back axis: its shin crosses the
    # right leg.
    crossed = rest.clone()
    crossed[0, CANONICAL_JOINTS.index("upperleg01.L")] = axis_angle_to_quat(
        torch.tensor([0.0, 0.25 * math.pi, 0.0]))
    assert capsules.penetrating(posed(crossed)).item()


def test_spread_along_directions_reads_scale_and_offset():
    generator = torch.Generator().manual_seed(0)
    real = torch.randn(20000, 4, generator=generator) * torch.tensor([4.0, 2.0, 1.0, 0.5])
    fake = torch.randn(20000, 4, generator=generator) * torch.tensor([4.0, 2.0, 1.0, 0.5])
    same = realism.spread_along_directions(real, fake)
    torch.testing.assert_close(same["spread"], torch.ones(4), atol=0.03, rtol=0)
    torch.testing.assert_close(same["shift"], torch.zeros(4), atol=0.03, rtol=0)
    narrow = realism.spread_along_directions(real, 0.5 * fake + torch.tensor([2.0, 0, 0, 0]))
    torch.testing.assert_close(narrow["spread"], torch.full((4,), 0.5), atol=0.03, rtol=0)
    assert abs(narrow["shift"][0].item()) == pytest.approx(0.5, abs=0.03)  # 2 / 4
    summary = realism.spread_summary(narrow)
    assert summary["spread_max"] < 0.55 and summary["shift_max"] == pytest.approx(0.5, abs=0.03)


def test_ks_statistic_of_known_samples():
    a = torch.arange(100.0)
    assert realism.ks_statistic(a, a) == 0.0
    assert realism.ks_statistic(a, a + 1000) == 1.0
    assert realism.ks_statistic(a, a + 25) == pytest.approx(0.25)


def test_tail_fractions_of_the_real_set_are_its_percentiles():
    generator = torch.Generator().manual_seed(0)
    height = 1.5 + 0.3 * torch.rand(10000, generator=generator)
    mass = 20 * height**2 * (1 + 0.3 * torch.rand(10000, generator=generator))
    real = {"height_m": height, "mass_kg": mass}
    tails = realism.tail_fractions(real, real)
    assert tails["bmi_above_p95"] == pytest.approx(0.05, abs=0.002)
    assert tails["bmi_below_p5"] == pytest.approx(0.05, abs=0.002)
    assert tails["short_heavy"] == pytest.approx(0.01, abs=0.004)  # independent: 0.1 x 0.1
    thin = realism.tail_fractions({"height_m": height, "mass_kg": mass * 0.5}, real)
    assert thin["bmi_above_p95"] == 0.0 and thin["bmi_below_p5"] > 0.9


def test_nearest_distances():
    points = torch.tensor([[0.0, 0.0], [3.0, 4.0]])
    reference = torch.tensor([[0.0, 1.0], [3.0, 0.0], [10.0, 10.0]])
    torch.testing.assert_close(realism.nearest_distances(points, reference),
                               torch.tensor([1.0, 4.0], dtype=torch.float64))
