"""Benchmark: the GLB levels of detail, their surface error and what they save.

    .venv/bin/python bench/lod.py [--bundle checkpoints/default] [--repeats 25] [--cold]

Per level: triangles and glTF vertices of one body; the mean and max symmetric surface distance
(mm, 10,000 points each way) against lod 0 of the same body, on 20 held-out bodies (seeds
9000-9019, which no test uses) at rest and in their sampled pose (posing is per vertex, so a
level's posed body is the posed lod-0 body's kept vertices); then a count=64 crowd of humans as
one GLB per level: its bytes, median encode time, wall and CPU, and page faults (lod 0, the
baseline, in the same run, the levels taking turns, each timed encode after an untimed one of
its own level unless `--cold`), from a trimmed heap and from one that keeps what was freed
(`crowd_rows`), and the same for lod=all.
"""

import argparse
import resource
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path.cwd()))  # the checkout this is run from, not the installed one
sys.path.insert(0, str(Path.cwd() / "tests"))

from service.formats import human_geometries
from service.gltf import GlbOptions, encode_humans
from service.gltf.lod import levels
from service.limits import GLIBC, MALLOC_TRIM
from service.settings import Settings
from service.state import ServiceState

from helpers import lod_surface_error_mm

SEEDS = list(range(9000, 9020))
CROWD_SEEDS = list(range(9000, 9064))
SAMPLES = 10_000  # surface points on each side of a body
LOD_OPTIONS = (0, 1, 2, 3, "all")


def error_rows(state: ServiceState) -> dict[int, dict[str, tuple[float, float]]]:
    """Per level: the (mean, max) surface distance over the bodies, at rest and posed."""
    humans, template = state.humans, state.glb
    shapes = humans.decode_shapes(humans.shape_codes_from_seeds(SEEDS))
    poses = humans.decode_poses(humans.pose_codes_from_seeds(SEEDS))
    bodies = {"rest": shapes.rest_vertices.numpy(),
              "posed": humans.pose_vertices(shapes, poses).numpy()}
    rows = {}
    for lod in levels(template, "all")[1:]:
        lod_faces = lod.kept[lod.faces]
        rows[lod.level] = {}
        for name, vertices in bodies.items():
            errors = np.array([lod_surface_error_mm(body, template.faces, lod_faces, SAMPLES)
                               for body in vertices])
            rows[lod.level][name] = (errors[:, 0].mean(), errors[:, 1].max())
    return rows


def crowd_rows(state: ServiceState, repeats: int, heap: str, cold: bool = False) -> dict:
    """Per `lod` option: bytes, median encode wall seconds, median process CPU seconds (all
    threads: steadier than wall time on a shared host) and median minor page faults of a
    count=64 GLB of humans. The options take turns within each round, so that the host's drift
    touches them all alike; each timed encode follows an untimed one of the same option, as in
    a worker serving one kind of request, so that what another level left in the caches is not
    charged to it. `cold` times the turns as they come (a small level after a large one:
    lod 2's share of lod 0 then rose from 34-38% to 39-43% on a kept heap).

    `heap` "trimmed": each encode starts from a trimmed heap, as in an idle worker
    (`service.limits` hands freed memory back after 64 bodies or more), and pays the page faults
    of the fresh memory it touches. "kept": glibc keeps what is freed (`keep_freed_memory`), the
    best case of a busy worker: no page faults. Left to glibc's own thresholds, the same lod 0
    encode took 39 ms in one run and 77 ms with 10,700 page faults in the next."""
    humans = state.humans
    shapes = humans.decode_shapes(humans.shape_codes_from_seeds(CROWD_SEEDS))
    poses = humans.decode_poses(humans.pose_codes_from_seeds(CROWD_SEEDS))
    bodies = human_geometries(shapes, poses, CROWD_SEEDS)
    options = {lod: GlbOptions(lod=lod) for lod in LOD_OPTIONS}
    if heap == "kept":
        keep_freed_memory()
    sizes = {lod: len(encode_humans(state.glb, bodies, options[lod])) for lod in LOD_OPTIONS}
    wall, cpu, faults = ({lod: [] for lod in LOD_OPTIONS} for _ in range(3))
    for _ in range(repeats):
        for lod in LOD_OPTIONS:
            if not cold:
                encode_humans(state.glb, bodies, options[lod])
            if heap == "trimmed":
                MALLOC_TRIM(0)
            start_faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
            start, start_cpu = time.perf_counter(), time.process_time()
            encode_humans(state.glb, bodies, options[lod])
            wall[lod].append(time.perf_counter() - start)
            cpu[lod].append(time.process_time() - start_cpu)
            faults[lod].append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - start_faults)
    return {lod: (sizes[lod], statistics.median(wall[lod]), statistics.median(cpu[lod]),
                  statistics.median(faults[lod])) for lod in LOD_OPTIONS}


