"""Pose categories: the service's pose_category on a bundle without categories (the committed
default until it is retrained), and the per-category evaluation's chunked k-NN metrics."""

from pathlib import Path

import pytest
import torch

from model import realism
from model.scores import coverage_recall, knn_radii_chunked

from helpers import ready_client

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
# --- a tiny bundle trained with pose categories ----------------------------------------------

@pytest.fixture(scope="module")
def conditional_bundle(tiny_bundle):
    """A few steps on the tiny data (the DeepMimic clips, seven categories) with the pose GAN
    conditioned on the categories (the default): the session's tiny bundle."""
    return tiny_bundle


@pytest.fixture(scope="module")
def conditional_humans(conditional_bundle):
    from model.bundle import load_bundle
    from model.humans import HumanModel

    return HumanModel(load_bundle(conditional_bundle))


def test_the_manifest_records_the_categories(conditional_bundle, tiny_poses):
    import json

    manifest = json.loads((conditional_bundle / "manifest.json").read_text())
    entry = manifest["pose_categories"]
    assert entry["names"] == list(tiny_poses.category_names)
    assert manifest["model"]["pose_categories"] == len(entry["names"])
    assert entry["everyday"] == ["walk", "run"]  # stand: no DeepMimic clip
    walk = entry["counts"]["walk"]
    assert walk["clips"] == 1 and walk["frames"] == 39 and walk["splits"]["train"]["clips"] == 1


def test_categories_change_the_pose_and_seeds_stay_deterministic(conditional_humans):
    humans = conditional_humans
    seeds = list(range(6))
    walk = humans.pose_codes_from_seeds(seeds, categories=["walk"])
    dance = humans.pose_codes_from_seeds(seeds, categories=["dance"])
    assert not torch.allclose(walk, dance)
    torch.testing.assert_close(humans.pose_codes_from_seeds(seeds, categories=["walk"]), walk,
                               rtol=0, atol=0)
    # A seed gives the same pose alone or in a batch, its category drawn from its own stream.
    mixed = humans.pose_codes_from_seeds(seeds, categories=["walk", "dance", "fight"])
    alone = torch.cat([humans.pose_codes_from_seeds([s], categories=["walk", "dance", "fight"])
                       for s in seeds])
    torch.testing.assert_close(mixed, alone, rtol=1e-5, atol=1e-6)
    labels = humans.category_labels(list(range(400)), ["walk", "dance"])
    assert set(labels) == {"walk", "dance"}
    # Unasked: the everyday categories.
    torch.testing.assert_close(humans.pose_codes_from_seeds(seeds),
                               humans.pose_codes_from_seeds(seeds, categories=["walk", "run"]))


def test_unknown_categories_name_the_known_ones(conditional_humans):
    from model.humans import CategoryError

    with pytest.raises(CategoryError, match="unknown pose category 'sleep'; this bundle has "
                                            "acrobatics, dance"):
        conditional_humans.pose_codes_from_seeds([0], categories=["walk", "sleep"])


@pytest.fixture(scope="module")
def conditional_client(conditional_bundle):
    with ready_client(conditional_bundle) as client:
        yield client


def test_service_pose_category(conditional_client):
    client = conditional_client
    models = client.get("/v1/models").json()["pose_categories"]
    assert "walk" in models["names"] and models["everyday"] == ["walk", "run"]
    assert models["counts"]["walk"]["frames"] == 39

    def pose(**body):
        response = client.post("/v1/sample", json={"what": "pose", "format": "json", "seed": 5,
                                                    "count": 3, **body})
        assert response.status_code == 200, response.text
        return response

    walk = pose(pose_category="walk")
    assert walk.content == pose(pose_category=["walk"]).content  # a name or a list of one
    assert walk.content != pose(pose_category="dance").content
    assert pose().content == pose(pose_category=["walk", "run"]).content
    error = error_of(client.post("/v1/sample", json={"pose_category": ["walk", "nap"]}), 422)
    assert error["code"] == "unknown_pose_category" and "'nap'" in error["message"] \
        and "walk" in error["message"]
    human = client.post("/v1/sample", json={"seed": 2, "format": "json",
                                            "pose_category": "fight"})
    assert human.status_code == 200
    frames = client.post("/v1/interpolate", json={"what": "pose", "start": {"seed": 1},
                                                  "end": {"seed": 2}, "steps": 3,
                                                  "pose_category": "dance"})
    assert frames.status_code == 200, frames.text
    error = error_of(client.post("/v1/interpolate", json={
        "what": "pose", "start": {"seed": 1}, "end": {"seed": 2}, "pose_category": "nap"}), 422)
    assert error["code"] == "unknown_pose_category"


@pytest.mark.slow
def test_per_category_evaluation_runs(conditional_bundle, tiny_data, tmp_path):
    from model.evaluate import main as evaluate_cli

    out = tmp_path / "report"
    assert evaluate_cli(["--bundle", str(conditional_bundle), "--out", str(out),
                         "--poses", str(tiny_data / "poses"), "--pose-categories",
                         "--pose-samples", "200"]) == 0
    report = (out / "poses_by_category.md").read_text()
    assert "| walk |" in report and "coverage (category)" in report
    assert (out / "samples_by_category.png").stat().st_size > 10_000
    # every pose counts for one source: the source rows add up to the splits
    import json

    from model.data.poses import PoseData

    sources = json.loads((out / "poses_by_category.json").read_text())["sources"]
    poses = PoseData(tiny_data / "poses")
    assert sum(row["train_poses"] for row in sources.values()) == len(poses.split("train"))
    assert sum(row["test_poses"] for row in sources.values()) == len(poses.split("test"))
    assert "| source | training clips |" in report
