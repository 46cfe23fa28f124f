"""Train the DSPP networks and write the checkpoint bundle.

    python -m model.train --config configs/default.toml --out checkpoints/NAME [--resume]
    torchrun --nproc_per_node 2 -m model.train --config ... --out ...   (data-parallel)

Each step is the paper's cycle: (1) both auto-encoders on a batch of real shapes and poses,
(2) both discriminators on the updated real codes and on generated codes, (3) both generators
with the non-saturating loss -log psi(phi(z)). Run state (step, optimisers, RNG) lives in
runs/NAME/state.pt, so `--resume` continues where a killed run last saved.
"""

import argparse
import csv
import os
import sys
import time
import tomllib
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
import torch.nn.functional as F
from tqdm import tqdm

from model.bundle import make_assets, save_bundle
from model.data.poses import PoseData
from model.data.shapes import ShapeData
from model.networks import DSPP, ModelConfig
from model.rotations import geodesic_deg, quat_to_matrix

LOG_COLUMNS = ["step", "seconds", "shape_rec_mm", "pose_rec", "d_shape", "g_shape", "d_pose",
               "g_pose"]


@dataclass
class TrainConfig:
    seed: int = 0
    shapes: str = "data/shapes"
    poses: str = "data/poses"
    steps: int = 20000
    batch_size: int = 64
    lr: float = 1e-3
    beta1: float = 0.9
    beta2: float = 0.999
    gan_lr: float = 1e-3  # generators and discriminators
    gan_beta1: float = 0.9
    pose_loss_weight: float = 1.0
    save_every: int = 2000
    log_every: int = 50
    pca_bodies: int = 3000
    eval_shapes: int = 1000
    threads: int = 1  # small MLPs: one thread per process beats two fighting over two cores


def load_config(path: Path, overrides: dict | None = None) -> tuple[ModelConfig, TrainConfig]:
    raw = tomllib.loads(Path(path).read_text())
    train = {"seed": raw.get("seed", 0), **raw.get("data", {}), **raw.get("train", {})}
    train.update({k: v for k, v in (overrides or {}).items() if v is not None and k in
                  {f.name for f in fields(TrainConfig)}})
    model = dict(raw.get("model", {}))
    if overrides and overrides.get("discriminator"):
        model["discriminator"] = overrides["discriminator"]
    try:
        return ModelConfig(**model), TrainConfig(**train)
    except TypeError as error:
        raise ValueError(f"{path}: {error}") from None


# --- data ------------------------------------------------------------------------------------

class TrainingData:
    """Training shapes as whitened PCA coefficients, training poses as rotation matrices.

    The shape loss is computed on coefficients: the basis is orthonormal, so the squared vertex
    error of a reconstruction equals the squared coefficient error (scaled by their standard
    deviations) plus the fixed residual of the PCA, and gradients are the same."""

    def __init__(self, config: TrainConfig, basis_size: int):
        self.shapes = ShapeData(config.shapes)
        self.poses = PoseData(config.poses)
        train = self.shapes.split("train")
        vertices = self.shapes.vertices
        generator = torch.Generator().manual_seed(config.seed)
        pca_index = train[torch.randperm(len(train), generator=generator)[:config.pca_bodies]
                          .sort().values.numpy()]
        sample = torch.from_numpy(np.array(vertices[pca_index])).flatten(1)
        self.mean = sample.mean(0)
        torch.manual_seed(config.seed)
        q = min(basis_size + 8, len(sample))
        _, _, v = torch.pca_lowrank(sample - self.mean, q=q, center=False, niter=4)
        self.basis = v[:, :basis_size].T.contiguous()
        if self.basis.shape[0] < basis_size:  # tiny data sets: pad with zero directions
            pad = torch.zeros(basis_size - self.basis.shape[0], self.basis.shape[1])
            self.basis = torch.cat([self.basis, pad])
        raw = self._project(vertices, train)
        self.coeff_std = raw.std(0).clamp_min(1e-8) if len(raw) > 1 else torch.ones(basis_size)
        self.shape_coeffs = raw / self.coeff_std
        self.pose_rotations = quat_to_matrix(torch.from_numpy(
            self.poses.quats[self.poses.split("train")]))
        self.fingerprint = {"shapes": self.shapes.meta["fingerprint"],
                            "poses": self.poses.meta["fingerprint"]}

    def _project(self, vertices, index, chunk: int = 512) -> torch.Tensor:
        parts = [(torch.from_numpy(np.array(vertices[index[i:i + chunk]])).flatten(1) - self.mean)
                 @ self.basis.T for i in range(0, len(index), chunk)]
        return torch.cat(parts)

    def batch(self, size: int, generator: torch.Generator, device):
        s = torch.randint(len(self.shape_coeffs), (size,), generator=generator)
        p = torch.randint(len(self.pose_rotations), (size,), generator=generator)
        return self.shape_coeffs[s].to(device), self.pose_rotations[p].to(device)


