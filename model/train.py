"""Train the DSPP networks and write the checkpoint bundle.

    python -m model.train --config configs/default.toml --out checkpoints/NAME [--resume]
    torchrun --nproc_per_node 2 -m model.train --config ... --out ...   (data-parallel)
    python -m model.train --config ... --out checkpoints/NEW --priors-from checkpoints/OLD

Each step is the paper's cycle: (1) both auto-encoders on a batch of real shapes and poses,
(2) both discriminators on the updated real codes and on generated codes, (3) both generators
with the non-saturating loss -log psi(phi(z)). Then, for each domain with `*_prior_steps`, the
prior stage: a fresh GAN trained on the frozen codes of the finished auto-encoder (its width
`*_gan_hidden`, its own steps), in place of the jointly trained one. `--priors-from` runs only
that stage, on a bundle's auto-encoders. Run state (step, optimisers, RNG) lives in
runs/NAME/state.pt (the prior stage's in runs/NAME/prior_DOMAIN.pt), so `--resume` continues
where a killed run last saved.
"""

import argparse
import contextlib
import copy
import csv
import math
import os
import sys
import time
import tomllib
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
import torch.nn.functional as F
from tqdm import tqdm

from model.bundle import load_bundle, make_assets, save_bundle
from model.calibration import (
    LatentMonitor,
    calibrate_noise_scale,
    calibration_noise,
    fit_phenotype,
    noise_scaled,
)
from model.conditions import COLUMNS, HEIGHT, MASS, WAIST, condition_table
from model.data.poses import PoseData
from model.data.shapes import ShapeData
from model.device import pick_device
from model.io import atomic_write
from model.measure import differentiable_measures
from model.networks import DSPP, Discriminator, Generator, ModelConfig
from model.plausibility import learned_limits
from model.rotations import geodesic_deg, quat_to_matrix

LOG_COLUMNS = ["step", "seconds", "shape_rec_mm", "pose_rec", "d_shape", "g_shape", "d_pose",
               "g_pose", "shape_spread_min", "shape_spread_max", "shape_shift_max",
               "pose_spread_min", "pose_spread_max", "pose_shift_max"]


@dataclass
class TrainConfig:
    """Training settings; the defaults are configs/default.toml's (a test keeps them equal)."""

    seed: int = 0
    shapes: str = "data/shapes"
    poses: str = "data/poses"
    steps: int = 16000
    batch_size: int = 64
    lr: float = 1e-3  # auto-encoders
    beta1: float = 0.9
    beta2: float = 0.999
    gan_lr: float = 2e-4  # generators and discriminators: the DCGAN settings
    gan_beta1: float = 0.5
    shape_ae_steps: int = 3000  # the shape auto-encoder trains for these first steps only
    lr_final: float = 0.05  # every learning rate follows a cosine down to this fraction
    ema_decay: float = 0.999  # samples come from a moving average of the generator (0: off)
    r1_gamma: float = 1.0  # gradient penalty on real codes, in standardised units (0: off)
    pose_loss_weight: float = 1.0
    # The pose GAN conditioned on the pose data set's categories (an extension of the paper;
    # ModelConfig.pose_categories is set from the data), and training poses drawn with weights
    # n_category^-pose_balance (0: every pose alike; 1: every category alike).
    pose_conditioning: bool = True
    pose_balance: float = 0.5
    # The shape GAN conditioned on the bodies' sex blend, age, height, mass and waist
    # (model/conditions.py), when the shape data set records ages.
    shape_conditioning: bool = True
    # The generated body's measured height, mass and waist against its conditions, squared in
    # standardised units, times this, joins the shape generator's loss (0: off). The conditions
    # of a training body are its measurements, so a generated body should measure them too.
    condition_loss_weight: float = 10.0
    # The prior stage, per domain (0: off, the jointly trained GAN is served): a fresh GAN
    # trained for this many steps on the frozen codes of the finished auto-encoder. The GAN
    # never shapes the codes, so it may train after them, and longer: the pose prior's held-out
    # coverage grows with steps and width where the joint cycle's steps are spent on the
    # auto-encoders (docs/evaluation.md, "Poses by category").
    shape_prior_steps: int = 32000
    pose_prior_steps: int = 64000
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
        return ModelConfig.from_dict({**ModelConfig().to_dict(), **model}), TrainConfig(**train)
    except TypeError as error:
        raise ValueError(f"{path}: {error}") from None


# --- data ------------------------------------------------------------------------------------

