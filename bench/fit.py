"""Benchmark: fitting the bundle to meshes of other topologies (model/fit.py), against known
answers.

    .venv/bin/python bench/fit.py [--bundle checkpoints/default] [--seconds 2]
        [--baseline GIT_REV] [--variant NAME:ATTR=VALUE;ATTR=VALUE ...] [--cases posed|rest|all]

The cases are the slow tier's of tests/test_fit.py (the same seeds and remeshing): decoded bodies
and poses, remeshed, shuffled, noisy or cut, posted Y-up in centimetres. Every fitter in one run
sees the same cases, one after the other, so their times compare (this machine's load changes
between runs, not within a case): `--baseline REV` adds model/fit.py as it was at a git revision
(from issue 27 on, it imports model/placement.py and model/surface.py from this checkout),
`--variant` the current Fitter with class attributes overridden (values are Python literals).

Columns per fitter: shape error (mm, mean per template vertex after removing the mean offset, as
the tests measure it), pose error (degrees, mean per canonical joint; "rest" where the fit chose
the rest pose), the fit's own surface distance (mm) and its CPU seconds.
"""

import argparse
import ast
import importlib.util
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from model import fit as current_fit
from model.bundle import load_bundle
from model.humans import HumanModel
from tests.helpers import (
    body,
    pose_error_deg,
    remesh,
    shape_error_mm,
    to_file,
    upright_seeds,
)

POSED_KINDS = ["shuffled", "decimated", "noisy+cut"]
REST_KINDS = ["decimated", "retriangulated+shuffled", "decimated+noisy+cut"]


def baseline_module(revision: str):
    """model/fit.py at a git revision, imported under another name."""
    source = subprocess.run(["git", "show", f"{revision}:model/fit.py"], cwd=ROOT, check=True,
                            capture_output=True, text=True).stdout
    path = Path(tempfile.mkdtemp()) / "fit_baseline.py"
    path.write_text(source)
    spec = importlib.util.spec_from_file_location("fit_baseline", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def variant_class(spec: str):
    """'name:ATTR=VALUE;ATTR=VALUE' -> (name, a Fitter subclass with those attributes)."""
    name, _, assignments = spec.partition(":")
    overrides = {}
    for item in filter(None, assignments.split(";")):
        key, _, value = item.partition("=")
        overrides[key.strip()] = ast.literal_eval(value.strip())
    return name, type(f"Fitter_{name}", (current_fit.Fitter,), overrides)


def cases(humans: HumanModel, which: str, start: int = 20_000,
          count: int = 3) -> list[tuple[str, int, bool]]:
    out = []
    if which in ("posed", "all"):
        for kind in POSED_KINDS:
            out += [(kind, seed, True) for seed in upright_seeds(humans, count, start=start)]
    if which in ("rest", "all"):
        out += [(kind, 20 + i, False) for i, kind in enumerate(REST_KINDS)]
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bundle", type=Path, default=ROOT / "checkpoints" / "default")
    parser.add_argument("--seconds", type=float, default=2.0, help="the fit's CPU-time bound")
    parser.add_argument("--baseline", help="a git revision whose model/fit.py runs beside")
    parser.add_argument("--variant", action="append", default=[],
                        help="NAME:ATTR=VALUE;... the current Fitter with attributes changed")
    parser.add_argument("--cases", choices=["posed", "rest", "all"], default="all")
    parser.add_argument("--pose-seeds", type=int, default=20_000,
                        help="the first seed searched for upright posed bodies (the tests': "
                             "20000; others check that the fit is not tuned to those)")
    parser.add_argument("--bodies", type=int, default=3, help="posed bodies per kind")
    args = parser.parse_args()
    torch.set_num_threads(1)  # as the service runs (DSPP_TORCH_THREADS=1)

    humans = HumanModel(load_bundle(args.bundle))
    fitters = []
    if args.baseline:
        module = baseline_module(args.baseline)
        fitters.append((f"@{args.baseline}", module, module.Fitter(humans)))
    fitters.append(("current", current_fit, current_fit.Fitter(humans)))
    for spec in args.variant:
        name, cls = variant_class(spec)
        fitters.append((name, current_fit, cls(humans)))

    header = f"{'case':34s}" + "".join(f" | {name[:22]:>22s}" for name, _, _ in fitters)
    print(header + "\n" + " " * 34 + " | mm    deg   surf  cpu s" * len(fitters))
    totals = {name: [] for name, _, _ in fitters}
    for kind, seed, posed in cases(humans, args.cases, args.pose_seeds, args.bodies):
        truth, surface, quats = body(humans, seed, posed)
        vertices, faces = remesh(surface, humans.faces.numpy(), kind, seed)
        posted = to_file(vertices, "y", "cm")
        row = f"{('posed ' if posed else 'rest ') + kind + f' {seed}':34s}"
        for name, module, fitter in fitters:
            placement = module.detect_placement(posted)
            try:
                result = fitter.fit(module.to_anny_axes(posted, placement), faces,
                                    seconds=args.seconds)
            except module.FitError as error:  # a human refused: the worst outcome
                totals[name].append((posed, float("inf"), float("inf"), float("nan")))
                row += f" | {'refused: ' + error.code:>22s}"
                continue
            rest = humans.decode_shapes(result.shape_code).rest_vertices[0].numpy()
            mm = shape_error_mm(rest, truth)
            deg = (pose_error_deg(result, quats) if posed and result.quats is not None
                   else float("nan"))
            totals[name].append((posed, mm, deg, result.seconds))
            shown = "rest" if np.isnan(deg) else f"{deg:4.1f}"
            row += f" | {mm:5.1f} {shown:>5s} {result.mean_mm:5.1f} {result.seconds:5.2f}"
        print(row, flush=True)
    print()
    for name, rows in totals.items():
        for posed in (True, False):
            picked = np.array([r[1:] for r in rows if r[0] == posed])
            if not len(picked):
                continue
            line = (f"{name:>22s} {'posed' if posed else 'rest':5s}: shape "
                    f"{picked[:, 0].mean():5.1f} mm (worst {picked[:, 0].max():5.1f})")
            if posed:
                line += (f", pose {np.nanmean(picked[:, 1]):5.1f} deg (worst "
                         f"{np.nanmax(picked[:, 1]):5.1f})")
            print(line + f", cpu {np.nanmean(picked[:, 2]):4.2f} s (worst "
                  f"{np.nanmax(picked[:, 2]):4.2f})")

if __name__ == "__main__":
    main()
