"""The DSPP networks: an auto-encoder, a generator and a discriminator per domain.

Auto-encoders and generators use PReLU; discriminators leaky ReLU (see `mlp`) with spectral
normalisation on every linear layer, and return logits (psi = sigmoid(logit)). Shapes are
(B, V, 3) vertices in metres, poses (B, J, 3, 3) rotation matrices; codes and noise are (B, size).
"""

import itertools
from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import nn
from torch.nn.utils.parametrizations import spectral_norm

from model.conditions import DEFAULT_BODY, matching_rows
from model.rig import CANONICAL_JOINTS
from model.rotations import matrix_to_6d, sixd_to_matrix


@dataclass
class ModelConfig:
    vertex_count: int = 13718
    joint_count: int = len(CANONICAL_JOINTS)
    shape_basis: int = 128  # PCA basis: the shape encoder's first and decoder's last layer
    shape_latent: int = 32
    shape_noise: int = 32
    pose_latent: int = 24
    pose_noise: int = 24
    hidden: int = 256
    # The latent GANs' width, generator and discriminator, per domain (0: `hidden`). The pose
    # prior needs more than its auto-encoder: held-out coverage 0.077 at 512 against 0.045 at
    # 256 (docs/evaluation.md, "Poses by category").
    shape_gan_hidden: int = 512
    pose_gan_hidden: int = 512
    discriminator: str = "code"  # "code" (DSPP) or "geometry" (the paper's baseline)
    geometry_points: int = 512  # fixed vertices seen by the geometry-space discriminator
    shape_linear_path: bool = True  # the shape AE is PCA plus a learned correction
    generator_skip: bool = True  # a linear path z -> code beside the generator's MLP
    minibatch_std: bool = True  # the discriminators see the batch's spread as one more input
    # Pose categories the pose GAN is conditioned on (an extension of the paper; 0: none, as
    # in the paper). Training sets it from the pose data set (TrainConfig.pose_conditioning);
    # a label embedding of `category_embedding` numbers joins the pose generator's noise, and
    # the pose discriminator projects its last hidden layer on an embedding of the label. The
    # shape networks are conditioned only through `shape_conditions`.
    pose_categories: int = 0
    category_embedding: int = 8
    # Continuous body conditions the shape GAN is conditioned on (an extension of the paper; 0:
    # none). Training sets it from the shape data set (TrainConfig.shape_conditioning): the
    # standardised conditions (model/conditions.py) join the shape generator's noise, and the
    # shape discriminator sees them beside the code and projects its last hidden layer on them.
    shape_conditions: int = 0
    condition_rows: int = 0  # the training bodies' conditions the draws pick from

    def gan_width(self, domain: str) -> int:
        """The width of a domain's ("shape" or "pose") generator and discriminator."""
        return getattr(self, f"{domain}_gan_hidden") or self.hidden

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> "ModelConfig":
        """A config from a manifest; bundles written before a switch existed had it off."""
        return cls(**{**LEGACY_SWITCHES, **values})


LEGACY_SWITCHES = {"shape_linear_path": False, "generator_skip": False, "minibatch_std": False,
                   "shape_gan_hidden": 0, "pose_gan_hidden": 0}


