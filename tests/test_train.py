"""Training, the bundle format and its validation."""

import csv
import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file

import model.bundle as bundle_module
from model.bundle import ASSETS, WEIGHTS, BundleError, load_bundle
from model.train import TrainingData, load_config
from model.train import main as train_cli

from helpers import run, write_config


def log_rows(run_dir):
    return list(csv.DictReader((run_dir / "train_log.csv").open()))


@pytest.fixture(scope="module")
def trained(tiny_data, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("train")
    config = write_config(tmp, tiny_data, steps=60)
    out, run_dir = run(tmp, config, "tiny")
    return tmp, config, out, run_dir


def test_training_data_of_a_network_are_in_its_own_basis_not_a_refitted_one(trained):
    net = load_bundle(trained[2]).model
    with torch.no_grad():
        net.shape_ae.basis[::2] *= -1  # as another machine's PCA of a rebuilt data set came out
    config = load_config(trained[1])[1]
    data = TrainingData.of_network(config, net)
    train = data.shapes.split("train")
    vertices = torch.from_numpy(np.array(data.shapes.vertices[train]))
    assert torch.allclose(data.shape_coeffs, net.shape_ae.project(vertices), atol=1e-4)
    refitted = TrainingData(config, net.config.shape_basis)
    assert not torch.allclose(refitted.shape_coeffs, data.shape_coeffs, atol=1e-2)


def test_a_short_run_lowers_the_pose_loss_and_keeps_shapes_at_pca_or_better(trained, tiny_shapes):
    rows = log_rows(trained[3])
    assert [int(r["step"]) for r in rows] == list(range(5, 61, 5))
    assert float(rows[-1]["pose_rec"]) < 0.7 * float(rows[0]["pose_rec"])
    # The shape auto-encoder starts as PCA of its latent size and must stay at least as good
    # on held-out bodies.
    ae = load_bundle(trained[2]).model.shape_ae
    vertices = torch.from_numpy(tiny_shapes.vertices[tiny_shapes.split("test")].copy())
    coeffs = ae.project(vertices)
    latent = ae.encoder.n_out
    with torch.no_grad():
        pca = ae.unproject(torch.cat([coeffs[:, :latent], 0 * coeffs[:, latent:]], 1))
        decoded = ae.decode(ae.encode(vertices))
    pca_mm = (pca - vertices).norm(dim=-1).mean() * 1000
    assert (decoded - vertices).norm(dim=-1).mean() * 1000 <= 1.02 * pca_mm


def test_bundle_records_training_and_held_out_errors(trained):
    _, _, out, _ = trained
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["training"]["steps"] == 60
    assert manifest["counts"] == {"vertices": 13718, "faces": 27420, "bones": 104}
    test = manifest["metrics"]["reconstruction"]["test"]
    assert test["shape_mean_mm"] > 0 and test["pose_mean_deg"] > 0
    assert set(manifest["data"]) == {"shapes", "poses"}
    for name in ("loss_shape.png", "loss_pose.png", "train_log.csv"):
        assert (out / name).stat().st_size > 0


def test_loaded_bundle_gives_identical_samples(trained):
    _, _, out, run_dir = trained
    bundle = load_bundle(out)
    state = torch.load(run_dir / "state.pt", weights_only=False)
    from model.networks import DSPP

    original = DSPP(bundle.model.config)
    original.load_state_dict(state["model"])
    # the bundle samples with the moving average of the generators, not the live ones
    original.shape_gen.load_state_dict(state["average"]["shape"])
    original.pose_gen.load_state_dict(state["average"]["pose"])
    original.shape_gen.noise_scale = bundle.assets["shape_noise_scale"].item()  # calibrated
    original.eval()
    z_shape = torch.randn(4, 8, generator=torch.Generator().manual_seed(0))
    z_pose = torch.randn(4, 6, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        assert torch.equal(bundle.model.sample_shapes(z_shape), original.sample_shapes(z_shape))
        poses = bundle.model.sample_poses(z_pose)
        assert torch.equal(poses, original.sample_poses(z_pose))
    # decoded poses are valid rotations
    eye = torch.eye(3).expand_as(poses)
    torch.testing.assert_close(poses @ poses.transpose(-1, -2), eye, atol=1e-5, rtol=0)
    torch.testing.assert_close(torch.linalg.det(poses), torch.ones(poses.shape[:2]), atol=1e-5,
                               rtol=0)


def test_bundle_records_the_generated_codes_spread_per_direction(trained):
    manifest = json.loads((trained[2] / "manifest.json").read_text())
    match = manifest["metrics"]["latent_match"]
    assert len(match["shape"]["spread"]) == 8 and len(match["pose"]["spread"]) == 6
    for domain in ("shape", "pose"):
        assert match[domain]["spread_min"] == pytest.approx(min(match[domain]["spread"]), abs=1e-4)
        assert match[domain]["shift_max"] >= 0
    row = log_rows(trained[3])[-1]
    assert 0 < float(row["shape_spread_min"]) <= float(row["shape_spread_max"])


def test_the_dataclass_defaults_are_the_shipped_configuration():
    from pathlib import Path

    from model.networks import ModelConfig
    from model.train import TrainConfig, load_config

    model_config, train_config = load_config(Path(__file__).parents[1] / "configs/default.toml")
    assert model_config == ModelConfig()
    assert train_config == TrainConfig()


def test_bundles_from_before_the_switches_load_with_them_off():
    from model.networks import LEGACY_SWITCHES, ModelConfig

    old = {k: v for k, v in ModelConfig().to_dict().items() if k not in LEGACY_SWITCHES}
    config = ModelConfig.from_dict(old)
    assert not (config.shape_linear_path or config.generator_skip or config.minibatch_std)
    assert config.gan_width("shape") == config.gan_width("pose") == config.hidden
    assert ModelConfig.from_dict(ModelConfig().to_dict()) == ModelConfig()


def test_the_shape_auto_encoder_starts_as_pca_of_its_latent_size():
    from model.networks import ModelConfig, ShapeAutoEncoder

    config = ModelConfig(vertex_count=50, shape_basis=12, shape_latent=4, hidden=16)
    ae = ShapeAutoEncoder(config)
    basis = torch.linalg.qr(torch.randn(150, 12))[0].T
    ae.set_basis(torch.randn(150), basis, torch.rand(12) + 0.5)
    vertices = torch.randn(5, 50, 3)
    coeffs = ae.project(vertices)
    with torch.no_grad():
        torch.testing.assert_close(ae.encode(vertices), coeffs[:, :4])
        expected = ae.unproject(torch.cat([coeffs[:, :4], torch.zeros(5, 8)], 1))
        torch.testing.assert_close(ae.decode(ae.encode(vertices)), expected)


def test_r1_penalty_adds_to_the_discriminator_loss():
    from model.networks import Discriminator
    from model.train import discriminator_loss

    torch.manual_seed(0)
    disc = Discriminator(6, 16, minibatch_std=True)
    real, fake = torch.randn(32, 6), torch.randn(32, 6) + 1.0
    disc.observe(real)
    plain = discriminator_loss(disc, real, fake, 0.0)
    penalised = discriminator_loss(disc, real, fake, 10.0)
    assert penalised > plain
    penalised.backward()
    assert all(p.grad is not None for p in disc.parameters() if p.requires_grad)


def test_regressed_skeleton_of_a_decoded_body_is_close_to_the_data(trained, tiny_data):
    from model.data.shapes import ShapeData

    bundle = load_bundle(trained[2])
    shapes = ShapeData(tiny_data / "shapes")
    vertices = torch.from_numpy(shapes.vertices[:4].copy())
    heads = bundle.regress_bone_heads(vertices)
    error_mm = (heads - torch.from_numpy(shapes.bone_heads[:4])).norm(dim=-1) * 1000
    assert error_mm.mean() < 10.0


@pytest.mark.slow
def test_resume_continues_where_the_run_stopped(tiny_data, tmp_path, monkeypatch):
    import model.train as train_module

    config = write_config(tmp_path, tiny_data, 40)
    straight, _ = run(tmp_path, config, "straight")
    real_step, calls = train_module.train_step, []

    def dying_step(*args, **kwargs):  # killed after the save at step 20
        calls.append(1)
        if len(calls) > 20:
            raise KeyboardInterrupt
        return real_step(*args, **kwargs)

    monkeypatch.setattr(train_module, "train_step", dying_step)
    out, run_dir = tmp_path / "resumed", tmp_path / "runs" / "resumed"
    with pytest.raises(KeyboardInterrupt):
        train_cli(["--config", str(config), "--out", str(out), "--run-dir", str(run_dir),
                   "--device", "cpu"])
    assert torch.load(run_dir / "state.pt", weights_only=False)["step"] == 20
    monkeypatch.setattr(train_module, "train_step", real_step)
    real_pca = train_module.fit_pca

    def other_bits_pca(*args):  # another thread count: the same seed, other bits
        mean, basis = real_pca(*args)
        return mean, torch.cat([-basis[:1], basis[1:]])

    # the resumed run trains on the model's own basis, not on one fitted anew
    monkeypatch.setattr(train_module, "fit_pca", other_bits_pca)
    resumed, _ = run(tmp_path, config, "resumed", "--resume")
    assert [int(r["step"]) for r in log_rows(run_dir)] == list(range(5, 41, 5))
    a, b = load_file(straight / WEIGHTS), load_file(resumed / WEIGHTS)
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k], b[k]) for k in a), "resumed run differs from a straight run"