# --- one training cycle ----------------------------------------------------------------------

def shape_rec_loss(model: DSPP, coeffs: torch.Tensor) -> torch.Tensor:
    """Mean squared per-vertex error in mm^2 (equation 1), through the PCA coefficients."""
    ae = model.shape_ae
    error = (ae.decoder(ae.encoder(coeffs)) - coeffs) * ae.coeff_std
    return error.pow(2).sum(1).mean() * 1e6 / model.config.vertex_count


def pose_rec_loss(model: DSPP, rotations: torch.Tensor) -> torch.Tensor:
    """Squared Frobenius error of the joint rotation matrices, summed over joints (equation 2)."""
    decoded = model.pose_ae.decode(model.pose_ae.encode(rotations))
    return (decoded - rotations).pow(2).sum((1, 2, 3)).mean()


def discriminator_inputs(model: DSPP, coeffs, rotations, z_shape, z_pose):
    """Real and generated inputs of both discriminators: codes, or geometry for the baseline."""
    fake_shape_code = model.shape_gen(z_shape)
    fake_pose_code = model.pose_gen(z_pose)
    if model.config.discriminator == "code":
        return ((model.shape_ae.encoder(coeffs), fake_shape_code),
                (model.pose_ae.encode(rotations), fake_pose_code))
    ae, points = model.shape_ae, model.geometry_index
    real_points = ae.unproject_points(coeffs, points)
    fake_points = ae.unproject_points(ae.decoder(fake_shape_code), points)
    return ((real_points, fake_points), (rotations, model.pose_ae.decode(fake_pose_code)))


def average_gradients(parameters) -> None:
    if dist.is_initialized() and dist.get_world_size() > 1:
        world = dist.get_world_size()
        for p in parameters:
            if p.grad is not None:
                dist.all_reduce(p.grad)
                p.grad /= world


