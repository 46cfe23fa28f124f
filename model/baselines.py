"""The priors DSPP is compared with, and one interface over all of them.

- PCA + Gaussian: the linear subspace of SMPL-style models (the paper's foil). Shapes: the first
  `shape_latent` principal directions of the training bodies with a Gaussian over their
  coefficients; poses: the same over the 6D rotations of the training poses.
- VAE: the auto-encoders of DSPP with the same layer sizes, trained as variational auto-encoders
  (the approach of VPoser) and sampled by decoding z ~ N(0, I).
- The geometry-space GAN is a DSPP bundle trained with `--discriminator geometry`.

Every prior reconstructs (B, V, 3) rest bodies and (B, J, 3, 3) poses, and samples both.
"""

import json
import time
from dataclasses import asdict
from pathlib import Path
from typing import Protocol

import torch
from safetensors.torch import load_file, save_file
from torch import nn
from tqdm import tqdm

from model.io import atomic_directory, write_json
from model.networks import DSPP, ModelConfig, PoseAutoEncoder, ShapeAutoEncoder, mlp
from model.plausibility import PlausibilityCheck, redraw_implausible
from model.rotations import matrix_to_6d, sixd_to_matrix
from model.train import TrainConfig, TrainingData, fit_pca, pose_error, shape_error


class Prior(Protocol):
    """What the evaluation needs of a method."""

    name: str

    def reconstruct_shapes(self, vertices: torch.Tensor) -> torch.Tensor: ...

    def reconstruct_poses(self, rotations: torch.Tensor) -> torch.Tensor: ...

    def sample_shapes(self, count: int, generator: torch.Generator) -> torch.Tensor: ...

    def sample_poses(self, count: int, generator: torch.Generator) -> torch.Tensor: ...


class LatentPrior:
    """Reconstructs through a pair of auto-encoders and samples by decoding codes; subclasses
    say how the codes are drawn."""

    def __init__(self, name: str, shape_ae: nn.Module, pose_ae: nn.Module):
        self.name, self.shape_ae, self.pose_ae = name, shape_ae, pose_ae

    def shape_codes(self, count: int, generator: torch.Generator) -> torch.Tensor:
        raise NotImplementedError

    def pose_codes(self, count: int, generator: torch.Generator) -> torch.Tensor:
        raise NotImplementedError

    @torch.no_grad()
    def reconstruct_shapes(self, vertices):
        return self.shape_ae.decode(self.shape_ae.encode(vertices))

    @torch.no_grad()
    def reconstruct_poses(self, rotations):
        return self.pose_ae.decode(self.pose_ae.encode(rotations))

    @torch.no_grad()
    def sample_shapes(self, count, generator):
        return self.shape_ae.decode(self.shape_codes(count, generator))

    @torch.no_grad()
    def sample_poses(self, count, generator):
        return self.pose_ae.decode(self.pose_codes(count, generator))


class GanPrior(LatentPrior):
    """A trained DSPP network set (code or geometry discriminator): z -> generator -> decoder.
    With a plausibility check (a bundle's, as the service applies it), pose samples that fail it
    are drawn again (`model.plausibility.redraw_implausible`)."""

    def __init__(self, name: str, net: DSPP, check: PlausibilityCheck | None = None):
        self.net = net.eval()
        self.check = check
        super().__init__(name, net.shape_ae, net.pose_ae)

    def shape_codes(self, count, generator):
        z = torch.randn(count, self.net.config.shape_noise, generator=generator)
        # the population trained on, as the real bodies it is scored against
        return self.net.sample_shape_codes(z, generator=generator, adults=False)

    def pose_codes(self, count, generator, labels: torch.Tensor | None = None):
        """`labels`: the categories of a conditioned generator (default: drawn in proportion
        to the training poses)."""
        width = self.net.config.pose_noise
        z = torch.randn(count, width, generator=generator)
        if labels is None and self.net.config.pose_categories:
            labels = self.net.pose_labels(count, generator)

        def draw(rows: torch.Tensor, attempt: int) -> torch.Tensor:
            noise = z[rows] if attempt == 0 else torch.randn(len(rows), width, generator=generator)
            return self.net.pose_gen(noise, None if labels is None else labels[rows])

        if self.check is None:
            return draw(torch.arange(count), 0)
        return redraw_implausible(draw, lambda codes: self.check.implausible(
            self.pose_ae.decode(codes)), count)


