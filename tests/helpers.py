"""Helpers the tests share, and bench/fit.py and bench/reconstruct_files.py with them: tiny
training runs, known-answer bodies for the fit, and a TestClient of a loaded service. Test modules
import this module, never each other (`from helpers import ...`: tests/ is on pytest's path)."""

import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh
from fastapi.testclient import TestClient

from model.humans import HumanModel
from model.rig import Rig
from model.rotations import geodesic_deg, quat_to_matrix
from model.train import main as train_cli
from service.gltf import GlbTemplate, bone_transforms, skin_vertices
from service.gltf.container import _numpy

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_BUNDLE = ROOT / "checkpoints" / "default"


# ---- a loaded service ---------------------------------------------------------------------

def wait_ready(client: TestClient, seconds: float = 120.0) -> None:
    deadline = time.time() + seconds
    while time.time() < deadline:
        if client.get("/readyz").status_code == 200:
            return
        time.sleep(0.2)
    raise AssertionError(f"not ready: {client.get('/readyz').json()}")


def wait_loaded(client: TestClient, seconds: float = 60.0) -> dict:
    """The /readyz answer once loading has finished, one way or the other."""
    deadline = time.time() + seconds
    while time.time() < deadline:
        response = client.get("/readyz")
        if response.status_code == 200 or "still loading" not in response.text:
            return response.json()
        time.sleep(0.1)
    raise AssertionError("still loading")


@contextmanager
def ready_client(bundle: Path = DEFAULT_BUNDLE, raise_server_exceptions: bool = True,
                 **settings) -> Iterator[TestClient]:
    """A TestClient of the app on `bundle` (CPU; `settings` are more Settings fields), once
    /readyz says ready."""
    from service.app import create_app
    from service.settings import Settings

    app = create_app(Settings(bundle=bundle, device="cpu", **settings))
    with TestClient(app, raise_server_exceptions=raise_server_exceptions) as client:
        wait_ready(client)
        yield client


# ---- tiny training runs -------------------------------------------------------------------

TINY_CONFIG = """
seed = 1
[data]
shapes = "{shapes}"
poses = "{poses}"
[model]
shape_basis = 16
shape_latent = 8
shape_noise = 8
pose_latent = 6
pose_noise = 6
hidden = 32
shape_gan_hidden = 0
pose_gan_hidden = 0
geometry_points = 256
[train]
"""
TINY_TRAIN = {"batch_size": 16, "save_every": 20, "log_every": 5, "pca_bodies": 32,
              "eval_shapes": 8, "shape_prior_steps": 0, "pose_prior_steps": 0}


def write_config(tmp_path, tiny_data, steps=40, name="tiny.toml", **train):
    """A tiny config over the tiny data sets; `train` overrides TINY_TRAIN's [train] values."""
    path = tmp_path / name
    values = {"steps": steps, **TINY_TRAIN, **train}
    path.write_text(TINY_CONFIG.format(shapes=tiny_data / "shapes", poses=tiny_data / "poses")
                    + "".join(f"{key} = {value}\n" for key, value in values.items()))
    return path


def run(tmp_path, config, name, *extra):
    out, run_dir = tmp_path / name, tmp_path / "runs" / name
    assert train_cli(["--config", str(config), "--out", str(out), "--run-dir", str(run_dir),
                      "--device", "cpu", *extra]) == 0
    return out, run_dir



# ---- known-answer bodies for the fit --------------------------------------------------------

SCALE = {"m": 1.0, "cm": 100.0, "mm": 1000.0}


def body(humans: HumanModel, seed: int, posed: bool):
    """(rest (V, 3), surface (V, 3), pose quats (C, 4) or None) of a decoded sample, in Anny
    axes and metres. Seeds above 10,000 are far from the fitter's own candidate draws."""
    shapes = humans.decode_shapes(humans.shape_codes_from_seeds([seed]))
    rest = shapes.rest_vertices
    if not posed:
        return rest[0].numpy().astype(np.float64), rest[0].numpy().astype(np.float64), None
    poses = humans.decode_poses(humans.pose_codes_from_seeds([seed]))
    surface = humans.pose_vertices(shapes, poses)[0]
    return rest[0].numpy().astype(np.float64), surface.numpy().astype(np.float64), poses.quats[0]


def upright_seeds(humans: HumanModel, count: int, start: int = 10_000) -> list[int]:
    """Seeds whose posed body stands (taller than 1.5 times its depth and about as tall as it
    is wide): the bodies whose up axis a file's extents can tell. Lying, crouching and
    cartwheeling poses are asked for their axes instead (see test_placement_*)."""
    seeds = []
    for seed in range(start, start + 400):
        _, surface, _ = body(humans, seed, True)
        extent = np.ptp(surface, axis=0)
        if extent[2] > 1.6 * extent[1] and extent[2] > 0.8 * extent.max():
            seeds.append(seed)
        if len(seeds) == count:
            return seeds
    raise AssertionError("too few upright poses among the samples")