class Optimisers:
    def __init__(self, model: DSPP, config: TrainConfig):
        def adam(modules, lr, beta1):
            params = [p for m in modules for p in m.parameters()]
            return torch.optim.Adam(params, lr=lr, betas=(beta1, config.beta2), foreach=True)

        self.ae = adam([model.shape_ae, model.pose_ae], config.lr, config.beta1)
        self.d = adam([model.shape_disc, model.pose_disc], config.gan_lr, config.gan_beta1)
        self.g = adam([model.shape_gen, model.pose_gen], config.gan_lr, config.gan_beta1)

    def state_dict(self) -> dict:
        return {"ae": self.ae.state_dict(), "d": self.d.state_dict(), "g": self.g.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        for name in ("ae", "d", "g"):
            getattr(self, name).load_state_dict(state[name])


def update(optimiser: torch.optim.Optimizer, loss: torch.Tensor) -> None:
    optimiser.zero_grad(set_to_none=True)
    loss.backward()
    average_gradients(p for group in optimiser.param_groups for p in group["params"])
    optimiser.step()


def train_step(model: DSPP, optimisers: Optimisers, data: TrainingData, config: TrainConfig,
               generator: torch.Generator, device) -> dict[str, float]:
    c = model.config
    coeffs, rotations = data.batch(config.batch_size, generator, device)
    # 1. auto-encoders on real data
    rec_shape = shape_rec_loss(model, coeffs)
    rec_pose = pose_rec_loss(model, rotations)
    update(optimisers.ae, rec_shape + config.pose_loss_weight * rec_pose)

    # 2. discriminators on the updated real codes and on generated codes
    z_shape = torch.randn(config.batch_size, c.shape_noise, generator=generator).to(device)
    z_pose = torch.randn(config.batch_size, c.pose_noise, generator=generator).to(device)
    with torch.no_grad():
        (real_s, fake_s), (real_p, fake_p) = discriminator_inputs(
            model, coeffs, rotations, z_shape, z_pose)
        model.shape_disc.observe(real_s)
        model.pose_disc.observe(real_p)
    # -log psi(real) - log(1 - psi(fake)), with psi = sigmoid(logit)
    d_shape = F.softplus(-model.shape_disc(real_s)).mean() + F.softplus(model.shape_disc(fake_s)).mean()
    d_pose = F.softplus(-model.pose_disc(real_p)).mean() + F.softplus(model.pose_disc(fake_p)).mean()
    update(optimisers.d, d_shape + d_pose)

    # 3. generators, non-saturating: -log psi(phi(z))
    (_, fake_s), (_, fake_p) = discriminator_inputs(model, coeffs, rotations, z_shape, z_pose)
    g_shape = F.softplus(-model.shape_disc(fake_s)).mean()
    g_pose = F.softplus(-model.pose_disc(fake_p)).mean()
    update(optimisers.g, g_shape + g_pose)
    return {"shape_rec_mm": rec_shape.detach().sqrt().item(), "pose_rec": rec_pose.item(),
            "d_shape": d_shape.item(), "g_shape": g_shape.item(), "d_pose": d_pose.item(),
            "g_pose": g_pose.item()}


# --- evaluation ------------------------------------------------------------------------------

@torch.no_grad()
def held_out_errors(model: DSPP, data: TrainingData, split: str, max_shapes: int,
                    device) -> dict[str, float]:
    """Reconstruction errors on full meshes: per-vertex mm (mean, p95) and per-joint degrees."""
    model.eval()
    index = data.shapes.split(split)[:max_shapes]
    errors, codes = [], []
    for i in range(0, len(index), 256):
        vertices = torch.from_numpy(np.array(data.shapes.vertices[index[i:i + 256]])).to(device)
        codes.append(model.shape_ae.encode(vertices))
        decoded = model.shape_ae.decode(codes[-1])
        errors.append((decoded - vertices).norm(dim=-1).flatten().cpu() * 1000.0)
    poses = quat_to_matrix(torch.from_numpy(data.poses.quats[data.poses.split(split)])).to(device)
    result = {}
    if errors:
        errors = torch.cat(errors)
        result.update(shape_mean_mm=errors.mean().item(),
                      shape_p95_mm=errors[torch.randperm(len(errors))[:1_000_000]]
                      .quantile(0.95).item())
    if len(poses):
        pose_codes = model.pose_ae.encode(poses)
        degrees = geodesic_deg(model.pose_ae.decode(pose_codes), poses)
        result["pose_mean_deg"] = degrees.mean().item()
        if len(index) > 1 and len(poses) > 1:
            result.update(sample_spread(model, torch.cat(codes)[:512], pose_codes))
    model.train()
    return {k: round(v, 4) for k, v in result.items()}


def sample_spread(model: DSPP, shape_codes: torch.Tensor, pose_codes: torch.Tensor,
                  count: int = 1000) -> dict[str, float]:
    """Spread of generated codes over that of real held-out codes (mean of per-dimension
    standard deviation ratios): near 1 when the generator covers the data, far below 1 when it
    collapses onto a few modes."""
    generator = torch.Generator().manual_seed(0)
    z_shape = torch.randn(count, model.config.shape_noise, generator=generator)
    z_pose = torch.randn(count, model.config.pose_noise, generator=generator)
    fake_shape = model.shape_gen(z_shape.to(shape_codes.device))
    fake_pose = model.pose_gen(z_pose.to(shape_codes.device))
    return {"shape_sample_spread": (fake_shape.std(0) / shape_codes.std(0)).mean().item(),
            "pose_sample_spread": (fake_pose.std(0) / pose_codes.std(0)).mean().item()}


# --- logging, saving, resuming ---------------------------------------------------------------

def plot_losses(log_path: Path, out_dir: Path) -> list[Path]:
    """Loss curves as in the paper's figures 5 and 6: one figure per domain."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = list(csv.DictReader(log_path.open()))
    if not rows:
        return []
    step = np.array([float(r["step"]) for r in rows])
    paths = []
    for domain, rec, unit in (("shape", "shape_rec_mm", "RMS vertex error (mm)"),
                              ("pose", "pose_rec", "rotation error (Frobenius^2)")):
        fig, (ax_rec, ax_adv) = plt.subplots(1, 2, figsize=(10, 3.5))
        ax_rec.plot(step, [float(r[rec]) for r in rows], color="tab:blue")
        ax_rec.set_yscale("log")
        ax_rec.set(title=f"{domain} auto-encoder", xlabel="step", ylabel=unit)
        ax_adv.plot(step, [float(r[f"d_{domain}"]) for r in rows], label="discriminator")
        ax_adv.plot(step, [float(r[f"g_{domain}"]) for r in rows], label="generator")
        ax_adv.set(title=f"{domain} latent GAN", xlabel="step", ylabel="loss")
        ax_adv.legend()
        fig.tight_layout()
        path = out_dir / f"loss_{domain}.png"
        fig.savefig(path, dpi=90)
        plt.close(fig)
        paths.append(path)
    return paths


def atomic_torch_save(value, path: Path) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as handle:
        torch.save(value, handle)
        handle.flush()
        os.fsync(handle.fileno())
    os.replace(tmp, path)


def save(out: Path, run_dir: Path, model: DSPP, optimisers: Optimisers, generator, step: int,
         data: TrainingData, configs, wall_seconds: float, last: dict, device) -> dict:
    """Run state first, then the bundle. A kill inside the bundle's save leaves the previous
    bundle in place (model/bundle.py swaps directories atomically) and the run state at this
    step, from which `--resume` writes the bundle again."""
    model_config, train_config = configs
    atomic_torch_save({"step": step, "model": model.state_dict(),
                       "optimisers": optimisers.state_dict(), "generator": generator.get_state(),
                       "wall_seconds": wall_seconds, "last": last}, run_dir / "state.pt")
    metrics = {"test": held_out_errors(model, data, "test", train_config.eval_shapes, device),
               "val": held_out_errors(model, data, "val", train_config.eval_shapes, device)}
    plots = plot_losses(run_dir / "train_log.csv", run_dir)
    info = {
        "training": {"steps": step, "wall_seconds": round(wall_seconds, 1),
                     "final_losses": {k: round(v, 5) for k, v in last.items()},
                     "config": {"model": model_config.to_dict(), "train": asdict(train_config)}},
        "data": data.fingerprint,
        "metrics": {"reconstruction": metrics},
        "attachments": [str(p) for p in [run_dir / "train_log.csv", *plots]],
    }
    template = data.shapes.template
    regressor = np.load(Path(train_config.shapes) / "regressor.npy")
    return save_bundle(out, model, make_assets(template, regressor),
                       list(template["bone_names"]), info)


def open_log(path: Path, resume_step: int):
    """The CSV log, cut back to `resume_step` when resuming."""
    rows = []
    if resume_step and path.exists():
        rows = [r for r in csv.DictReader(path.open()) if int(r["step"]) <= resume_step]
    handle = path.open("w", newline="")
    writer = csv.DictWriter(handle, fieldnames=LOG_COLUMNS)
    writer.writeheader()
    writer.writerows(rows)
    return handle, writer


def pick_device(name: str) -> torch.device:
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda" and dist.is_initialized():
        return torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
    return torch.device(name)


def train(model_config: ModelConfig, config: TrainConfig, out: Path, run_dir: Path,
          resume: bool = False, device_name: str = "auto") -> dict | None:
    rank = dist.get_rank() if dist.is_initialized() else 0
    device = pick_device(device_name)
    torch.set_num_threads(config.threads)
    torch.manual_seed(config.seed)
    data = TrainingData(config, model_config.shape_basis)
    model = DSPP(model_config)
    model.shape_ae.set_basis(data.mean, data.basis, data.coeff_std)
    model.to(device).train()
    optimisers = Optimisers(model, config)
    generator = torch.Generator().manual_seed(config.seed * 1000 + rank)
    step, wall, last = 0, 0.0, {}
    run_dir.mkdir(parents=True, exist_ok=True)
    state_path = run_dir / "state.pt"
    state_path.with_name(state_path.name + ".tmp").unlink(missing_ok=True)  # from a killed save
    if resume:
        if not state_path.exists():
            raise ValueError(f"--resume: no run state at {state_path}")
        state = torch.load(state_path, map_location=device, weights_only=False)
        model.load_state_dict(state["model"])
        optimisers.load_state_dict(state["optimisers"])
        generator.set_state(state["generator"])
        step, wall, last = state["step"], state["wall_seconds"], state.get("last", {})
        if rank:  # each rank draws its own batches
            generator.manual_seed(config.seed * 1000 + rank + step)
    log_handle, log = open_log(run_dir / "train_log.csv", step) if rank == 0 else (None, None)
    manifest = None
    started = time.time() - wall
    bar = tqdm(total=config.steps, initial=step, desc="train", unit="step", disable=rank != 0)
    while step < config.steps:
        last = train_step(model, optimisers, data, config, generator, device)
        step += 1
        bar.update(1)
        if step % config.log_every == 0 or step == config.steps:
            bar.set_postfix({k: f"{v:.3g}" for k, v in last.items()})
            if log is not None:
                log.writerow({"step": step, "seconds": round(time.time() - started, 2), **last})
                log_handle.flush()
        if rank == 0 and (step % config.save_every == 0 or step == config.steps):
            manifest = save(out, run_dir, model, optimisers, generator, step, data,
                            (model_config, config), time.time() - started, last, device)
    bar.close()
    if log_handle is not None:
        log_handle.close()
    if rank == 0 and manifest is None:
        # resumed from a run state saved at the last step, whose bundle save may have been
        # killed: write it (the same weights and id if it had landed)
        manifest = save(out, run_dir, model, optimisers, generator, step, data,
                        (model_config, config), wall, last, device)
    return manifest


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m model.train", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", type=Path, default=Path("configs/default.toml"))
    parser.add_argument("--out", type=Path, required=True, help="bundle directory to write")
    parser.add_argument("--run-dir", type=Path, help="run state and logs (default runs/NAME)")
    parser.add_argument("--resume", action="store_true", help="continue from the run state")
    parser.add_argument("--steps", type=int)
    parser.add_argument("--batch-size", type=int)
    parser.add_argument("--shapes", type=str, help="shape data set (overrides the config)")
    parser.add_argument("--poses", type=str, help="pose data set (overrides the config)")
    parser.add_argument("--discriminator", choices=["code", "geometry"],
                        help="code: DSPP; geometry: the paper's baseline in the original space")
    parser.add_argument("--device", choices=["auto", "cpu", "cuda"], default="auto")
    args = parser.parse_args(argv)
    distributed = "RANK" in os.environ and int(os.environ.get("WORLD_SIZE", "1")) > 1
    if distributed:
        backend = "nccl" if args.device != "cpu" and torch.cuda.is_available() else "gloo"
        dist.init_process_group(backend)
    try:
        model_config, config = load_config(args.config, vars(args))
        run_dir = args.run_dir or Path("runs") / args.out.name
        manifest = train(model_config, config, args.out, run_dir, args.resume, args.device)
        if manifest is not None:
            metrics = manifest["metrics"]["reconstruction"]["test"]
            print(f"wrote {args.out} ({manifest['bundle_id']}), held-out test errors {metrics}")
        return 0
    except (ValueError, FileNotFoundError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    finally:
        if distributed:
            dist.destroy_process_group()


if __name__ == "__main__":
    sys.exit(main())
