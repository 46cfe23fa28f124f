"""Benchmark: one DSPP training cycle and one generation, next to the paper's figures.

    .venv/bin/python bench/train_step.py [--bundle checkpoints/default] [--repeats 50]

The paper reports 70 ms per training cycle (GTX 1080, batch of one) and 5 ms to generate a shape
and pose pair. Measured here in the same run: anny building one body in-process (what a user would
do instead of sampling), as the baseline for generation.
"""

import argparse
import statistics
import time
from pathlib import Path

import torch

from model.networks import DSPP, ModelConfig
from model.rotations import quat_to_matrix
from model.train import Optimisers, TrainConfig, train_step


class SyntheticData:
    """Random inputs of the real sizes: the cycle's cost does not depend on the values."""

    def __init__(self, config: ModelConfig):
        self.config = config

    def batch(self, size, generator, device):
        coeffs = torch.randn(size, self.config.shape_basis, generator=generator)
        quats = torch.nn.functional.normalize(
            torch.randn(size, self.config.joint_count, 4, generator=generator), dim=-1)
        return coeffs.to(device), quat_to_matrix(quats).to(device)


def timed(fn, repeats: int, device) -> float:
    """Median milliseconds of fn() over `repeats` calls, after warm-up."""
    for _ in range(5):
        fn()
    samples = []
    for _ in range(repeats):
        if device.type == "cuda":
            torch.cuda.synchronize()
        start = time.perf_counter()
        fn()
        if device.type == "cuda":
            torch.cuda.synchronize()
        samples.append((time.perf_counter() - start) * 1000)
    return statistics.median(samples)


def load_model(bundle: Path | None, device) -> DSPP:
    if bundle is not None and (bundle / "manifest.json").exists():
        from model.bundle import load_bundle

        return load_bundle(bundle, device).model
    return DSPP(ModelConfig()).to(device)


def anny_one_body_ms(repeats: int) -> float | None:
    try:
        from model.data.shapes import ShapeSampler, load_anny
    except ImportError:
        return None
    sampler = ShapeSampler(load_anny())
    phenotypes, local = sampler.sample_parameters(1)
    return timed(lambda: sampler.bodies(phenotypes, local), repeats, torch.device("cpu"))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--bundle", type=Path, default=Path("checkpoints/default"))
    parser.add_argument("--repeats", type=int, default=50)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--no-anny", action="store_true", help="skip the anny baseline")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    model = load_model(args.bundle, device).train()
    generator = torch.Generator().manual_seed(0)
    data = SyntheticData(model.config)
    rows = []
    for batch in (1, 64):
        config = TrainConfig(batch_size=batch)
        optimisers = Optimisers(model, config)
        ms = timed(lambda c=config, o=optimisers: train_step(model, o, data, c, generator,
                                                              device), args.repeats, device)
        rows.append((f"training cycle (shape + pose), batch {batch}", ms, "70 ms (batch 1)"))
    model.eval()
    z_shape = torch.randn(1, model.config.shape_noise)
    z_pose = torch.randn(1, model.config.pose_noise)

    @torch.no_grad()
    def generate():
        return model.sample_shapes(z_shape.to(device)), model.sample_poses(z_pose.to(device))

    generate_ms = timed(generate, args.repeats * 4, device)
    rows.append(("generate one shape + pose pair", generate_ms, "5 ms"))
    anny_ms = None if args.no_anny else anny_one_body_ms(args.repeats)
    if anny_ms is not None:
        rows.append(("baseline: anny, one rest body in-process", anny_ms, "-"))

    print(f"device: {device}, torch threads: {args.threads}, repeats: {args.repeats}")
    print(f"| {'measurement':<45} | {'this run':>10} | {'paper (GTX 1080)':>16} |")
    print(f"| {'-' * 45} | {'-' * 10}: | {'-' * 16}: |")
    for name, ms, paper in rows:
        print(f"| {name:<45} | {ms:>7.2f} ms | {paper:>16} |")
    if anny_ms is not None:
        print(f"\ngeneration vs anny: {anny_ms / generate_ms:.1f}x faster")


if __name__ == "__main__":
    main()