def test_the_shape_auto_encoder_stays_fixed_after_its_steps(tiny_data, tmp_path):
    bundles = []
    for steps in (10, 20):
        config = write_config(tmp_path, tiny_data, steps, f"ae{steps}.toml")
        config.write_text(config.read_text() + "shape_ae_steps = 10\n")
        bundles.append(load_file(run(tmp_path, config, f"ae{steps}")[0] / WEIGHTS))
    short, long = bundles

    def changed(prefix):
        return [not torch.equal(short[k], long[k]) for k in short if k.startswith(prefix)]

    assert changed("shape_ae.") and not any(changed("shape_ae."))
    assert any(changed("pose_ae.")) and any(changed("shape_gen."))


def test_resume_without_state_is_a_clear_error(tiny_data, tmp_path, capsys):
    config = write_config(tmp_path, tiny_data, 10)
    assert train_cli(["--config", str(config), "--out", str(tmp_path / "b"), "--run-dir",
                      str(tmp_path / "nothing"), "--resume"]) == 2
    assert "no run state" in capsys.readouterr().err


def copy_bundle(src, dst):
    dst.mkdir()
    for path in src.iterdir():
        (dst / path.name).write_bytes(path.read_bytes())
    return dst


@pytest.mark.parametrize("file, edit, message", [
    (WEIGHTS, lambda tensors: tensors.pop("pose_gen.net.0.weight"),
     r"weights.safetensors: missing tensor 'pose_gen.net.0.weight'"),
    (ASSETS, lambda tensors: tensors.update(faces=tensors["faces"][:-1].contiguous()),
     r"assets.safetensors: tensor 'faces' has shape \[27419, 3\], the manifest says "
     r"\[27420, 3\]"),
])
def test_a_missing_or_misshapen_tensor_is_named(trained, tmp_path, file, edit, message):
    bundle = copy_bundle(trained[2], tmp_path / "b")
    tensors = load_file(bundle / file)
    edit(tensors)
    save_file(tensors, bundle / file)
    with pytest.raises(BundleError, match=message):
        load_bundle(bundle)


