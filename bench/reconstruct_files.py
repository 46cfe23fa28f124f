"""Benchmark: files as tools post them to POST /v1/reconstruct (issue 12's table, rerun).

    .venv/bin/python bench/reconstruct_files.py [--bundle checkpoints/default] [--seed 41]

The service runs in-process (FastAPI's TestClient, the default settings). Each row posts one
body, or a thing that is not a body, in one of the ways other tools write meshes: the service's
own GLBs (plain, quantised, Draco, meshopt), a reordered PLY, a Y-up OBJ as Blender and trimesh
export it, another topology (decimated) in centimetres Z-up, a posed body remeshed in centimetres
Y-up, and a sphere and a cube. Columns: the answer, the method, the axes and unit it used (*:
detected), the shape error against the body that was posted (mm, mean per template vertex after
removing the mean offset, as tests/test_fit.py measures it), the error the answer reports for
its own surface (the template path: per vertex; a fit: point to surface), the height and mass
it reports and the time the answer took; a refusal shows its error code and message.
"""

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import trimesh
from fastapi.testclient import TestClient

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from service.app import create_app
from service.settings import Settings
from tests.helpers import body, remesh, shape_error_mm, to_file, upright_seeds


def shape_files(client: TestClient, seed: int, faces: np.ndarray):
    """(name, filename, bytes) of one rest body in every way the table posts it, and the body."""
    def glb(**options) -> bytes:
        response = client.post("/v1/sample", json={"what": "shape", "seed": seed,
                                                   "format": "glb", **options})
        response.raise_for_status()
        return response.content

    truth = np.array(client.post("/v1/sample", json={"what": "shape", "seed": seed,
                                                     "format": "json"}).json()
                     ["samples"][0]["vertices"])
    order = np.random.default_rng(seed).permutation(len(truth))
    reordered = trimesh.Trimesh(truth[order], np.argsort(order)[faces], process=False)
    y_up = trimesh.Trimesh(to_file(truth, "y", "m"), faces, process=False)
    decimated, decimated_faces = remesh(truth, faces, "decimated", seed)
    other = trimesh.Trimesh(to_file(decimated, "z", "cm"), decimated_faces, process=False)
    human = client.post("/v1/sample", json={"what": "human", "seed": seed, "format": "glb"})
    files = [
        ("the service's own shape GLB", "shape.glb", glb()),
        ("the service's own human GLB (skinned, posed)", "human.glb", human.content),
        ("vertices reordered (PLY, same count)", "scan.ply", reordered.export(file_type="ply")),
        ("GLB quantised (KHR_mesh_quantization)", "q.glb", glb(compress="quantize")),
        ("GLB Draco-compressed", "draco.glb", glb(compress="draco")),
        ("GLB meshopt-compressed", "meshopt.glb", glb(compress="meshopt")),
        ("OBJ, Y-up, metres (Blender's default export)", "body.obj",
         y_up.export(file_type="obj")),
        ("another topology: decimated, cm, Z-up (OBJ)", "decimated.obj",
         other.export(file_type="obj")),
    ]
    return files, truth


def post(client: TestClient, filename: str, data: bytes) -> tuple[dict, float, int]:
    start = time.perf_counter()
    response = client.post("/v1/reconstruct", files={"file": (filename, data)})
    return response.json(), time.perf_counter() - start, response.status_code


def row(name: str, result: dict, seconds: float, status: int, truth: np.ndarray | None) -> str:
    if status != 200:
        error = result["error"]
        return (f"| {name} | {status} `{error['code']}`: {error['message']} | | | | | "
                f"{seconds:.2f} |")
    placement = "/".join(value + ("*" if result["detected"][key] else "")
                         for key, value in (("up", result["up"]), ("unit", result["unit"])))
    error = "" if truth is None else f"{shape_error_mm(np.array(result['vertices']), truth):.1f}"
    measures = result["measurements"]
    fit = result.get("fit") or {}
    surface = ", ".join(f"{key.removesuffix('_mm')} {value:.1f}"
                        for key, value in result["error"].items())
    return (f"| {name} | 200 {result['method']}{' posed' if result.get('pose') else ''} | "
            f"{placement} | {error} | {surface} | {measures['height_m']:.3f} m, "
            f"{measures['mass_kg']:.1f} kg | {seconds:.2f}"
            + (f" (fit {fit['seconds']:.2f} s CPU)" if fit else "") + " |")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bundle", type=Path, default=ROOT / "checkpoints" / "default")
    parser.add_argument("--seed", type=int, default=41, help="the posted rest body's seed")
    parser.add_argument("--posed-seeds", type=int, default=30_000,
                        help="the first seed searched for an upright posed body")
    args = parser.parse_args()
    app = create_app(Settings(bundle=args.bundle, device="cpu"))
    with TestClient(app) as client:
        deadline = time.time() + 120
        while client.get("/readyz").status_code != 200:
            if time.time() > deadline:
                print(client.get("/readyz").json(), file=sys.stderr)
                return 1
            time.sleep(0.2)
        humans = app.state.service.humans
        faces = np.array(client.get("/v1/topology").json()["faces"])
        files, truth = shape_files(client, args.seed, faces)
        print("| posted | answer | up/unit | shape error mm | error of its surface, mm | "
              "reported | s |\n| --- | --- | --- | ---: | ---: | --- | ---: |")
        for name, filename, data in files:
            print(row(name, *post(client, filename, data), truth), flush=True)
        seed = upright_seeds(humans, 1, start=args.posed_seeds)[0]
        rest, surface, _ = body(humans, seed, True)
        vertices, posed_faces = remesh(surface, faces, "decimated+shuffled", seed)
        posed = trimesh.Trimesh(to_file(vertices, "y", "cm"), posed_faces, process=False)
        print(row(f"posed body {seed}, decimated and shuffled, cm, Y-up (PLY)",
                  *post(client, "posed.ply", posed.export(file_type="ply")), rest), flush=True)
        for name, thing in (("a sphere", trimesh.creation.icosphere(subdivisions=3)),
                            ("a cube", trimesh.creation.box()),
                            ("a body-sized box, Z-up, metres",
                             trimesh.creation.box(extents=(0.5, 0.3, 1.8)))):
            print(row(name, *post(client, "thing.obj", thing.export(file_type="obj")), None))
    return 0


if __name__ == "__main__":
    sys.exit(main())