def aligned_rows(x: torch.Tensor, floats: int = 16) -> torch.Tensor:
    """(B, k) -> the same values, each row starting on a 64-byte boundary (a view into rows
    padded to a multiple of `floats`). MKL on an AMD EPYC (AVX-512) multiplies a row that is
    not 16-byte aligned in another order: with k = 37 (the conditioned shape generator's
    input), row 1 of a 2-row block came out 1e-7 off the same row at position 0, and a body
    drawn in a batch differed from the body alone (tests/test_batching.py). Aligned rows take
    the path row 0 always took."""
    width = -(-x.shape[1] // floats) * floats
    if width == x.shape[1]:
        return x
    padded = x.new_zeros((len(x), width))
    padded[:, :x.shape[1]] = x
    return padded[:, :x.shape[1]]


def mlp(sizes: list[int], spectral: bool = False) -> nn.Sequential:
    """Linear layers with PReLU between them, or, for discriminators, spectral norm and leaky
    ReLU. The paper's plain ReLU let the code discriminators die here: after 20k steps 91% of
    the second layer's units never fired, the logits were constant (std 2e-4) and the generators,
    left without a gradient, collapsed to a fifth of the real codes' spread."""
    layers: list[nn.Module] = []
    for i, (n_in, n_out) in enumerate(itertools.pairwise(sizes)):
        linear = nn.Linear(n_in, n_out)
        layers.append(spectral_norm(linear) if spectral else linear)
        if i < len(sizes) - 2:
            layers.append(nn.LeakyReLU(0.2) if spectral else nn.PReLU(n_out))
    return nn.Sequential(*layers)


class LinearPlusCorrection(nn.Sequential):
    """(B, n_in) -> (B, n_out): the leading coefficients of the input (truncated, or padded
    with zeros) plus an MLP's correction whose last layer starts at zero. Between whitened PCA
    coefficients this starts as PCA of the smaller size and learns only what PCA misses. (The
    layers are this module's own children, so the weights keep the plain MLP's names.)"""

    def __init__(self, sizes: list[int]):
        super().__init__(*mlp(sizes))
        nn.init.zeros_(self[-1].weight)
        nn.init.zeros_(self[-1].bias)
        self.n_out = sizes[-1]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n = min(self.n_out, x.shape[1])
        linear = F.pad(x[:, :n], (0, self.n_out - n))
        return linear + super().forward(x)


class ShapeAutoEncoder(nn.Module):
    """f_shape and h_shape. The mesh enters through a fixed PCA basis of the training bodies
    (whitened coefficients) and leaves through it, with non-linear layers in between. With
    `shape_linear_path` the code is the first `shape_latent` coefficients plus a learned
    correction and the decoder is PCA plus a learned correction: the paper's plain MLPs
    reconstructed held-out bodies at 3.8 mm where PCA of the same size reaches 2.1 mm."""

    def __init__(self, config: ModelConfig):
        super().__init__()
        size, k = config.vertex_count * 3, config.shape_basis
        self.register_buffer("mean", torch.zeros(size))
        self.register_buffer("basis", torch.zeros(k, size))  # orthonormal rows
        self.register_buffer("coeff_std", torch.ones(k))
        layer = LinearPlusCorrection if config.shape_linear_path else mlp
        self.encoder = layer([k, config.hidden, config.hidden, config.shape_latent])
        self.decoder = layer([config.shape_latent, config.hidden, config.hidden, k])

    def set_basis(self, mean: torch.Tensor, basis: torch.Tensor, coeff_std: torch.Tensor):
        self.mean.copy_(mean)
        self.basis.copy_(basis)
        self.coeff_std.copy_(coeff_std)

    def project(self, vertices: torch.Tensor) -> torch.Tensor:
        """(B, V, 3) -> (B, K) whitened basis coefficients."""
        return ((vertices.flatten(1) - self.mean) @ self.basis.T) / self.coeff_std

    def unproject(self, coeffs: torch.Tensor) -> torch.Tensor:
        """(B, K) whitened coefficients -> (B, V, 3) vertices."""
        return ((coeffs * self.coeff_std) @ self.basis + self.mean).unflatten(1, (-1, 3))

    def unproject_points(self, coeffs: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
        """Only the vertices `index` of `unproject(coeffs)`: (B, P, 3)."""
        basis = self.basis.unflatten(1, (-1, 3))[:, index].flatten(1)
        mean = self.mean.unflatten(0, (-1, 3))[index].flatten()
        return ((coeffs * self.coeff_std) @ basis + mean).unflatten(1, (-1, 3))

    def encode(self, vertices: torch.Tensor) -> torch.Tensor:
        return self.encoder(self.project(vertices))

    def decode(self, code: torch.Tensor) -> torch.Tensor:
        return self.unproject(self.decoder(code))


class PoseAutoEncoder(nn.Module):
    """f_pose and h_pose over joint rotations in the continuous 6D representation; decoded
    poses are orthonormalised, so every joint gets a valid rotation."""

    def __init__(self, config: ModelConfig):
        super().__init__()
        size = config.joint_count * 6
        self.encoder = mlp([size, config.hidden, config.hidden, config.pose_latent])
        self.decoder = mlp([config.pose_latent, config.hidden, config.hidden, size])

    def encode(self, rotations: torch.Tensor) -> torch.Tensor:
        return self.encoder(matrix_to_6d(rotations).flatten(1))

    def decode(self, code: torch.Tensor) -> torch.Tensor:
        return sixd_to_matrix(self.decoder(code).unflatten(1, (-1, 6)))


class LabelInput(nn.Module):
    """Appends a learned embedding of an integer label to a (B, D) input: (B, D + E). Without
    classes it passes the input through and holds no weights, so unconditional networks keep
    their weights' names and shapes (and old bundles load)."""

    def __init__(self, classes: int = 0, size: int = 8):
        super().__init__()
        self.classes = classes
        self.embedding = nn.Embedding(classes, size) if classes else None

    @property
    def size(self) -> int:
        return 0 if self.embedding is None else self.embedding.embedding_dim

    def forward(self, x: torch.Tensor, labels: torch.Tensor | None) -> torch.Tensor:
        if self.embedding is None:
            if labels is not None:
                raise ValueError("this network is not conditioned on categories")
            return x
        if labels is None:
            raise ValueError(f"this network is conditioned on {self.classes} categories: "
                             "give one label per row")
        return torch.cat([x, self.embedding(labels.to(x.device).long())], dim=1)


def check_conditions(conditions: torch.Tensor | None, expected: int, x: torch.Tensor
                     ) -> torch.Tensor:
    """The (len(x), expected) conditions a network takes beside its input `x`, on x's device;
    an empty tensor for an unconditioned one (which refuses conditions)."""
    rows = len(x)
    if expected == 0:
        if conditions is not None:
            raise ValueError("this network is not conditioned on body conditions")
        return x.new_zeros((rows, 0))
    if conditions is None or conditions.shape != (rows, expected):
        got = None if conditions is None else tuple(conditions.shape)
        raise ValueError(f"this network is conditioned on {expected} body conditions: give "
                         f"({rows}, {expected}) values, got {got}")
    return conditions.to(x)


class Generator(nn.Module):
    """phi: noise z ~ N(0, I) (and a category label, when conditioned) -> a code of the
    auto-encoder's latent space. With `skip`, a linear map of the input is added to the MLP's
    output, so that any Gaussian over the codes (one per category) is one layer away and the
    MLP shapes what is not Gaussian. The noise is multiplied by `noise_scale` first: 1 while
    training; a bundle's shape generator gets the factor training calibrated (its asset
    `shape_noise_scale`, model/calibration.py `calibrate_noise_scale`)."""

    def __init__(self, noise: int, code: int, hidden: int, skip: bool = False,
                 classes: int = 0, embedding: int = 8, noise_scale: float = 1.0,
                 conditions: int = 0):
        super().__init__()
        self.noise_scale = noise_scale
        self.label = LabelInput(classes, embedding)
        self.conditions = conditions
        size = noise + self.label.size + conditions
        self.net = mlp([size, hidden, hidden, code])
        self.skip = nn.Linear(size, code) if skip else None

    def forward(self, z: torch.Tensor, labels: torch.Tensor | None = None,
                conditions: torch.Tensor | None = None) -> torch.Tensor:
        """`conditions`: (B, conditions) standardised values, when conditioned."""
        if self.noise_scale != 1.0:
            z = z * self.noise_scale
        x = self.label(z, labels)
        x = aligned_rows(torch.cat([x, check_conditions(conditions, self.conditions, x)], dim=1))
        out = self.net(x)
        return out if self.skip is None else out + self.skip(x)


class Discriminator(nn.Module):
    """psi over flat vectors: auto-encoder codes for DSPP, or, for the geometry-space baseline,
    flattened vertex coordinates and rotation matrices; real against generated.

    Inputs are standardised by running statistics of the real ones first: the auto-encoder's
    latent scale is arbitrary (often a few hundredths), and a spectrally normalised (1-Lipschitz)
    network over so small a range cannot tell anything apart, which lets the generator collapse.
    """

    def __init__(self, size: int, hidden: int, momentum: float = 0.01,
                 minibatch_std: bool = False, classes: int = 0, conditions: int = 0):
        super().__init__()
        self.minibatch_std = minibatch_std
        self.conditions = conditions
        self.net = mlp([size + minibatch_std + conditions, hidden, hidden, 1], spectral=True)
        # Conditioned: a projection discriminator (Miyato and Koyama 2018), logit + <e_y, h>
        # with h the last hidden layer. A label embedding appended to the input instead was
        # ignored: after 2,000 steps every category drew the same pose from the same noise.
        self.projection = nn.Embedding(classes, hidden) if classes else None
        if self.projection is not None:
            nn.init.zeros_(self.projection.weight)
        # Continuous conditions: appended to the input (the joint of code and conditions is
        # judged) and projected as the labels are, logit + <W c, h>.
        self.condition_projection = nn.Linear(conditions, hidden, bias=False) if conditions \
            else None
        if self.condition_projection is not None:
            nn.init.zeros_(self.condition_projection.weight)
        self.momentum = momentum
        self.register_buffer("code_mean", torch.zeros(size))
        self.register_buffer("code_std", torch.ones(size))
        self.register_buffer("observed", torch.zeros((), dtype=torch.long))

    @torch.no_grad()
    def observe(self, real: torch.Tensor) -> None:
        """Update the running mean and standard deviation with a batch of real inputs."""
        real = real.flatten(1)
        if len(real) < 2:  # no spread to measure
            return
        # Floored at a tenth of the typical spread: in geometry space some inputs never
        # vary (the wrists of mocap without wrists), and dividing by ~0 makes logits explode.
        mean, std = real.mean(0), real.std(0)
        std = std.clamp_min(max(0.1 * std.mean().item(), 1e-6))
        if self.observed == 0:
            self.code_mean.copy_(mean)
            self.code_std.copy_(std)
        else:
            self.code_mean.lerp_(mean, self.momentum)
            self.code_std.lerp_(std, self.momentum)
        self.observed += 1

    def forward(self, x: torch.Tensor, labels: torch.Tensor | None = None,
                conditions: torch.Tensor | None = None) -> torch.Tensor:
        """Logits of (B, ...) inputs; `labels` (B,): their categories, `conditions` (B, C):
        their standardised body conditions, when conditioned."""
        x = (x.flatten(1) - self.code_mean) / self.code_std
        if self.minibatch_std:
            # The batch's mean spread as one more input (StyleGAN's minibatch standard
            # deviation): a generator that narrows its samples is seen as a whole batch. The
            # epsilon keeps the gradient finite where an input never varies (mocap wrists).
            spread = (x.var(0) + 1e-8).sqrt().mean() if len(x) > 1 else x.new_ones(())
            x = torch.cat([x, spread.expand(len(x), 1)], 1)
        conditions = check_conditions(conditions, self.conditions, x)
        hidden = self.net[:-1](torch.cat([x, conditions], 1))
        logits = self.net[-1](hidden)[:, 0]
        if self.condition_projection is not None:
            logits = logits + (self.condition_projection(conditions) * hidden).sum(1)
        if self.projection is None:
            if labels is not None:
                raise ValueError("this discriminator is not conditioned on categories")
            return logits
        if labels is None:
            raise ValueError("this discriminator is conditioned on categories: give one label "
                             "per row")
        return logits + (self.projection(labels.long()) * hidden).sum(1)


class DSPP(nn.Module):
    """All six networks. Sampling is z -> generator -> decoder."""

    def __init__(self, config: ModelConfig):
        super().__init__()
        self.config = config
        c = config
        self.shape_ae = ShapeAutoEncoder(c)
        self.pose_ae = PoseAutoEncoder(c)
        shape_width, pose_width = c.gan_width("shape"), c.gan_width("pose")
        self.shape_gen = Generator(c.shape_noise, c.shape_latent, shape_width, c.generator_skip,
                                   conditions=c.shape_conditions)
        if c.shape_conditions:
            # The conditions' training mean and spread: raw values (years, metres, kg) in,
            # standardised values to the networks (`standardise_conditions`).
            self.register_buffer("condition_mean", torch.zeros(c.shape_conditions))
            self.register_buffer("condition_std", torch.ones(c.shape_conditions))
            # The training bodies' raw conditions, one row a body (model/conditions.py).
            self.register_buffer("condition_table",
                                 torch.zeros(c.condition_rows, c.shape_conditions))
            # The inverse: a body's code -> its standardised sex blend and age (what
            # /v1/reconstruct estimates), fitted on the training codes when the bundle is saved.
            self.phenotype = mlp([c.shape_latent, c.hidden // 2, c.hidden // 2, 2])
        labels = {"classes": c.pose_categories, "embedding": c.category_embedding}
        self.pose_gen = Generator(c.pose_noise, c.pose_latent, pose_width, c.generator_skip,
                                  **labels)
        if c.pose_categories:
            # Each category's share of the training poses: the labels of draws that name none.
            self.register_buffer("pose_label_prior",
                                 torch.full((c.pose_categories,), 1.0 / c.pose_categories))
        if c.discriminator == "code":
            self.shape_disc = Discriminator(c.shape_latent, shape_width,
                                            minibatch_std=c.minibatch_std,
                                            conditions=c.shape_conditions)
            self.pose_disc = Discriminator(c.pose_latent, pose_width, minibatch_std=c.minibatch_std,
                                           classes=c.pose_categories)
        elif c.discriminator == "geometry":
            # The same discriminator in the original spaces: the xyz of a fixed, random subset
            # of vertices (a PointNet over all of them costs 100x more per step on a CPU) and
            # the joints' rotation matrices.
            points = min(c.geometry_points, c.vertex_count)
            index = torch.randperm(c.vertex_count, generator=torch.Generator().manual_seed(0))
            self.register_buffer("geometry_index", index[:points].sort().values)
            self.shape_disc = Discriminator(points * 3, shape_width, minibatch_std=c.minibatch_std,
                                            conditions=c.shape_conditions)
            self.pose_disc = Discriminator(c.joint_count * 9, pose_width,
                                           minibatch_std=c.minibatch_std,
                                           classes=c.pose_categories)
        else:
            raise ValueError(f"discriminator must be 'code' or 'geometry', got {c.discriminator!r}")

    def standardise_conditions(self, raw: torch.Tensor | None) -> torch.Tensor | None:
        """(B, C) body conditions in their units -> what the shape networks take."""
        if raw is None or not self.config.shape_conditions:
            return raw
        return (raw.to(self.condition_mean) - self.condition_mean) / self.condition_std

    def default_conditions(self, count: int, generator: torch.Generator | None = None,
                           adults: bool = True) -> torch.Tensor | None:
        """(count, C) raw conditions of training adults (or of any training body, the whole
        population trained on) drawn at random (None when the shape prior is unconditioned);
        without a generator, from a fixed seed."""
        if not self.config.shape_conditions:
            return None
        rows = (matching_rows(self.condition_table.cpu(), DEFAULT_BODY) if adults
                else torch.arange(len(self.condition_table)))
        generator = generator or torch.Generator().manual_seed(0)
        pick = torch.randint(len(rows), (count,), generator=generator)
        return self.condition_table[rows[pick]]

    def estimate_phenotype(self, codes: torch.Tensor) -> torch.Tensor | None:
        """(B, shape_latent) codes -> (B, 2) estimated sex blend (0 male, 1 female) and age in
        years; None when the shape prior is unconditioned."""
        if not self.config.shape_conditions:
            return None
        estimate = self.phenotype(codes) * self.condition_std[:2] + self.condition_mean[:2]
        return torch.stack([estimate[:, 0].clamp(0.0, 1.0), estimate[:, 1]], dim=1)

    def sample_shape_codes(self, z: torch.Tensor, conditions: torch.Tensor | None = None,
                           generator: torch.Generator | None = None,
                           adults: bool = True) -> torch.Tensor:
        """(B, shape_noise) noise (and (B, C) raw body conditions, when conditioned) -> codes;
        a conditioned generator given no conditions draws them from the training adults (or
        from every training body)."""
        if self.config.shape_conditions and conditions is None:
            conditions = self.default_conditions(len(z), generator, adults)
        return self.shape_gen(z, conditions=self.standardise_conditions(conditions))

    def pose_labels(self, count: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """(count,) categories drawn in proportion to their training poses; without a generator,
        from a fixed seed, so that the same call gives the same labels."""
        generator = generator or torch.Generator().manual_seed(0)
        return torch.multinomial(self.pose_label_prior.cpu(), count, replacement=True,
                                 generator=generator)

    def sample_pose_codes(self, z: torch.Tensor, labels: torch.Tensor | None = None,
                          generator: torch.Generator | None = None) -> torch.Tensor:
        """(B, pose_noise) -> codes; a conditioned generator given no labels draws them from the
        training shares (`pose_labels`)."""
        if self.config.pose_categories and labels is None:
            labels = self.pose_labels(len(z), generator)
        return self.pose_gen(z, labels)

    def sample_shapes(self, z: torch.Tensor, conditions: torch.Tensor | None = None
                      ) -> torch.Tensor:
        """(B, shape_noise) -> (B, V, 3) rest-pose vertices in metres."""
        return self.shape_ae.decode(self.sample_shape_codes(z, conditions))

    def sample_poses(self, z: torch.Tensor, labels: torch.Tensor | None = None) -> torch.Tensor:
        """(B, pose_noise) -> (B, J, 3, 3) joint rotations (of the `labels`' categories)."""
        return self.pose_ae.decode(self.sample_pose_codes(z, labels))
