"""What training measures and fits on the networks beside the gradient steps: the generated
codes against the real ones (`LatentMonitor`, for the log and the manifest), and at save time
the shape noise's calibration (`calibrate_noise_scale`) and the phenotype head
(`fit_phenotype`)."""

import contextlib
from collections.abc import Callable

import torch

from model import realism
from model.networks import DSPP, ModelConfig

MATCH_DIRECTIONS = 32  # principal directions of the real codes that the generator must match
CALIBRATION_SEED = 1  # the noise of `calibration_noise` (LatentMonitor's is seed 0)


class LatentMonitor:
    """Generated codes against the real training codes along the real codes' principal
    directions (see `realism.spread_along_directions`), with a fixed noise batch as large as
    the real set: the numbers the log, the progress bar and the manifest carry. (Against the
    1,000 test codes, two real sets already differ by 0.84-1.24 in spread: the directions
    fitted to a small set are biased towards its own extremes.)"""

    def __init__(self, coeffs: torch.Tensor, rotations: torch.Tensor, config: ModelConfig,
                 seed: int = 0, labels: torch.Tensor | None = None,
                 conditions: torch.Tensor | None = None):
        """`labels`: the real poses' categories, given to the generated ones, and
        `conditions`: the real shapes' standardised conditions (when conditioned)."""
        generator = torch.Generator().manual_seed(seed)
        self.coeffs, self.rotations = coeffs, rotations
        self.labels = labels if config.pose_categories else None
        self.conditions = conditions if config.shape_conditions else None
        self.z_shape = torch.randn(len(coeffs), config.shape_noise, generator=generator)
        self.z_pose = torch.randn(len(rotations), config.pose_noise, generator=generator)

    @torch.no_grad()
    def match(self, model: DSPP) -> dict[str, dict[str, torch.Tensor]]:
        device = next(model.parameters()).device
        real_shape = model.shape_ae.encoder(self.coeffs.to(device))
        real_pose = model.pose_ae.encode(self.rotations.to(device))
        conditions = None if self.conditions is None else self.conditions.to(device)
        fake_shape = model.shape_gen(self.z_shape.to(device), conditions=conditions)
        fake_pose = model.pose_gen(self.z_pose.to(device), self.labels)
        return {"shape": realism.spread_along_directions(real_shape, fake_shape, MATCH_DIRECTIONS),
                "pose": realism.spread_along_directions(real_pose, fake_pose, MATCH_DIRECTIONS)}

    def summary(self, model: DSPP) -> dict[str, float]:
        return {f"{domain}_{key}": value for domain, match in self.match(model).items()
                for key, value in realism.spread_summary(match).items()}

    def report(self, model: DSPP) -> dict:
        """Per direction and worst cases, rounded, for the manifest."""
        report = {}
        for domain, match in self.match(model).items():
            report[domain] = {**{k: round(v, 4) for k, v in realism.spread_summary(match).items()},
                              **{k: [round(x, 4) for x in v.tolist()] for k, v in match.items()}}
        return report


def calibration_noise(count: int, width: int) -> torch.Tensor:
    """The fixed (count, width) noise that `calibrate_noise_scale` runs on at save time."""
    return torch.randn(count, width, generator=torch.Generator().manual_seed(CALIBRATION_SEED))


@torch.no_grad()
def calibrate_noise_scale(generator: Callable[[torch.Tensor], torch.Tensor],
                          real_codes: torch.Tensor, noise: torch.Tensor,
                          bounds: tuple[float, float] = (0.8, 1.25),
                          iterations: int = 30) -> float:
    """The factor on the shape generator's noise at which the generated codes' covariance has
    the real codes' volume (log-determinant), by bisection; clamped to `bounds`.

    The GAN narrows its samples a little (the default bundle's raw codes had 0.95-1.04 of the
    real spread; the factor came out 1.0123), and in the whitened 16-dimensional body space,
    where volume goes as the 16th power of the scale, that narrowing raised density to 1.10 and
    cost recall; the factor undoes it, fitted on training codes alone. `generator` must run with
    noise_scale 1."""
    def log_volume(codes: torch.Tensor) -> torch.Tensor:
        return torch.logdet(torch.cov(codes.double().T))

    target = log_volume(real_codes)
    low, high = bounds
    if log_volume(generator(low * noise)) >= target:
        return low
    if log_volume(generator(high * noise)) <= target:
        return high
    for _ in range(iterations):
        middle = 0.5 * (low + high)
        if log_volume(generator(middle * noise)) < target:
            low = middle
        else:
            high = middle
    return round(0.5 * (low + high), 5)


def fit_phenotype(model: DSPP, codes: torch.Tensor, targets: torch.Tensor,
                  validation: tuple[torch.Tensor, torch.Tensor], device, steps: int = 3000,
                  seed: int = 0) -> dict:
    """Fit `model.phenotype` (code -> standardised sex blend and age) on the training codes,
    from scratch and seeded, so that a resumed save fits the same head. Returns its errors on
    the validation bodies: sex blend and age mean absolute errors, and how often the sex is
    right."""
    generator = torch.Generator().manual_seed(seed)
    head = model.phenotype
    with torch.random.fork_rng(devices=[]):  # a fresh, seeded start at every save
        torch.manual_seed(seed)
        for layer in head:
            layer.reset_parameters()
    optimiser = torch.optim.Adam(head.parameters(), lr=1e-3)
    codes = codes.detach()
    for _ in range(steps):
        batch = torch.randint(len(codes), (256,), generator=generator).to(device)
        loss = (head(codes[batch]) - targets[batch]).pow(2).mean()
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()
    val_codes, truth = validation
    if not len(val_codes):
        return {}
    with torch.no_grad():
        estimate = model.estimate_phenotype(val_codes).cpu().double()
    truth = truth.double()
    return {"sex_blend_mae": round(float((estimate[:, 0] - truth[:, 0]).abs().mean()), 4),
            "sex_accuracy": round(float(((estimate[:, 0] > 0.5) == (truth[:, 0] > 0.5))
                                        .double().mean()), 4),
            "age_mae_years": round(float((estimate[:, 1] - truth[:, 1]).abs().mean()), 3)}


@contextlib.contextmanager
def noise_scaled(model: DSPP, scale: float):
    """The model with its shape generator's noise scale set to `scale`, for a while: the live
    and averaged generators keep training at 1."""
    model.shape_gen.noise_scale = scale
    try:
        yield model
    finally:
        model.shape_gen.noise_scale = 1.0
