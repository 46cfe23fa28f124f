"""The fast paths of decoding, measuring and converting poses, against the plain versions
(on the committed default bundle)."""

from pathlib import Path

import pytest
import roma
import torch

from model.bundle import load_bundle
from model.humans import HumanModel
from model.measure import BODY_DENSITY_KG_M3, volume_m3
from model.plausibility import REDRAWS
from model.rotations import euler_to_quat, quat_to_euler_xyz_deg, wxyz_to_xyzw

DEFAULT_BUNDLE = Path(__file__).parent.parent / "checkpoints" / "default"


@pytest.fixture(scope="module")
def humans():
    return HumanModel(load_bundle(DEFAULT_BUNDLE))


def test_bone_heads_from_coefficients_are_the_regressed_heads(humans):
    """The composed regressor gives the regressor's heads of the decoded bodies, computed in
    float64, more closely than regressing the float32 vertices does."""
    shapes = humans.decode_shapes(humans.shape_codes_from_seeds(list(range(16))))
    ae = humans.net.shape_ae
    with torch.no_grad():
        coefficients = ae.decoder(shapes.codes).double()
    exact_vertices = (coefficients * ae.coeff_std.double()) @ ae.basis.double() + ae.mean.double()
    exact = humans.bundle.regressor.double() @ exact_vertices.unflatten(1, (-1, 3))
    error = (shapes.bone_heads.double() - exact).abs().max()
    regressed = humans.bundle.regress_bone_heads(shapes.rest_vertices).double()
    assert error < 1e-6
    assert error < (regressed - exact).abs().max()


def reference_volume_m3(vertices: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """The signed tetrahedra summed in float64 with fancy-indexed gathers."""
    x, y, z = vertices.double().unbind(-1)
    (x0, x1, x2), (y0, y1, y2), (z0, z1, z2) = ([c[..., faces[:, i]] for i in range(3)]
                                                for c in (x, y, z))
    det = x0 * (y1 * z2 - z1 * y2) + y0 * (z1 * x2 - x1 * z2) + z0 * (x1 * y2 - y1 * x2)
    return det.sum(-1).abs() / 6.0


@pytest.mark.parametrize("count", [1, 5])
def test_volume_matches_the_gathers_and_a_body_keeps_its_bits_in_a_batch(humans, count):
    vertices = humans.decode_shapes(humans.shape_codes_from_seeds(list(range(count)))).rest_vertices
    reference = reference_volume_m3(vertices, humans.faces)
    volume = volume_m3(vertices, humans.faces)
    assert volume.dtype == torch.float32 and volume.shape == (count,)
    torch.testing.assert_close(volume.double(), reference, rtol=1e-7, atol=0)
    for i in range(count):
        assert torch.equal(volume_m3(vertices[i], humans.faces), volume[i])  # unbatched
    torch.testing.assert_close(humans.measure(vertices)["mass_kg"], volume * BODY_DENSITY_KG_M3)


def test_euler_angles_agree_with_roma_and_do_not_depend_on_the_batch():
    generator = torch.Generator().manual_seed(0)
    random = torch.nn.functional.normalize(torch.randn(10000, 4, generator=generator), dim=-1)
    locked = euler_to_quat("XYZ", torch.tensor([[10.0, 90.0, 30.0], [10.0, -90.0, 30.0],
                                                [180.0, 0.0, 0.0], [0.0, 0.0, 180.0],
                                                [-180.0, 90.0, 180.0], [0.0, 0.0, 0.0]]))
    for quats in (random, locked, -locked, torch.eye(4), random.view(-1, 20, 4)):
        expected = roma.unitquat_to_euler("XYZ", wxyz_to_xyzw(quats), degrees=True)
        angles = quat_to_euler_xyz_deg(quats)
        assert angles.shape == expected.shape
        difference = (angles - expected).abs()
        difference = torch.minimum(difference, 360.0 - difference)  # -180 and 180 are one angle
        assert difference.max() < 1e-4  # two float32 steps at 180 degrees
    # At gimbal lock every angle is decided the same way: exactly roma's angles.
    assert torch.equal(quat_to_euler_xyz_deg(locked),
                       roma.unitquat_to_euler("XYZ", wxyz_to_xyzw(locked), degrees=True))
    alone = torch.cat([quat_to_euler_xyz_deg(random[i:i + 1]) for i in range(0, 10000, 97)])
    assert torch.equal(alone, quat_to_euler_xyz_deg(random)[::97])


def test_pose_samples_pass_the_plausibility_check_and_keep_their_seed(humans):
    """Acrobatics fails the check on some first draws (5% of these with the default bundle):
    those seeds are drawn again from their own stream, so a seed gives the same pose alone and
    in any batch."""
    assert humans.plausibility is not None  # the default bundle carries its learned limits
    seeds = list(range(200))
    served = humans.pose_codes_from_seeds(seeds, categories=["acrobatics"])
    humans.pose_redraws = 0
    try:
        first = humans.pose_codes_from_seeds(seeds, categories=["acrobatics"])
    finally:
        humans.pose_redraws = REDRAWS
    with torch.no_grad():
        failing = humans.plausibility.implausible(humans.net.pose_ae.decode(first))
        assert not humans.plausibility.implausible(humans.net.pose_ae.decode(served)).any()
    assert 5 <= int(failing.sum()) < 150
    redrawn = failing.nonzero()[:, 0]
    kept = (~failing).nonzero()[:, 0]
    torch.testing.assert_close(served[kept], first[kept], rtol=0, atol=1e-6)
    assert (served[redrawn] - first[redrawn]).abs().amax(1).min() > 1e-3
    for seed in redrawn[:5].tolist():
        alone = humans.pose_codes_from_seeds([seed], categories=["acrobatics"])
        torch.testing.assert_close(alone[0], served[seed], rtol=0, atol=1e-6)


def test_sampled_poses_are_the_decoded_codes_bit_for_bit(humans):
    """`sample_poses` reuses the rotations the plausibility check decoded (redrawn rows
    included): the same bits as decoding the served codes again, alone or in a batch."""
    seeds = list(range(300, 364))
    for categories in (None, ["acrobatics"]):
        sampled = humans.sample_poses(seeds, categories=categories)
        decoded = humans.decode_poses(humans.pose_codes_from_seeds(seeds, categories=categories))
        assert torch.equal(sampled.codes, decoded.codes)
        assert torch.equal(sampled.quats, decoded.quats)
    alone = torch.cat([humans.sample_poses([s], categories=["acrobatics"]).quats
                       for s in seeds[:8]])
    assert torch.equal(alone, sampled.quats[:8])