def keep_freed_memory() -> None:
    """glibc's trim and mmap thresholds raised to 1 GB and 256 MB (fixed, no longer adapting):
    freed memory stays in the heap for the next encode."""
    trim_threshold, mmap_threshold = -1, -3  # malloc.h's M_TRIM_THRESHOLD, M_MMAP_THRESHOLD
    if not (GLIBC.mallopt(trim_threshold, 1 << 30) and GLIBC.mallopt(mmap_threshold, 1 << 28)):
        raise SystemExit("mallopt refused the thresholds")


def loaded_state(bundle: Path) -> ServiceState:
    """The service's state on `bundle` (CPU), its levels of detail built as at start-up."""
    state = ServiceState(Settings(bundle=bundle, device="cpu"))
    state.load()
    if not state.ready.is_set():
        raise SystemExit(f"cannot load the bundle: {state.error}")
    return state


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--bundle", type=Path, default=Path("checkpoints/default"))
    parser.add_argument("--repeats", type=int, default=25, help="encodes per level, timed")
    parser.add_argument("--cold", action="store_true",
                        help="no untimed encode of the same level before each timed one")
    args = parser.parse_args()
    state = loaded_state(args.bundle)
    if GLIBC is None:
        raise SystemExit("this benchmark needs glibc (malloc_trim, mallopt)")
    errors = error_rows(state)
    crowds = {heap: crowd_rows(state, args.repeats, heap, args.cold)
              for heap in ("trimmed", "kept")}
    base = {heap: rows[0] for heap, rows in crowds.items()}
    print(f"bundle {state.bundle.bundle_id}; errors over {len(SEEDS)} bodies (seeds "
          f"{SEEDS[0]}-{SEEDS[-1]}): mean of the means, max of the maxima; crowd: count=64, "
          f"median of {args.repeats} encodes{' (cold)' if args.cold else ''}; wall ms (share "
          "of lod 0's), page faults, and "
          "process CPU ms, from a trimmed heap (an idle worker) and from a heap that keeps "
          "what was freed (a busy one at best)")
    print("| lod | triangles | vertices | rest mean / max mm | posed mean / max mm "
          "| count=64 MB | vs lod 0 | trimmed: wall | faults | CPU | kept: wall | faults | CPU |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for lod in LOD_OPTIONS:
        if lod == "all":
            shape, rest, posed = "every level", "", ""
        else:
            (level,) = levels(state.glb, lod)
            shape = f"{level.triangle_count} | {len(level.order.vertex)}"
            rest = posed = "0 / 0"
            if lod:
                rest = "{:.2f} / {:.1f}".format(*errors[lod]["rest"])
                posed = "{:.2f} / {:.1f}".format(*errors[lod]["posed"])
        size = crowds["trimmed"][lod][0]
        cells = []
        for heap, rows in crowds.items():
            _, seconds, cpu, faults = rows[lod]
            _, base_seconds, base_cpu, _ = base[heap]
            cells.append(f"{seconds * 1e3:.1f} ({seconds / base_seconds:.0%}) | {faults:.0f} | "
                         f"{cpu * 1e3:.1f} ({cpu / base_cpu:.0%})")
        print(f"| {lod} | {shape} | {rest} | {posed} | {size / 1e6:.2f} | "
              f"{size / base['trimmed'][0]:.1%} | " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
