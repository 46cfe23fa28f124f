"""The evaluation command, end to end in --quick mode on the tiny data sets."""

import json

import pytest
import torch
from safetensors.torch import load_file

from model.baselines import LinearGaussian, kl_divergence
from model.bundle import load_bundle
from model.evaluate import main as evaluate_cli
from model.humans import HumanModel
from model.report import build_contact_sheets, build_requests, served_humans
from model.scores import average_draws

from helpers import DEFAULT_BUNDLE

METHODS = {"codes gaussian", "training data", "dspp", "pca", "geometry", "vae"}


@pytest.mark.slow
def test_quick_evaluation_trains_the_baselines_and_writes_the_report(tiny_bundle, tmp_path):
    out, work = tmp_path / "report", tmp_path / "work"
    assert evaluate_cli(["--bundle", str(tiny_bundle), "--out", str(out), "--work", str(work),
                         "--quick"]) == 0
    assert (work / "geometry" / "manifest.json").exists()  # both trained baselines were kept
    assert (work / "vae" / "weights.safetensors").exists()

    results = json.loads((out / "metrics.json").read_text())["results"]
    assert set(results) == METHODS
    for name, result in results.items():
        for domain in ("shapes", "shapes_whitened16", "shapes_measures", "poses"):
            values = result[domain]
            for metric in ("precision", "recall", "coverage"):
                assert 0.0 <= values[metric] <= 1.0, (name, domain, metric)
            assert values["density"] >= 0.0
        if name != "training data":
            assert result["reconstruction"]["shape_mean_mm"] > 0
            assert 0 < result["reconstruction"]["pose_mean_deg"] < 180
    assert 1.5 < results["pca"]["shapes"]["height_mean_m"] < 2.0  # adult bodies, in metres
    for name, result in results.items():
        shapes = result["shapes"]
        assert all(0.0 <= shapes[f"ks_{m}"] <= 1.0 for m in ("height", "waist", "mass")), name
        assert all(0.0 <= shapes[k] <= 1.0 for k in ("bmi_above_p95", "bmi_below_p5"))
        assert all(s > 0 for s in result["shape_spread"]), name
    assert (out / "shape_spread.png").stat().st_size > 0
    report = (out / "report.md").read_text()
    assert "unit variance" in report and "KS height" in report
    assert results["training data"]["shapes"]["noise_ratio"] == pytest.approx(1.0, abs=0.2)
    whitened = results["dspp"]["shapes_whitened16"]  # averaged over --draws sample sets
    assert whitened["draws"] == 3 and whitened["recall_sd"] >= 0.0
    assert "± " in report

    report = (out / "report.md").read_text()
    for name in METHODS:
        assert f"| {name} |" in report
    for picture in ("samples_shapes.png", "samples_poses.png", "histograms.png"):
        assert (out / picture).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert f"]({picture})" in report
    features = load_file(out / "shape_features.safetensors")
    assert features["components"].shape[1] == features["vertex_index"].numel() * 3


@pytest.mark.slow
def test_given_baselines_are_loaded_not_trained(tiny_bundle, tmp_path):
    first = tmp_path / "first"
    assert evaluate_cli(["--bundle", str(tiny_bundle), "--out", str(tmp_path / "a"),
                         "--work", str(first), "--quick", "--baselines", "vae"]) == 0
    again = tmp_path / "again"
    assert evaluate_cli(["--bundle", str(tiny_bundle), "--out", str(tmp_path / "b"),
                         "--work", str(again), "--quick", "--baselines", "vae",
                         "--vae", str(first / "vae")]) == 0
    assert not again.exists()
    a = json.loads((tmp_path / "a" / "metrics.json").read_text())["results"]["vae"]
    b = json.loads((tmp_path / "b" / "metrics.json").read_text())["results"]["vae"]
    assert a == b


def test_bad_arguments_are_one_line_errors(tiny_bundle, tmp_path, capsys):
    assert evaluate_cli(["--bundle", str(tiny_bundle), "--out", str(tmp_path / "r"),
                         "--baselines", "pca,smpl", "--quick"]) == 2
    assert "unknown ['smpl']" in capsys.readouterr().err
    assert evaluate_cli(["--bundle", str(tmp_path / "missing"), "--out", str(tmp_path / "r"),
                         "--quick"]) == 2
    assert "missing" in capsys.readouterr().err