def fit_pca(x: torch.Tensor, size: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(N, D) samples -> their (D,) mean and (<= size, D) leading principal directions, as
    orthonormal rows. Randomised (torch.pca_lowrank, 8 extra directions, 4 power iterations;
    seeded, so the same data give the same basis): for 2,000 bodies of 41,154 coordinates a
    fraction of a full SVD's time."""
    mean = x.mean(0)
    torch.manual_seed(seed)
    _, _, v = torch.pca_lowrank(x - mean, q=min(size + 8, *x.shape), center=False, niter=4)
    return mean, v[:, :size].T.contiguous()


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
        self.mean, self.basis = fit_pca(sample, basis_size, config.seed)
        if self.basis.shape[0] < basis_size:  # tiny data sets: pad with zero directions
            pad = torch.zeros(basis_size - self.basis.shape[0], self.basis.shape[1])
            self.basis = torch.cat([self.basis, pad])
        raw = self._project(vertices, train)
        self.coeff_std = raw.std(0).clamp_min(1e-8) if len(raw) > 1 else torch.ones(basis_size)
        self.shape_coeffs = raw / self.coeff_std
        # The training bodies' conditions (raw, and standardised for the networks), or None.
        self.condition_table = self.condition_mean = self.condition_std = None
        self.shape_conditions = None
        if config.shape_conditioning and "age_years" in self.shapes.params:
            table = torch.from_numpy(condition_table(self.shapes.params)[train])
            self.condition_table = table
            self.condition_mean = table.mean(0)
            self.condition_std = table.std(0).clamp_min(1e-6) if len(table) > 1 \
                else torch.ones(table.shape[1])
            self.shape_conditions = (table - self.condition_mean) / self.condition_std
        self.faces = torch.from_numpy(self.shapes.template["faces"]).long()
        self.waist_loop = torch.from_numpy(self.shapes.template["waist_loop"]).long()
        train_poses = self.poses.split("train")
        self.pose_rotations = quat_to_matrix(torch.from_numpy(self.poses.quats[train_poses]))
        self.pose_labels = torch.from_numpy(self.poses.category[train_poses]).long()
        counts = torch.bincount(self.pose_labels, minlength=len(self.poses.category_names))
        self.pose_label_prior = counts.double() / counts.sum().clamp_min(1)
        self.pose_balance = config.pose_balance
        self.pose_weights = counts.double().clamp_min(1).pow(-config.pose_balance)[
            self.pose_labels]
        self.fingerprint = {"shapes": self.shapes.meta["fingerprint"],
                            "poses": self.poses.meta["fingerprint"]}

    @classmethod
    def of_network(cls, config: TrainConfig, net: DSPP) -> "TrainingData":
        """The data sets as a trained network reads them: in its own PCA basis, not one fitted
        anew. A data set rebuilt on another machine has other bits, and its PCA came out with
        71 of the 128 directions' signs flipped, which the frozen encoder reads as other bodies
        (held-out bodies through the default bundle's auto-encoder: 30.6 mm off, against 1.9)."""
        data = cls(config, net.config.shape_basis)
        ae = net.shape_ae
        data.use_basis(ae.mean, ae.basis, ae.coeff_std)
        return data

    def use_basis(self, mean: torch.Tensor, basis: torch.Tensor, coeff_std: torch.Tensor) -> None:
        """Project the training shapes on a resumed model's own basis. The randomised PCA is
        seeded, but its bits depend on the thread count: resumed with 2 threads instead of 1,
        the basis came out different, and the frozen auto-encoder, fed coefficients of another
        basis, went from 2.4 to 4.4 mm."""
        self.mean, self.basis, self.coeff_std = mean.cpu(), basis.cpu(), coeff_std.cpu()
        self.shape_coeffs = self._project(self.shapes.vertices,
                                          self.shapes.split("train")) / self.coeff_std

    def _project(self, vertices, index, chunk: int = 512) -> torch.Tensor:
        parts = [(torch.from_numpy(np.array(vertices[index[i:i + chunk]])).flatten(1) - self.mean)
                 @ self.basis.T for i in range(0, len(index), chunk)]
        return torch.cat(parts)

    def batch(self, size: int, generator: torch.Generator, device, with_labels: bool = False):
        """Random training shapes and poses (and the poses' category labels and the shapes'
        standardised conditions, None when unconditioned)."""
        s = torch.randint(len(self.shape_coeffs), (size,), generator=generator)
        if self.pose_balance:
            p = torch.multinomial(self.pose_weights, size, replacement=True, generator=generator)
        else:
            p = torch.randint(len(self.pose_rotations), (size,), generator=generator)
        batch = self.shape_coeffs[s].to(device), self.pose_rotations[p].to(device)
        if not with_labels:
            return batch
        conditions = None if self.shape_conditions is None else self.shape_conditions[s].to(device)
        return *batch, self.pose_labels[p].to(device), conditions

    def skin_fit_poses(self, count: int = 4096) -> np.ndarray:
        """(P, C, 4) training poses to re-fit the 4-influence skin over, at most `count` drawn
        once by seed: all 29k would cost about a minute at every save (6.5 s per 2,398)."""
        index = self.poses.split("train")
        if len(index) > count:
            rng = np.random.default_rng(0)
            index = np.sort(rng.choice(index, count, replace=False))
        return self.poses.quats[index]

    def pose_category_info(self) -> dict:
        """The manifest's `pose_categories`: names in label order, the upright everyday ones,
        and the clips and frames of each, in all and per split (before mirroring)."""
        return {"names": list(self.poses.category_names), "everyday": self.poses.everyday,
                "counts": self.poses.meta.get("categories", {})}


# --- one training cycle ----------------------------------------------------------------------

def shape_error(decoded: torch.Tensor, coeffs: torch.Tensor, coeff_std: torch.Tensor,
                vertex_count: int) -> torch.Tensor:
    """Mean squared per-vertex error in mm^2 (equation 1) of decoded whitened PCA coefficients
    against the real ones (the basis is orthonormal, so this is the vertex error up to the PCA's
    fixed residual)."""
    error = (decoded - coeffs) * coeff_std
    return error.pow(2).sum(1).mean() * 1e6 / vertex_count


def pose_error(decoded: torch.Tensor, rotations: torch.Tensor) -> torch.Tensor:
    """Squared Frobenius error of the (B, J, 3, 3) joint rotation matrices, summed over joints
    (equation 2)."""
    return (decoded - rotations).pow(2).sum((1, 2, 3)).mean()


def shape_rec_loss(model: DSPP, coeffs: torch.Tensor) -> torch.Tensor:
    ae = model.shape_ae
    return shape_error(ae.decoder(ae.encoder(coeffs)), coeffs, ae.coeff_std,
                       model.config.vertex_count)


def pose_rec_loss(model: DSPP, rotations: torch.Tensor) -> torch.Tensor:
    return pose_error(model.pose_ae.decode(model.pose_ae.encode(rotations)), rotations)


MEASURED_COLUMNS = [HEIGHT, MASS, WAIST]  # differentiable_measures' order
# Bodies of a batch measured for the loss: a whole batch of 64 cost 0.3 s a step on this CPU
# (the volume, forward and backward), four times the rest of the step.
CONDITION_LOSS_ROWS = 16


def measured_condition_loss(model: DSPP, codes: torch.Tensor, conditions: torch.Tensor,
                            data: "TrainingData") -> torch.Tensor:
    """Mean squared error, in standardised units, of the decoded bodies' measured height, mass
    and waist against their (standardised) conditions, over the first CONDITION_LOSS_ROWS."""
    codes, conditions = codes[:CONDITION_LOSS_ROWS], conditions[:CONDITION_LOSS_ROWS]
    vertices = model.shape_ae.decode(codes)
    device = vertices.device
    measured = differentiable_measures(vertices, data.faces.to(device), data.waist_loop.to(device))
    mean = model.condition_mean[MEASURED_COLUMNS]
    std = model.condition_std[MEASURED_COLUMNS]
    return ((measured - mean) / std - conditions[:, MEASURED_COLUMNS]).pow(2).mean()


def discriminator_inputs(model: DSPP, coeffs, rotations, z_shape, z_pose, labels=None,
                         conditions=None):
    """Real and generated inputs of both discriminators: codes, or geometry for the baseline.
    Generated shapes take the real shapes' conditions, generated poses their categories."""
    fake_shape_code = model.shape_gen(z_shape, conditions=conditions)
    fake_pose_code = model.pose_gen(z_pose, labels)  # the real poses' categories, if conditioned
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
            """One parameter group per network (shape, pose): their schedules may differ."""
            groups = [{"params": list(m.parameters())} for m in modules]
            return torch.optim.Adam(groups, lr=lr, betas=(beta1, config.beta2), foreach=True)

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


def discriminator_loss(disc, real: torch.Tensor, fake: torch.Tensor, r1_gamma: float,
                       labels: torch.Tensor | None = None,
                       conditions: torch.Tensor | None = None):
    """-log psi(real) - log(1 - psi(fake)), plus R1 (Mescheder et al. 2018): gamma / 2 times the
    squared gradient norm of the logit at real inputs, taken in the discriminator's standardised
    units so that one gamma suits both domains whatever their code scale."""
    if r1_gamma <= 0:
        return (F.softplus(-disc(real, labels, conditions)).mean()
                + F.softplus(disc(fake, labels, conditions)).mean())
    real = real.detach().requires_grad_(True)
    logits = disc(real, labels, conditions)
    (grad,) = torch.autograd.grad(logits.sum(), real, create_graph=True)
    penalty = (grad.flatten(1) * disc.code_std).pow(2).sum(1).mean()
    return (F.softplus(-logits).mean() + F.softplus(disc(fake, labels, conditions)).mean()
            + 0.5 * r1_gamma * penalty)


class GeneratorAverage:
    """An exponential moving average of both generators' weights (Karras et al. 2018). The
    averaged generators are the ones that sample: in the logs, the held-out metrics and the
    bundle; the live ones keep training."""

    def __init__(self, model: DSPP, decay: float):
        self.decay = decay
        self.shape = copy.deepcopy(model.shape_gen).requires_grad_(False)
        self.pose = copy.deepcopy(model.pose_gen).requires_grad_(False)

    @torch.no_grad()
    def update(self, model: DSPP) -> None:
        for average, live in ((self.shape, model.shape_gen), (self.pose, model.pose_gen)):
            torch._foreach_lerp_(list(average.parameters()), list(live.parameters()),
                                 1.0 - self.decay)

    def state_dict(self) -> dict:
        return {"shape": self.shape.state_dict(), "pose": self.pose.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.shape.load_state_dict(state["shape"])
        self.pose.load_state_dict(state["pose"])

    @contextlib.contextmanager
    def swapped_in(self, model: DSPP):
        """The model with the averaged generators in place of the live ones, for a while."""
        live = model.shape_gen, model.pose_gen
        model.shape_gen, model.pose_gen = self.shape, self.pose
        try:
            yield model
        finally:
            model.shape_gen, model.pose_gen = live


def learning_rate_factor(step: int, total: int, final: float) -> float:
    """Cosine from 1 at step 0 to `final` at step `total`."""
    progress = min(step / max(total, 1), 1.0)
    return final + (1.0 - final) * 0.5 * (1.0 + math.cos(math.pi * progress))


def set_learning_rates(optimisers: "Optimisers", config: TrainConfig, step: int) -> None:
    """The shape auto-encoder's cosine spans its `shape_ae_steps`, all others the whole run."""
    shape_group, pose_group = optimisers.ae.param_groups
    for group, base, total in ((shape_group, config.lr, config.shape_ae_steps),
                               (pose_group, config.lr, config.steps),
                               *((g, config.gan_lr, config.steps) for g in
                                 optimisers.d.param_groups + optimisers.g.param_groups)):
        group["lr"] = base * learning_rate_factor(step, total, config.lr_final)


def train_step(model: DSPP, optimisers: Optimisers, data: TrainingData, config: TrainConfig,
               generator: torch.Generator, device, average: GeneratorAverage | None = None,
               train_shape_ae: bool = True) -> dict[str, float]:
    c = model.config
    coeffs, rotations, labels, conditions = data.batch(config.batch_size, generator, device,
                                                       with_labels=True)
    labels = labels if c.pose_categories else None
    conditions = conditions if c.shape_conditions else None
    # 1. auto-encoders on real data; the shape one only during its first `shape_ae_steps`
    # (trained for the whole run, it overfits: 2.25 mm on held-out bodies against PCA's 2.12)
    with torch.set_grad_enabled(train_shape_ae):
        rec_shape = shape_rec_loss(model, coeffs)
    rec_pose = pose_rec_loss(model, rotations)
    loss = config.pose_loss_weight * rec_pose
    update(optimisers.ae, loss + rec_shape if train_shape_ae else loss)

    # 2. discriminators on the updated real codes and on generated codes
    z_shape = torch.randn(config.batch_size, c.shape_noise, generator=generator).to(device)
    z_pose = torch.randn(config.batch_size, c.pose_noise, generator=generator).to(device)
    with torch.no_grad():
        (real_s, fake_s), (real_p, fake_p) = discriminator_inputs(
            model, coeffs, rotations, z_shape, z_pose, labels, conditions)
        model.shape_disc.observe(real_s)
        model.pose_disc.observe(real_p)
    # -log psi(real) - log(1 - psi(fake)), with psi = sigmoid(logit), plus the R1 penalty
    d_shape = discriminator_loss(model.shape_disc, real_s, fake_s, config.r1_gamma,
                                 conditions=conditions)
    d_pose = discriminator_loss(model.pose_disc, real_p, fake_p, config.r1_gamma, labels)
    update(optimisers.d, d_shape + d_pose)

    # 3. generators, non-saturating: -log psi(phi(z))
    (_, fake_s), (_, fake_p) = discriminator_inputs(model, coeffs, rotations, z_shape, z_pose,
                                                    labels, conditions)
    g_shape = F.softplus(-model.shape_disc(fake_s, conditions=conditions)).mean()
    if conditions is not None and config.condition_loss_weight > 0:
        rows = slice(0, CONDITION_LOSS_ROWS)
        g_shape = g_shape + config.condition_loss_weight * measured_condition_loss(
            model, model.shape_gen(z_shape[rows], conditions=conditions[rows]), conditions, data)
    g_pose = F.softplus(-model.pose_disc(fake_p, labels)).mean()
    update(optimisers.g, g_shape + g_pose)
    if average is not None:
        average.update(model)
    return {"shape_rec_mm": rec_shape.detach().sqrt().item(), "pose_rec": rec_pose.item(),
            "d_shape": d_shape.item(), "g_shape": g_shape.item(), "d_pose": d_pose.item(),
            "g_pose": g_pose.item()}


# --- the prior stage: a domain's GAN trained anew on frozen codes ----------------------------

PRIOR_DOMAINS = ("shape", "pose")
PRIOR_LOG_COLUMNS = ["step", "d", "g"]


@dataclass
class RealCodes:
    """A split's codes and what a conditioned GAN takes beside them: the poses' categories
    (with training's sampling weights, `pose_balance`) or the bodies' standardised conditions."""

    codes: torch.Tensor
    labels: torch.Tensor | None = None
    conditions: torch.Tensor | None = None
    weights: torch.Tensor | None = None

    def batch(self, size: int, generator: torch.Generator):
        if self.weights is None:
            index = torch.randint(len(self.codes), (size,), generator=generator)
        else:
            index = torch.multinomial(self.weights, size, replacement=True, generator=generator)
        return (self.codes[index], *(None if x is None else x[index]
                                     for x in (self.labels, self.conditions)))


@torch.no_grad()
def pose_codes(net: DSPP, poses: PoseData, split: str, balance: float) -> RealCodes:
    """The split's pose codes and categories, weighted n_category^-balance as training draws."""
    index = poses.split(split)
    codes = torch.cat([net.pose_ae.encode(quat_to_matrix(torch.from_numpy(part)))
                       for part in np.array_split(poses.quats[index], max(1, len(index) // 8192))])
    if not net.config.pose_categories:
        return RealCodes(codes)
    labels = torch.from_numpy(poses.category[index]).long()
    counts = torch.bincount(labels, minlength=net.config.pose_categories)
    weights = counts.double().clamp_min(1).pow(-balance)[labels]
    return RealCodes(codes, labels=labels, weights=weights)


@torch.no_grad()
def shape_codes(net: DSPP, data: TrainingData, split: str) -> RealCodes:
    """The split's body codes (in `data`'s basis, which must be the network's) and their
    standardised conditions, when the network is conditioned."""
    index = data.shapes.split(split)
    codes = net.shape_ae.encoder(data._project(data.shapes.vertices, index) / data.coeff_std)
    if not net.config.shape_conditions:
        return RealCodes(codes)
    table = torch.from_numpy(condition_table(data.shapes.params)[index])
    return RealCodes(codes, conditions=net.standardise_conditions(table))


@torch.no_grad()
def training_codes(net: DSPP, data: TrainingData, domain: str) -> RealCodes:
    """The training split's codes for the prior stage, from what `data` already holds: the
    bodies' coefficients (not projected again) and conditions, the poses' categories and
    weights."""
    if domain == "pose":
        codes = torch.cat([net.pose_ae.encode(part) for part in data.pose_rotations.split(8192)])
        if not net.config.pose_categories:
            return RealCodes(codes)
        return RealCodes(codes, labels=data.pose_labels, weights=data.pose_weights)
    codes = net.shape_ae.encoder(data.shape_coeffs)
    if not net.config.shape_conditions:
        return RealCodes(codes)
    return RealCodes(codes, conditions=net.standardise_conditions(data.condition_table))


def domain_codes(net: DSPP, data: TrainingData, split: str, domain: str) -> RealCodes:
    if domain == "pose":
        return pose_codes(net, data.poses, split, data.pose_balance)
    return shape_codes(net, data, split)


def fit_prior(reals: RealCodes, model_config: ModelConfig, config: TrainConfig, domain: str,
              steps: int, frozen: DSPP | None = None, data: TrainingData | None = None,
              state_path: Path | None = None) -> tuple[Generator, Discriminator, float]:
    """A fresh generator and discriminator of `model_config`'s width for `domain`, trained on
    the fixed codes `reals` with the GAN half of the training cycle (its learning rates, R1,
    moving average). A conditioned shape GAN also takes training's measured-condition loss,
    through the `frozen` network's decoder (about 70 ms a step). Returns the sampling generator
    (the averaged one), the discriminator and the seconds trained. With `state_path`, the stage
    saves there every `save_every` steps and continues from what it finds there."""
    torch.manual_seed(config.seed)
    model = DSPP(model_config)
    gen, disc = (model.shape_gen, model.shape_disc) if domain == "shape" else (
        model.pose_gen, model.pose_disc)
    noise = model_config.shape_noise if domain == "shape" else model_config.pose_noise
    betas = (config.gan_beta1, config.beta2)
    opt_d = torch.optim.Adam(disc.parameters(), lr=config.gan_lr, betas=betas)
    opt_g = torch.optim.Adam(gen.parameters(), lr=config.gan_lr, betas=betas)
    average = GeneratorAverage(model, config.ema_decay) if config.ema_decay > 0 else None
    generator = torch.Generator().manual_seed(config.seed)
    measured = (domain == "shape" and reals.conditions is not None and frozen is not None
                and config.condition_loss_weight > 0)
    start, seconds = 0, 0.0
    if state_path is not None and state_path.exists():
        state = torch.load(state_path, weights_only=False)
        gen.load_state_dict(state["gen"])
        disc.load_state_dict(state["disc"])
        opt_d.load_state_dict(state["opt_d"])
        opt_g.load_state_dict(state["opt_g"])
        if average is not None:
            average.load_state_dict(state["average"])
        generator.set_state(state["generator"])
        start, seconds = state["step"], state["seconds"]
    started = time.time() - seconds
    log_handle, log = (None, None) if state_path is None else open_log(
        state_path.with_suffix(".csv"), start, PRIOR_LOG_COLUMNS)
    bar = tqdm(range(start, steps), initial=start, total=steps, desc=f"{domain} prior",
               unit="step")
    for step in bar:
        for optimiser in (opt_d, opt_g):
            for group in optimiser.param_groups:
                group["lr"] = config.gan_lr * learning_rate_factor(step, steps, config.lr_final)
        real, labels, conditions = reals.batch(config.batch_size, generator)
        z = torch.randn(config.batch_size, noise, generator=generator)
        disc.observe(real)
        with torch.no_grad():
            fake = gen(z, labels, conditions)
        d_loss = discriminator_loss(disc, real, fake, config.r1_gamma, labels, conditions)
        update(opt_d, d_loss)
        fake = gen(z, labels, conditions)
        g_loss = F.softplus(-disc(fake, labels, conditions)).mean()
        if measured:
            g_loss = g_loss + config.condition_loss_weight * measured_condition_loss(
                frozen, fake, conditions, data)
        update(opt_g, g_loss)
        if average is not None:
            average.update(model)
        done = step + 1
        if done % config.log_every == 0:
            losses = {"d": round(d_loss.item(), 5), "g": round(g_loss.item(), 5)}
            bar.set_postfix(losses)
            if log is not None:
                log.writerow({"step": done, **losses})
                log_handle.flush()
        if state_path is not None and (done % config.save_every == 0 or done == steps):
            atomic_torch_save({"step": done, "gen": gen.state_dict(), "disc": disc.state_dict(),
                               "opt_d": opt_d.state_dict(), "opt_g": opt_g.state_dict(),
                               "average": average.state_dict() if average else None,
                               "generator": generator.get_state(),
                               "seconds": time.time() - started}, state_path)
    bar.close()
    if log_handle is not None:
        log_handle.close()
    if average is not None:
        gen = average.shape if domain == "shape" else average.pose
    return gen, disc, time.time() - started


def fit_priors(model: DSPP, data: TrainingData, config: TrainConfig, run_dir: Path, device,
               stage_config: ModelConfig | None = None) -> dict:
    """The prior stage: each domain with `*_prior_steps` gets a fresh GAN of `stage_config`
    (default: the model's), trained on the model's frozen training codes, in place of its
    generator and discriminator. Returns what the manifest records: each domain's steps, width
    and seconds."""
    done = {}
    for domain in PRIOR_DOMAINS:
        steps = getattr(config, f"{domain}_prior_steps")
        if not steps:
            continue
        model.cpu().eval()
        gen, disc, seconds = fit_prior(training_codes(model, data, domain),
                                       stage_config or model.config, config, domain, steps,
                                       frozen=model, data=data,
                                       state_path=run_dir / f"prior_{domain}.pt")
        setattr(model, f"{domain}_gen", gen.requires_grad_(False))
        setattr(model, f"{domain}_disc", disc.requires_grad_(False))
        model.to(device).train()
        done[domain] = {"steps": steps, "width": model.config.gan_width(domain),
                        "seconds": round(seconds, 1)}
    return done


# --- evaluation ------------------------------------------------------------------------------

@torch.no_grad()
def held_out_errors(model: DSPP, data: TrainingData, split: str, max_shapes: int,
                    device) -> dict[str, float]:
    """Reconstruction errors on full meshes: per-vertex mm (mean, p95) and per-joint degrees."""
    model.eval()
    index = data.shapes.split(split)[:max_shapes]
    errors = []
    for i in range(0, len(index), 256):
        vertices = torch.from_numpy(np.array(data.shapes.vertices[index[i:i + 256]])).to(device)
        decoded = model.shape_ae.decode(model.shape_ae.encode(vertices))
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
    model.train()
    return {k: round(v, 4) for k, v in result.items()}


def validation_codes(model: DSPP, data: TrainingData, device) -> tuple[torch.Tensor, torch.Tensor]:
    """The validation bodies' codes and raw (sex blend, age) conditions."""
    index = data.shapes.split("val")
    coeffs = data._project(data.shapes.vertices, index) / data.coeff_std
    with torch.no_grad():
        codes = model.shape_ae.encoder(coeffs.to(device))
    return codes, torch.from_numpy(condition_table(data.shapes.params)[index][:, :2])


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
    atomic_write(path, lambda handle: torch.save(value, handle))


def save(out: Path, run_dir: Path, model: DSPP, optimisers: Optimisers,
         average: GeneratorAverage | None, generator, step: int, data: TrainingData, configs,
         wall_seconds: float, last: dict, device) -> dict:
    """Run state first (live networks), then the bundle, whose generators are the averaged ones
    when there is an average. A kill inside the bundle's save leaves the previous bundle in
    place (model/bundle.py swaps directories atomically) and the run state at this step, from
    which `--resume` writes the bundle again."""
    atomic_torch_save({"step": step, "model": model.state_dict(),
                       "average": average.state_dict() if average else None,
                       "optimisers": optimisers.state_dict(), "generator": generator.get_state(),
                       "wall_seconds": wall_seconds, "last": last}, run_dir / "state.pt")
    return write_bundle(out, run_dir, model, average, data, configs,
                        training_record(step, wall_seconds, last, configs), device)


def training_record(step: int, wall_seconds: float, last: dict, configs) -> dict:
    """The manifest's `training`: steps, time, the last losses and both configs."""
    model_config, train_config = configs
    return {"steps": step, "wall_seconds": round(wall_seconds, 1),
            "final_losses": {k: round(v, 5) for k, v in last.items()},
            "config": {"model": model_config.to_dict(), "train": asdict(train_config)}}


def write_bundle(out: Path, run_dir: Path, model: DSPP, average: GeneratorAverage | None,
                 data: TrainingData, configs, training: dict, device) -> dict:
    """The bundle of `model` (with the averaged generators, when there is an average): the
    shape noise calibrated and the phenotype head fitted on the training codes, the held-out
    errors, the latent match, the loss plots and the assets."""
    model_config, train_config = configs
    with contextlib.ExitStack() as stack:
        raw = stack.enter_context(average.swapped_in(model)) if average else model
        noise = calibration_noise(len(data.shape_coeffs), model_config.shape_noise)
        with torch.no_grad():
            real_codes = raw.shape_ae.encoder(data.shape_coeffs.to(device))
        conditions = None if data.shape_conditions is None else data.shape_conditions.to(device)
        scale = calibrate_noise_scale(
            lambda z: raw.shape_gen(z, conditions=conditions), real_codes, noise.to(device))
        phenotype_error = None
        if model_config.shape_conditions:
            phenotype_error = fit_phenotype(raw, real_codes, conditions[:, :2],
                                            validation_codes(raw, data, device), device)
        monitor = LatentMonitor(data.shape_coeffs, data.pose_rotations, model_config,
                                labels=data.pose_labels, conditions=data.shape_conditions)
        raw_match = monitor.report(raw)["shape"]
        sampler = stack.enter_context(noise_scaled(raw, scale))
        metrics = {split: held_out_errors(sampler, data, split, train_config.eval_shapes, device)
                   for split in ("test", "val")}
        match = monitor.report(sampler)
        plots = plot_losses(run_dir / "train_log.csv", run_dir)
        info = {
            "training": training,
            "data": data.fingerprint,
            "pose_categories": data.pose_category_info(),
            "metrics": {"reconstruction": metrics, "latent_match": match,
                        "shape_noise_scale": scale, "shape_latent_match_raw": raw_match,
                        "phenotype_error": phenotype_error},
            "attachments": [str(p) for p in [run_dir / "train_log.csv", *plots,
                                             *sorted(run_dir.glob("prior_*.csv"))]],
        }
        template = data.shapes.template
        regressor = np.load(Path(train_config.shapes) / "regressor.npy")
        assets = make_assets(template, regressor, data.skin_fit_poses())
        assets["pose_limits"] = learned_limits(data.pose_rotations.cpu())
        assets["shape_noise_scale"] = torch.tensor([scale], dtype=torch.float32)
        return save_bundle(out, sampler, assets, list(template["bone_names"]), info)


def open_log(path: Path, resume_step: int, columns: list[str] = LOG_COLUMNS):
    """The CSV log, cut back to `resume_step` when resuming."""
    rows = []
    if resume_step and path.exists():
        rows = [r for r in csv.DictReader(path.open()) if int(r["step"]) <= resume_step]
    handle = path.open("w", newline="")
    writer = csv.DictWriter(handle, fieldnames=columns)
    writer.writeheader()
    writer.writerows(rows)
    return handle, writer


def train(model_config: ModelConfig, config: TrainConfig, out: Path, run_dir: Path,
          resume: bool = False, device_name: str = "auto") -> dict | None:
    rank = dist.get_rank() if dist.is_initialized() else 0
    device = pick_device(device_name)
    torch.set_num_threads(config.threads)
    torch.manual_seed(config.seed)
    data = TrainingData(config, model_config.shape_basis)
    if config.pose_conditioning:
        model_config = replace(model_config, pose_categories=len(data.poses.category_names))
    if data.condition_table is not None:
        model_config = replace(model_config, shape_conditions=len(COLUMNS),
                               condition_rows=len(data.condition_table))
    model = DSPP(model_config)
    model.shape_ae.set_basis(data.mean, data.basis, data.coeff_std)
    if model_config.shape_conditions:
        model.condition_mean.copy_(data.condition_mean)
        model.condition_std.copy_(data.condition_std)
        model.condition_table.copy_(data.condition_table)
    if model_config.pose_categories:
        model.pose_label_prior.copy_(data.pose_label_prior)
    model.to(device).train()
    optimisers = Optimisers(model, config)
    average = GeneratorAverage(model, config.ema_decay) if config.ema_decay > 0 else None
    monitor = LatentMonitor(data.shape_coeffs, data.pose_rotations, model_config,
                            labels=data.pose_labels, conditions=data.shape_conditions)
    generator = torch.Generator().manual_seed(config.seed * 1000 + rank)
    step, wall, last = 0, 0.0, {}
    run_dir.mkdir(parents=True, exist_ok=True)
    state_path = run_dir / "state.pt"
    state_path.with_name(state_path.name + ".tmp").unlink(missing_ok=True)  # from a killed save
    if not resume:
        clear_prior_states(run_dir)
    if resume:
        if not state_path.exists():
            raise ValueError(f"--resume: no run state at {state_path}")
        state = torch.load(state_path, map_location=device, weights_only=False)
        model.load_state_dict(state["model"])
        optimisers.load_state_dict(state["optimisers"])
        if average is not None:
            average.load_state_dict(state["average"])
        generator.set_state(state["generator"])
        step, wall, last = state["step"], state["wall_seconds"], state.get("last", {})
        ae = model.shape_ae
        data.use_basis(ae.mean, ae.basis, ae.coeff_std)
        monitor = LatentMonitor(data.shape_coeffs, data.pose_rotations, model_config,
                                labels=data.pose_labels, conditions=data.shape_conditions)
        if rank:  # each rank draws its own batches
            generator.manual_seed(config.seed * 1000 + rank + step)
    log_handle, log = open_log(run_dir / "train_log.csv", step) if rank == 0 else (None, None)
    manifest = None
    started = time.time() - wall
    bar = tqdm(total=config.steps, initial=step, desc="train", unit="step", disable=rank != 0)
    while step < config.steps:
        set_learning_rates(optimisers, config, step)
        last = train_step(model, optimisers, data, config, generator, device, average,
                          train_shape_ae=step < config.shape_ae_steps)
        step += 1
        bar.update(1)
        if step % config.log_every == 0 or step == config.steps:
            with average.swapped_in(model) if average else contextlib.nullcontext(model) as m:
                spread = monitor.summary(m)
            bar.set_postfix({"shape_mm": f"{last['shape_rec_mm']:.2f}",
                             "pose": f"{last['pose_rec']:.3g}",
                             "shape_spread": f"{spread['shape_spread_min']:.2f}-"
                                             f"{spread['shape_spread_max']:.2f}",
                             "shape_shift": f"{spread['shape_shift_max']:.2f}",
                             "pose_spread": f"{spread['pose_spread_min']:.2f}-"
                                            f"{spread['pose_spread_max']:.2f}"})
            if log is not None:
                log.writerow({"step": step, "seconds": round(time.time() - started, 2), **last,
                              **{k: round(v, 4) for k, v in spread.items()}})
                log_handle.flush()
        if rank == 0 and (step % config.save_every == 0 or step == config.steps):
            manifest = save(out, run_dir, model, optimisers, average, generator, step, data,
                            (model_config, config), time.time() - started, last, device)
    bar.close()
    if log_handle is not None:
        log_handle.close()
    if rank == 0 and any(getattr(config, f"{d}_prior_steps") for d in PRIOR_DOMAINS):
        if average is not None:  # the averaged generators sample, and the stage replaces them
            model.shape_gen, model.pose_gen = average.shape, average.pose
        priors = fit_priors(model, data, config, run_dir, device)
        training = training_record(step, time.time() - started, last, (model_config, config))
        return write_bundle(out, run_dir, model, None, data, (model_config, config),
                            {**training, "priors": priors}, device)
    if rank == 0 and manifest is None:
        # resumed from a run state saved at the last step, whose bundle save may have been
        # killed: write it (the same weights and id if it had landed)
        manifest = save(out, run_dir, model, optimisers, average, generator, step, data,
                        (model_config, config), wall, last, device)
    return manifest


def refit_priors(source: Path, model_config: ModelConfig, config: TrainConfig, out: Path,
                 run_dir: Path, resume: bool = False, device_name: str = "auto") -> dict:
    """The prior stage alone, on the auto-encoders of the bundle at `source`: its domains with
    `*_prior_steps` get fresh GANs of `model_config`'s widths; all else is the bundle's. The
    data sets are read in the bundle's own basis (`TrainingData.of_network`)."""
    device = pick_device(device_name)
    torch.set_num_threads(config.threads)
    bundle = load_bundle(source)
    old = bundle.model
    refit = [d for d in PRIOR_DOMAINS if getattr(config, f"{d}_prior_steps")]
    if not refit:
        raise ValueError("--priors-from: no domain has prior steps (shape_prior_steps, "
                         "pose_prior_steps)")
    # The stage's fresh networks come from a model of every requested width, so that a domain
    # refitted alone starts from the same weights as when both are; the bundle keeps the widths
    # of the domains it does not refit.
    width = {d: f"{d}_gan_hidden" for d in PRIOR_DOMAINS}
    stage_config = replace(old.config, **{w: getattr(model_config, w) for w in width.values()})
    new_config = replace(stage_config, **{width[d]: getattr(old.config, width[d])
                                          for d in PRIOR_DOMAINS if d not in refit})
    model = DSPP(new_config)
    kept = {k: v for k, v in old.state_dict().items()
            if not any(k.startswith((f"{d}_gen.", f"{d}_disc.")) for d in refit)}
    missing, unexpected = model.load_state_dict(kept, strict=False)
    assert not unexpected and all(k.startswith(tuple(f"{d}_" for d in refit)) for k in missing)
    model.shape_gen.noise_scale = 1.0  # calibrated anew when the bundle is written
    data = TrainingData.of_network(config, model)
    run_dir.mkdir(parents=True, exist_ok=True)
    if not resume:
        clear_prior_states(run_dir)
    log = source / "train_log.csv"  # the auto-encoders' losses, for the bundle's plots
    (run_dir / "train_log.csv").write_bytes(log.read_bytes() if log.exists() else b"")
    started = time.time()
    model.to(device)
    priors = fit_priors(model, data, config, run_dir, device, stage_config)
    training = dict(bundle.manifest["training"])
    training["config"] = {"model": new_config.to_dict(), "train": asdict(config)}
    training["priors"] = {**priors, "from": bundle.manifest["bundle_id"],
                          "from_data": bundle.manifest.get("data"),
                          "wall_seconds": round(time.time() - started, 1)}
    return write_bundle(out, run_dir, model, None, data, (new_config, config), training, device)


def clear_prior_states(run_dir: Path) -> None:
    """A fresh run does not continue an earlier run's prior stage."""
    for domain in PRIOR_DOMAINS:
        for suffix in (".pt", ".csv"):
            (run_dir / f"prior_{domain}{suffix}").unlink(missing_ok=True)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m model.train", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", type=Path, default=Path("configs/default.toml"))
    parser.add_argument("--out", type=Path, required=True, help="bundle directory to write")
    parser.add_argument("--run-dir", type=Path, help="run state and logs (default runs/NAME)")
    parser.add_argument("--resume", action="store_true", help="continue from the run state")
    parser.add_argument("--priors-from", type=Path, metavar="BUNDLE",
                        help="only the prior stage, on this bundle's auto-encoders")
    parser.add_argument("--shape-prior-steps", type=int, help="the shape prior stage's steps "
                        "(overrides the config; 0: off)")
    parser.add_argument("--pose-prior-steps", type=int, help="the pose prior stage's steps")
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
        if args.priors_from:
            manifest = refit_priors(args.priors_from, model_config, config, args.out, run_dir,
                                    args.resume, args.device)
        else:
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
