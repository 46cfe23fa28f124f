"""Benchmark: one DSPP training cycle and one generation, next to the paper's figures.

    .venv/bin/python bench/train_step.py [--config configs/default.toml] [--repeats 50]

The paper reports 70 ms per training cycle (GTX 1080, batch of one) and 5 ms to generate a shape
and pose pair. Measured here in the same run: anny building one body in-process (what a user would
do instead of sampling), as the baseline for generation.
"""

import argparse
import statistics
import time
from dataclasses import replace
from pathlib import Path

import torch

from model.device import pick_device
from model.networks import DSPP, ModelConfig
from model.rotations import quat_to_matrix
from model.train import GeneratorAverage, Optimisers, load_config, train_step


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
    parser.add_argument("--config", type=Path, default=Path("configs/default.toml"),
                        help="the training configuration to time (default: the shipped one)")
    parser.add_argument("--repeats", type=int, default=50)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--device", choices=["auto", "cpu", "cuda"], default="auto")
    parser.add_argument("--no-anny", action="store_true", help="skip the anny baseline")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    device = pick_device(args.device)
    model_config, shipped = load_config(args.config)
    model = DSPP(model_config).to(device).train()
    generator = torch.Generator().manual_seed(0)
    data = SyntheticData(model.config)
    average = GeneratorAverage(model, shipped.ema_decay) if shipped.ema_decay > 0 else None
    rows = []
    for batch in sorted({1, shipped.batch_size}):
        config = replace(shipped, batch_size=batch)
        optimisers = Optimisers(model, config)
        ms = timed(lambda c=config, o=optimisers: train_step(model, o, data, c, generator,
                                                              device, average),
                   args.repeats, device)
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

    print(f"config: {args.config}, device: {device}, torch threads: {args.threads}, "
          f"repeats: {args.repeats}")
    print(f"| {'measurement':<45} | {'this run':>10} | {'paper (GTX 1080)':>16} |")
    print(f"| {'-' * 45} | {'-' * 10}: | {'-' * 16}: |")
    for name, ms, paper in rows:
        print(f"| {name:<45} | {ms:>7.2f} ms | {paper:>16} |")
    if anny_ms is not None:
        print(f"\ngeneration vs anny: {anny_ms / generate_ms:.1f}x faster")


if __name__ == "__main__":
    main()
