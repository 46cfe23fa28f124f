"""model.humans on the committed default bundle: the shortcuts of the decoding path."""

from pathlib import Path

import pytest
import torch

from model.bundle import load_bundle
from model.humans import HumanModel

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