def remesh(vertices: np.ndarray, faces: np.ndarray, kind: str, seed: int):
    """Another mesh of the same surface: `kind` joins steps with '+'."""
    rng = np.random.default_rng(seed)
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    for step in kind.split("+"):
        if step == "subdivided":
            mesh = mesh.subdivide()
        elif step == "decimated":
            pytest.importorskip("fast_simplification")
            mesh = mesh.simplify_quadric_decimation(face_count=len(mesh.faces) // 4)
        elif step == "retriangulated":  # finer, then back to about the template's count
            pytest.importorskip("fast_simplification")
            mesh = mesh.subdivide().simplify_quadric_decimation(face_count=len(faces))
        elif step == "shuffled":
            order = rng.permutation(len(mesh.vertices))
            mesh = trimesh.Trimesh(mesh.vertices[order], np.argsort(order)[mesh.faces],
                                   process=False)
        elif step == "noisy":  # 1 mm per coordinate
            mesh = trimesh.Trimesh(mesh.vertices + rng.normal(0, 0.001, mesh.vertices.shape),
                                   mesh.faces, process=False)
        elif step == "cut":  # the 10% of faces nearest a random vertex: one hole
            centres = mesh.triangles_center
            seed_point = mesh.vertices[rng.integers(len(mesh.vertices))]
            distance = np.linalg.norm(centres - seed_point, axis=1)
            keep = distance > np.quantile(distance, 0.1)
            mesh = trimesh.Trimesh(mesh.vertices, mesh.faces[keep], process=False)
        elif step == "dropped":  # the vertices no face uses left out, as a scan has none
            mesh.remove_unreferenced_vertices()
        elif step != "same":
            raise ValueError(step)
    return np.asarray(mesh.vertices), np.asarray(mesh.faces)


def to_file(vertices: np.ndarray, up: str, unit: str) -> np.ndarray:
    """Anny axes and metres -> a file's axes and unit (Y-up as glTF: (x, y, z) -> (x, z, -y))."""
    if up == "y":
        vertices = np.stack([vertices[:, 0], vertices[:, 2], -vertices[:, 1]], 1)
    return vertices * SCALE[unit]


def shape_error_mm(rest: np.ndarray, truth: np.ndarray) -> float:
    difference = rest - truth
    return float(np.linalg.norm(difference - difference.mean(0), axis=1).mean() * 1000.0)


def pose_error_deg(result, quats) -> float:
    return float(geodesic_deg(quat_to_matrix(result.quats[0]), quat_to_matrix(quats)).mean())


# ---- posing GLB bodies outside the encoders -------------------------------------------------

def truncation_error_mm(template: GlbTemplate, rest_vertices, bone_heads, pose_quats,
                        influences: int = 8) -> dict:
    """The skinning error of the file's weights (`influences` 8 or 4) against anny's full ones.

    Poses (B, V, 3) rest bodies with (B, J, 3) rest heads and (B, C, 4) poses (or one body
    without the batch axis) through `model.rig.Rig` with the full and with the file's weights;
    returns the max and mean vertex distance in mm.
    """
    full = template.rigs()[0]
    skin = template.skin(influences, "full")
    kept = Rig.from_sparse_weights(template.bone_names, template.parents, skin.bones[skin.joints],
                                   skin.weights)
    tensors = [torch.as_tensor(np.asarray(_numpy(a), dtype=np.float32))
               for a in (rest_vertices, bone_heads, pose_quats)]
    if tensors[0].dim() == 2:
        tensors = [t[None] for t in tensors]
    with torch.no_grad():
        reference = full.skin(*tensors, on_ground=False)
        posed = kept.skin(*tensors, on_ground=False)
    distance_mm = (reference - posed).norm(dim=-1) * 1000.0
    return {"max_mm": float(distance_mm.max()), "mean_mm": float(distance_mm.mean())}


def posed_vertices(template: GlbTemplate, vertices: np.ndarray, heads: np.ndarray,
                   rotations: np.ndarray, skin_matrix=None) -> np.ndarray:
    """The skinned body (V, 3) float64, glTF axes, root left in place, with the file's weights
    (`skin_matrix`, default the 8 largest). `rotations` are the (C, 3, 3) local rotations of the
    canonical joints (every other bone keeps its rest orientation relative to its parent).
    Leading batch axes (B, V, 3), (B, J, 3), (B, C, 3, 3) pose a batch at once."""
    single = np.ndim(vertices) == 2
    if single:
        vertices, heads, rotations = vertices[None], heads[None], rotations[None]
    affine = bone_transforms(template, np.asarray(heads, dtype=np.float64),
                             np.asarray(rotations, dtype=np.float64))
    out = np.empty(np.shape(vertices))
    skin_vertices(template.skin_matrix if skin_matrix is None else skin_matrix, vertices, affine,
                  out)
    return out[0] if single else out


def posed_lowest_y(template: GlbTemplate, vertices: np.ndarray, heads: np.ndarray,
                   rotations: np.ndarray) -> float:
    """The lowest y of the skinned body (glTF axes, root left in place), 8 largest weights."""
    return float(posed_vertices(template, vertices, heads, rotations)[:, 1].min())


# ---- levels of detail -----------------------------------------------------------------------

def lod_surface_error_mm(vertices: np.ndarray, faces: np.ndarray, lod_faces: np.ndarray,
                         samples: int = 20_000) -> tuple[float, float]:
    """(mean, max) symmetric surface distance in mm between a body (V, 3) over the template's
    `faces` and the same vertices over a level's `lod_faces` (template vertex indices): points
    sampled by area on each surface, measured to the other (`model.surface.surface_distances`
    over each point's 8 nearest vertices' triangles: never below the true distance)."""
    from model.surface import FaceRing, sample_surface, surface_distances

    vertices = np.asarray(vertices, dtype=np.float64)
    there, _ = sample_surface(vertices, lod_faces, samples)
    back, _ = sample_surface(vertices, faces, samples)
    distances = np.concatenate([
        surface_distances(there, vertices, FaceRing(faces, len(vertices)), 8),
        surface_distances(back, vertices, FaceRing(lod_faces, len(vertices)), 8)]) * 1e3
    return float(distances.mean()), float(distances.max())
