"""Benchmark: the request path in-process (no HTTP), milliseconds per request.

    .venv/bin/python bench/inprocess.py [--bundle checkpoints/default] [--repeats 200]

Calls service/generate.py and service/reconstruct.py (the routes' work, without HTTP or
batching) directly, one torch thread as the service runs, seeds varying;
prints the median wall time and the median CPU time of the thread (steadier than wall time on a
shared machine, whose other tenants' work shows as steal and waiting, not as our CPU time).
To compare two checkouts on a busy machine, run this file against each in turn
(`PYTHONPATH=OTHER_CHECKOUT python bench/inprocess.py` from that checkout), several times.
"""

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path.cwd()))  # the checkout this is run from, not the installed one

from service.generate import SampleJob, run_sample
from service.reconstruct import reconstruct_shape
from service.settings import Settings
from service.state import ServiceState

SCENARIOS = [("human", "glb"), ("human", "json"), ("pose", "json"), ("shape", "glb")]


def median_ms(call, repeats: int) -> tuple[float, float]:
    """(wall, thread CPU) median milliseconds of `call(i)`, i = 0 .. repeats - 1."""
    wall, cpu = [], []
    for i in range(repeats):
        start, start_cpu = time.perf_counter(), time.thread_time()
        call(i)
        wall.append(time.perf_counter() - start)
        cpu.append(time.thread_time() - start_cpu)
    return statistics.median(wall) * 1e3, statistics.median(cpu) * 1e3


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--bundle", type=Path, default=Path("checkpoints/default"))
    parser.add_argument("--repeats", type=int, default=200)
    args = parser.parse_args()
    state = ServiceState(Settings(bundle=args.bundle, device="cpu"))
    state.load()
    if not state.ready.is_set():
        print(f"cannot load the bundle: {state.error}", file=sys.stderr)
        return 1
    row = {}
    for what, fmt in SCENARIOS:
        row[f"{what} {fmt}"] = median_ms(
            lambda i, what=what, fmt=fmt: run_sample(
                state.humans, state.glb, SampleJob(what=what, fmt=fmt, seed=i)), args.repeats)
    bulk = max(3, args.repeats // 20)
    wall, cpu = median_ms(lambda i: run_sample(state.humans, state.glb, SampleJob(
        what="human", fmt="glb", count=64, seed=64 * i)), bulk)
    row["human glb count=64, per body"] = (wall / 64, cpu / 64)
    shape = state.humans.decode_shapes(state.humans.shape_codes_from_seeds([1]))
    vertices = shape.rest_vertices[0].numpy()
    row["reconstruct shape json"] = median_ms(
        lambda i: reconstruct_shape(state.humans, state.glb, vertices, "json"), args.repeats)
    print(f"{torch.__version__}, {args.repeats} requests each; median ms, wall / CPU: "
          + ", ".join(f"{name} {wall:.2f} / {cpu:.2f}" for name, (wall, cpu) in row.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