def test_truncated_file_is_named(trained, tmp_path):
    bundle = copy_bundle(trained[2], tmp_path / "b")
    data = (bundle / WEIGHTS).read_bytes()
    (bundle / WEIGHTS).write_bytes(data[: len(data) // 2])
    with pytest.raises(BundleError) as error:
        load_bundle(bundle)
    message = str(error.value)
    assert "weights.safetensors" in message and "truncated" in message
    assert "\n" not in message


def test_missing_file_is_named(trained, tmp_path):
    bundle = copy_bundle(trained[2], tmp_path / "b")
    (bundle / ASSETS).unlink()
    with pytest.raises(BundleError, match="assets.safetensors: file missing"):
        load_bundle(bundle)


def test_interrupted_save_keeps_the_previous_bundle(trained, tmp_path, monkeypatch):
    target = copy_bundle(trained[2], tmp_path / "bundle")
    before = load_bundle(target).bundle_id
    real_write = bundle_module._write_file
    calls = []

    def dying_write(path, data):
        calls.append(path)
        if len(calls) == 2:  # the weights are written, then the process dies
            raise KeyboardInterrupt
        real_write(path, data)

    monkeypatch.setattr(bundle_module, "_write_file", dying_write)
    b = load_bundle(target)
    with pytest.raises(KeyboardInterrupt):
        bundle_module.save_bundle(target, b.model, b.assets, b.manifest["bone_names"],
                                  {"note": "never lands"})
    assert load_bundle(target).bundle_id == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bundle"]  # no debris left


def test_geometry_discriminator_baseline_trains(tiny_data, tmp_path):
    out, _ = run(tmp_path, write_config(tmp_path, tiny_data, 10), "geometry",
                 "--discriminator", "geometry")
    bundle = load_bundle(out)
    assert bundle.manifest["model"]["discriminator"] == "geometry"
    assert bundle.model.geometry_index.shape == (256,)


@pytest.mark.slow
def test_data_parallel_with_two_gloo_processes(tiny_data, tmp_path):
    config = write_config(tmp_path, tiny_data, 10)
    out = tmp_path / "ddp"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    result = subprocess.run(
        # --standalone: a rendezvous on a free port of its own, not a fixed one
        [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
         "-m", "model.train", "--config", str(config), "--out",
         str(out), "--run-dir", str(tmp_path / "runs" / "ddp"), "--device", "cpu"],
        capture_output=True, text=True, timeout=300, env=env, check=False)
    assert result.returncode == 0, result.stderr[-3000:]
    assert load_bundle(out).manifest["training"]["steps"] == 10


def test_the_noise_scale_gives_the_generated_codes_the_real_codes_volume():
    from model.calibration import calibrate_noise_scale

    noise = torch.randn(8000, 4, generator=torch.Generator().manual_seed(0))
    real = 1.1 * torch.randn(8000, 4, generator=torch.Generator().manual_seed(1))
    narrow = torch.nn.Identity()  # codes as narrow as N(0, I) against real ones of spread 1.1
    assert calibrate_noise_scale(narrow, real, noise) == pytest.approx(1.1, abs=0.02)
    assert calibrate_noise_scale(narrow, 3.0 * real, noise) == 1.25  # clamped to the bounds
    assert calibrate_noise_scale(narrow, 0.1 * real, noise) == 0.8


def test_the_bundle_samples_with_the_calibrated_noise_scale(trained):
    manifest = json.loads((trained[2] / "manifest.json").read_text())
    scale = manifest["metrics"]["shape_noise_scale"]
    assert 0.8 <= scale <= 1.25
    bundle = load_bundle(trained[2])
    assert bundle.assets["shape_noise_scale"].item() == pytest.approx(scale)  # in the bundle id
    assert bundle.model.shape_gen.noise_scale == pytest.approx(scale)
    assert bundle.model.pose_gen.noise_scale == 1.0
    state = torch.load(trained[3] / "state.pt", weights_only=False)
    from model.networks import DSPP

    raw = DSPP(bundle.model.config)
    raw.load_state_dict(state["model"])
    raw.shape_gen.load_state_dict(state["average"]["shape"])
    z = torch.randn(4, 8, generator=torch.Generator().manual_seed(0))
    conditions = bundle.model.standardise_conditions(bundle.model.default_conditions(4))
    with torch.no_grad():  # the bundle's generator is the averaged one at the scaled noise
        assert torch.equal(bundle.model.shape_gen(z, conditions=conditions),
                           raw.shape_gen(z * scale, conditions=conditions))


# --- the prior stage ---------------------------------------------------------------------------

def prior_config(tmp_path, tiny_data, name, steps=20, **train):
    """A tiny config whose pose GAN is 24 wide (the tiny auto-encoders' 32)."""
    config = write_config(tmp_path, tiny_data, steps, name, **train)
    config.write_text(config.read_text().replace("pose_gan_hidden = 0", "pose_gan_hidden = 24"))
    return config


def test_the_prior_stage_gives_a_bundle_a_fresh_gan_of_its_width_and_keeps_the_rest(
        trained, tiny_data, tmp_path):
    source = trained[2]
    config = prior_config(tmp_path, tiny_data, "priors.toml", pose_prior_steps=30)
    out, run_dir = run(tmp_path, config, "priors", "--priors-from", str(source))
    old, new = load_bundle(source), load_bundle(out)
    assert old.model.pose_gen.net[0].out_features == 32
    assert new.model.pose_gen.net[0].out_features == 24
    assert new.model.pose_disc.net[0].out_features == 24
    before, after = load_file(source / WEIGHTS), load_file(out / WEIGHTS)
    kept = [k for k in before if not k.startswith(("pose_gen.", "pose_disc."))]
    assert kept and all(torch.equal(before[k], after[k]) for k in kept)
    priors = new.manifest["training"]["priors"]
    assert priors["from"] == old.manifest["bundle_id"] and "shape" not in priors
    assert priors["pose"]["steps"] == 30 and priors["pose"]["width"] == 24
    assert new.manifest["model"]["pose_gan_hidden"] == 24
    steps = [int(r["step"]) for r in csv.DictReader((run_dir / "prior_pose.csv").open())]
    assert steps == list(range(5, 31, 5))
    labels = torch.zeros(4, dtype=torch.long) if new.model.config.pose_categories else None
    with torch.no_grad():
        codes = new.model.pose_gen(torch.randn(4, new.model.config.pose_noise), labels)
    assert codes.shape == (4, new.model.config.pose_latent) and torch.isfinite(codes).all()


def test_a_killed_prior_stage_resumes_to_the_weights_of_a_straight_one(trained, tiny_data,
                                                                       tmp_path, monkeypatch):
    import model.train as train_module

    source = str(trained[2])
    config = prior_config(tmp_path, tiny_data, "resume.toml", pose_prior_steps=40)
    straight, _ = run(tmp_path, config, "straight", "--priors-from", source)
    real_update, calls = train_module.update, []

    def dying_update(*args):  # two updates a step: killed in step 25, after the save at 20
        calls.append(1)
        if len(calls) > 50:
            raise KeyboardInterrupt
        return real_update(*args)

    monkeypatch.setattr(train_module, "update", dying_update)
    out, run_dir = tmp_path / "resumed", tmp_path / "runs" / "resumed"
    with pytest.raises(KeyboardInterrupt):
        train_cli(["--config", str(config), "--out", str(out), "--run-dir", str(run_dir),
                   "--device", "cpu", "--priors-from", source])
    assert torch.load(run_dir / "prior_pose.pt", weights_only=False)["step"] == 20
    calls.clear()
    monkeypatch.setattr(train_module, "update", lambda *args: calls.append(1) or real_update(*args))
    resumed, _ = run(tmp_path, config, "resumed", "--priors-from", source, "--resume")
    assert len(calls) == 2 * 20, "the resumed stage did not continue from step 20"
    a, b = load_file(straight / WEIGHTS), load_file(resumed / WEIGHTS)
    assert all(torch.equal(a[k], b[k]) for k in a if k.startswith("pose_gen.")), \
        "the resumed prior stage differs from a straight one"


def test_training_ends_with_the_prior_stage_when_it_has_steps(tiny_data, tmp_path):
    config = prior_config(tmp_path, tiny_data, "joint.toml", pose_prior_steps=10)
    bundle = load_bundle(run(tmp_path, config, "joint")[0])
    assert bundle.model.pose_gen.net[0].out_features == 24
    assert bundle.manifest["training"]["priors"]["pose"]["steps"] == 10
    assert bundle.manifest["training"]["steps"] == 20


def test_a_prior_stage_with_no_steps_is_a_clear_error(trained, tiny_data, tmp_path, capsys):
    config = prior_config(tmp_path, tiny_data, "none.toml")
    assert train_cli(["--config", str(config), "--out", str(tmp_path / "none"),
                      "--priors-from", str(trained[2])]) == 2
    assert "no domain has prior steps" in capsys.readouterr().err