def test_kl_divergence_is_zero_only_at_the_prior():
    zeros = torch.zeros(4, 3)
    assert kl_divergence(zeros, zeros).item() == 0.0
    # N(1, 1) per dimension: KL = mean^2 / 2 = 0.5 each, over 3 dimensions.
    assert kl_divergence(torch.ones(4, 3), zeros).item() == pytest.approx(1.5)


def test_linear_gaussian_recovers_a_known_subspace_and_its_spread():
    generator = torch.Generator().manual_seed(0)
    basis = torch.linalg.qr(torch.randn(10, 2, generator=generator))[0].T  # 2 directions in 10-D
    coeffs = torch.randn(5000, 2, generator=generator) * torch.tensor([3.0, 1.0])
    prior = LinearGaussian.fit(coeffs @ basis + 5.0, size=2)
    assert prior.std.tolist() == pytest.approx([3.0, 1.0], rel=0.05)
    x = coeffs[:10] @ basis + 5.0
    assert torch.allclose(prior.unproject(prior.project(x)), x, atol=1e-4)  # inside the span
    samples = prior.sample(5000, generator)
    assert samples.mean(0).tolist() == pytest.approx([5.0] * 10, abs=0.15)


def test_shape_metrics_are_averaged_over_draws_with_their_spread():
    result = {"shapes_whitened16": {"recall": 0.80, "precision": 0.9},
              "shapes": {"ks_height": 0.05, "asymmetry_mm": 9.0}}
    draws = [{"shapes_whitened16": {"recall": 0.90, "precision": 0.9},
              "shapes": {"ks_height": 0.07}}]
    average_draws(result, draws)
    assert result["shapes_whitened16"]["recall"] == pytest.approx(0.85)
    assert result["shapes_whitened16"]["recall_sd"] == pytest.approx(0.0707, abs=1e-4)
    assert result["shapes_whitened16"]["precision_sd"] == 0.0
    assert result["shapes"]["ks_height"] == pytest.approx(0.06)
    assert result["shapes"]["asymmetry_mm"] == 9.0 and "asymmetry_mm_sd" not in result["shapes"]
    assert result["shapes"]["draws"] == 2


def test_build_sheets_draw_served_humans_on_the_three_thirds_of_adult_bodies(tmp_path):
    humans = HumanModel(load_bundle(DEFAULT_BUNDLE))
    requests = build_requests(humans)
    assert list(requests) == ["light", "average", "heavy"]
    light, average, heavy = (requests[name].bmi for name in ("light", "average", "heavy"))
    assert light[0] < light[1] == average[0] < average[1] == heavy[0] < heavy[1]
    seeds = [0, 1, 2]
    with torch.no_grad():
        drawn = humans.sample_poses(seeds, categories=["walk"])
        for build, body in requests.items():
            shapes, poses = served_humans(humans, seeds, "walk", [body] * len(seeds))
            bmi = shapes.measurements["mass_kg"] / shapes.measurements["height_m"].square()
            assert ((bmi >= body.bmi[0]) & (bmi <= body.bmi[1])).all(), (build, bmi)
            assert torch.equal(poses.quats, humans.clear_of_bodies(shapes, drawn)[0].quats)
    written = build_contact_sheets(DEFAULT_BUNDLE, tmp_path, per_build=1, categories=["walk"])
    assert written == [tmp_path / "samples_walk_by_build.png"]
    assert written[0].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_build_sheets_refuse_a_missing_bundle_and_a_count_below_one(tmp_path, capsys):
    assert evaluate_cli(["--bundle", str(tmp_path / "missing"), "--out", str(tmp_path / "r"),
                         "--build-sheets", "2"]) == 2
    assert "missing" in capsys.readouterr().err
    with pytest.raises(SystemExit) as error:
        evaluate_cli(["--out", str(tmp_path / "r"), "--build-sheets", "0"])
    assert error.value.code == 2
    assert "--build-sheets must be at least 1" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()
