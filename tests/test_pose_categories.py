"""Pose categories: the service's pose_category on a bundle without categories (the committed
default until it is retrained), and the per-category evaluation's chunked k-NN metrics."""

from pathlib import Path

import pytest
import torch
from fastapi.testclient import TestClient

from model import realism
from model.evaluate import coverage_recall, knn_radii_chunked
from service.app import create_app
from service.settings import Settings

DEFAULT_BUNDLE = Path(__file__).parent.parent / "checkpoints" / "default"


def test_chunked_coverage_and_recall_are_realisms():
    generator = torch.Generator().manual_seed(0)
    real = torch.randn(300, 6, generator=generator, dtype=torch.float64)
    fake = torch.randn(2500, 6, generator=generator, dtype=torch.float64) * 1.3 + 0.2
    torch.testing.assert_close(knn_radii_chunked(fake, 5, chunk=256), realism.knn_radii(fake, 5))
    coverage, recall = coverage_recall(real, fake, 5)
    assert coverage == pytest.approx(realism.density_coverage(real, fake, 5)[1], abs=1e-12)
    assert recall == pytest.approx(realism.precision_recall(real, fake, 5)[1], abs=1e-12)
    assert 0.0 < recall < 1.0 and 0.0 < coverage <= 1.0


@pytest.fixture(scope="module")
def client():
    import time

    app = create_app(Settings(bundle=DEFAULT_BUNDLE, device="cpu"))
    with TestClient(app) as client:
        deadline = time.time() + 120
        while client.get("/readyz").status_code != 200:
            assert time.time() < deadline, "not ready"
            time.sleep(0.2)
        yield client


def error_of(response, status: int) -> dict:
    assert response.status_code == status, response.text
    return response.json()["error"]


def test_a_bundle_without_categories_says_so(client):
    models = client.get("/v1/models").json()
    if models["pose_categories"]["names"]:
        pytest.skip("the default bundle has pose categories")
    error = error_of(client.post("/v1/sample", json={"what": "pose", "pose_category": "walk"}),
                     422)
    assert error["code"] == "unknown_pose_category" and "without pose categories" in \
        error["message"]
    # Unasked, it samples as before: the same bytes for the same seed.
    first = client.post("/v1/sample", json={"what": "pose", "seed": 3, "format": "json"})
    second = client.post("/v1/sample", json={"what": "pose", "seed": 3, "format": "json"})
    assert first.status_code == 200 and first.content == second.content


@pytest.mark.parametrize("body", [
    {"what": "pose", "pose_category": ""},
    {"what": "pose", "pose_category": []},
    {"what": "pose", "pose_category": ["walk", 3]},
    {"what": "pose", "pose_category": ["walk"] * 33},
    {"what": "shape", "pose_category": "walk"},
])
def test_malformed_pose_category_is_a_422(client, body):
    error = error_of(client.post("/v1/sample", json=body), 422)
    assert error["code"] == "invalid_request"