class CodeGaussianPrior(LatentPrior):
    """A full-covariance Gaussian fitted to a DSPP bundle's own codes of the training data,
    decoded by its decoders: the row the latent GAN has to beat (a GAN that does worse than
    the Gaussian of its own codes has not learned their distribution)."""

    def __init__(self, net: DSPP, data: TrainingData):
        super().__init__("codes gaussian", net.shape_ae, net.pose_ae)
        with torch.no_grad():
            self.shape = self._fit(net.shape_ae.encoder(data.shape_coeffs))
            self.pose = self._fit(net.pose_ae.encode(data.pose_rotations))

    @staticmethod
    def _fit(codes: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and Cholesky factor of the codes' covariance (jittered to stay positive)."""
        codes = codes.double()
        mean = codes.mean(0)
        cov = torch.cov((codes - mean).T).reshape(codes.shape[1], codes.shape[1])
        cov += torch.eye(len(cov), dtype=cov.dtype) * 1e-9 * cov.diagonal().mean().clamp_min(1e-12)
        return mean.float(), torch.linalg.cholesky(cov).float()

    @staticmethod
    def _draw(fit: tuple[torch.Tensor, torch.Tensor], count: int, generator: torch.Generator):
        mean, chol = fit
        return mean + torch.randn(count, len(mean), generator=generator) @ chol.T

    def shape_codes(self, count, generator):
        return self._draw(self.shape, count, generator)

    def pose_codes(self, count, generator):
        return self._draw(self.pose, count, generator)


# --- PCA + Gaussian --------------------------------------------------------------------------

class LinearGaussian:
    """x = mean + (z * std) @ components, z ~ N(0, I): principal components with a diagonal
    Gaussian over the coefficients, which PCA makes uncorrelated."""

    def __init__(self, mean: torch.Tensor, components: torch.Tensor, std: torch.Tensor):
        self.mean, self.components, self.std = mean, components, std

    @classmethod
    def fit(cls, x: torch.Tensor, size: int, seed: int = 0) -> "LinearGaussian":
        mean, components = fit_pca(x, size, seed)
        std = ((x - mean) @ components.T).std(0)
        return cls(mean, components, std)

    def project(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) @ self.components.T

    def unproject(self, coeffs: torch.Tensor) -> torch.Tensor:
        return coeffs @ self.components + self.mean

    def sample(self, count: int, generator: torch.Generator) -> torch.Tensor:
        z = torch.randn(count, len(self.std), generator=generator)
        return self.unproject(z * self.std)


class PcaPrior:
    name = "pca"

    def __init__(self, shapes: LinearGaussian, poses: LinearGaussian):
        self.shapes, self.poses = shapes, poses

    @classmethod
    def fit(cls, data: TrainingData, config: ModelConfig) -> "PcaPrior":
        """The shape PCA is the leading part of the training basis that DSPP's auto-encoder
        also uses (fitted on the same training bodies); the pose PCA is fitted on 6D rotations."""
        size = config.shape_latent
        shapes = LinearGaussian(data.mean, data.basis[:size], data.coeff_std[:size])
        poses = LinearGaussian.fit(matrix_to_6d(data.pose_rotations).flatten(1), config.pose_latent)
        return cls(shapes, poses)

    def reconstruct_shapes(self, vertices):
        flat = vertices.flatten(1)
        return self.shapes.unproject(self.shapes.project(flat)).unflatten(1, (-1, 3))

    def reconstruct_poses(self, rotations):
        sixd = matrix_to_6d(rotations).flatten(1)
        return sixd_to_matrix(self.poses.unproject(self.poses.project(sixd)).unflatten(1, (-1, 6)))

    def sample_shapes(self, count, generator):
        return self.shapes.sample(count, generator).unflatten(1, (-1, 3))

    def sample_poses(self, count, generator):
        return sixd_to_matrix(self.poses.sample(count, generator).unflatten(1, (-1, 6)))


# --- VAE -------------------------------------------------------------------------------------

class Variational(nn.Module):
    """Turns an auto-encoder into a VAE: the encoder's last layer gives a mean and a log
    variance per latent dimension; `encode` returns the mean."""

    def __init__(self, autoencoder: ShapeAutoEncoder | PoseAutoEncoder, latent: int):
        super().__init__()
        self.ae = autoencoder
        first = self.ae.encoder[0].in_features
        hidden = self.ae.encoder[0].out_features
        self.ae.encoder = mlp([first, hidden, hidden, 2 * latent])

    def distribution(self, encoder_input: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, log_var = self.ae.encoder(encoder_input).chunk(2, dim=1)
        return mean, log_var.clamp(-20.0, 10.0)

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        return self.ae.encode(x).chunk(2, dim=1)[0]

    def decode(self, code: torch.Tensor) -> torch.Tensor:
        return self.ae.decode(code)


def kl_divergence(mean: torch.Tensor, log_var: torch.Tensor) -> torch.Tensor:
    """KL(N(mean, var) || N(0, I)) summed over dimensions, averaged over the batch."""
    return 0.5 * (mean.pow(2) + log_var.exp() - 1.0 - log_var).sum(1).mean()


class VaeNets(nn.Module):
    def __init__(self, config: ModelConfig):
        super().__init__()
        self.config = config
        self.shape = Variational(ShapeAutoEncoder(config), config.shape_latent)
        self.pose = Variational(PoseAutoEncoder(config), config.pose_latent)


# A Gaussian decoder with a fixed per-coordinate standard deviation sigma. The shape loss is the
# squared error summed over coordinates and averaged over the V vertices, so its negative
# log-likelihood is V * loss / (2 sigma^2) and the KL weight in its units is 2 sigma^2 / V; the
# pose loss is summed over all rotation-matrix entries, so its KL weight is 2 sigma^2.
VAE_SHAPE_SIGMA_MM = 3.0
VAE_POSE_SIGMA = 0.1  # rotation-matrix entries


def vae_step(nets: VaeNets, optimiser, coeffs: torch.Tensor, rotations: torch.Tensor,
             shape_sigma_mm: float = VAE_SHAPE_SIGMA_MM, pose_sigma: float = VAE_POSE_SIGMA):
    """One step on both VAEs: reconstruction of a reparameterised sample plus the weighted KL."""
    c = nets.config
    mean, log_var = nets.shape.distribution(coeffs)
    code = mean + torch.randn_like(mean) * (0.5 * log_var).exp()
    ae = nets.shape.ae
    rec_shape = shape_error(ae.decoder(code), coeffs, ae.coeff_std, c.vertex_count)
    kl_shape = kl_divergence(mean, log_var)
    shape_weight = 2 * shape_sigma_mm**2 / c.vertex_count

    sixd = matrix_to_6d(rotations).flatten(1)
    mean, log_var = nets.pose.distribution(sixd)
    decoded = nets.pose.decode(mean + torch.randn_like(mean) * (0.5 * log_var).exp())
    rec_pose = pose_error(decoded, rotations)
    kl_pose = kl_divergence(mean, log_var)
    pose_weight = 2 * pose_sigma**2

    loss = rec_shape + shape_weight * kl_shape + rec_pose + pose_weight * kl_pose
    optimiser.zero_grad(set_to_none=True)
    loss.backward()
    optimiser.step()
    return {"shape_rec_mm": rec_shape.detach().sqrt().item(), "shape_kl": kl_shape.item(),
            "pose_rec": rec_pose.item(), "pose_kl": kl_pose.item()}


def train_vae(model_config: ModelConfig, config: TrainConfig, out: Path,
              data: TrainingData | None = None, shape_sigma_mm: float = VAE_SHAPE_SIGMA_MM,
              pose_sigma: float = VAE_POSE_SIGMA) -> Path:
    """Train both VAEs with DSPP's budget (steps, batch size, auto-encoder optimiser) on the
    same training data and write `out` (weights.safetensors, config.json) atomically."""
    torch.set_num_threads(config.threads)
    torch.manual_seed(config.seed)
    data = data or TrainingData(config, model_config.shape_basis)
    nets = VaeNets(model_config)
    nets.shape.ae.set_basis(data.mean, data.basis, data.coeff_std)
    optimiser = torch.optim.Adam(nets.parameters(), lr=config.lr,
                                 betas=(config.beta1, config.beta2), foreach=True)
    generator = torch.Generator().manual_seed(config.seed)
    started = time.time()
    with tqdm(range(config.steps), desc="vae", unit="step") as bar:
        for step in bar:
            coeffs, rotations = data.batch(config.batch_size, generator, "cpu")
            losses = vae_step(nets, optimiser, coeffs, rotations, shape_sigma_mm, pose_sigma)
            if (step + 1) % config.log_every == 0:
                bar.set_postfix({k: f"{v:.3g}" for k, v in losses.items()})
    with atomic_directory(out) as tmp:
        save_file({k: v.contiguous() for k, v in nets.state_dict().items()},
                  tmp / "weights.safetensors")
        write_json(tmp / "config.json", {"model": asdict(model_config), "train": asdict(config),
                                         "sigma": {"shape_mm": shape_sigma_mm, "pose": pose_sigma},
                                         "wall_seconds": round(time.time() - started, 1),
                                         "final_losses": losses})
    return out


class VaePrior(LatentPrior):
    """Codes z ~ N(0, I) through the VAE's decoders."""

    def __init__(self, nets: VaeNets):
        self.nets = nets.eval()
        super().__init__("vae", nets.shape, nets.pose)

    @classmethod
    def load(cls, path: Path) -> "VaePrior":
        path = Path(path)
        config = ModelConfig.from_dict(json.loads((path / "config.json").read_text())["model"])
        nets = VaeNets(config)
        nets.load_state_dict(load_file(path / "weights.safetensors"))
        return cls(nets)

    def shape_codes(self, count, generator):
        return torch.randn(count, self.nets.config.shape_latent, generator=generator)

    def pose_codes(self, count, generator):
        return torch.randn(count, self.nets.config.pose_latent, generator=generator)
