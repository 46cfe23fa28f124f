"""Reconstruction, the work behind POST /v1/reconstruct, without the web framework (the route
parses the body and hands over vertices, a mesh file or quaternions; `bench/inprocess.py` calls
this module directly).

A mesh in the template topology and order is encoded by the shape encoder ("method":
"template"); any other mesh (a scan, another tool's export, a remeshed or reordered body) is
fitted by optimisation ("method": "fit", model/fit.py). Axes and units are detected from the
body unless `up` and `unit` are given. Refusals are domain errors (model/errors.py).
"""

import time
from functools import lru_cache

import numpy as np
import orjson
import torch

from model.errors import DomainError, FitError
from model.fit import FitResult, Fitter
from model.humans import HumanModel, Poses
from model.placement import Placement, detect_placement, to_anny_axes
from service.checks import require_finite
from service.encode import JSON_OPTIONS, pose_dicts
from service.formats import FORMATS, JSON, Output, Reconstruction
from service.generate import check_outputs
from service.gltf import DEFAULT_OPTIONS, GlbOptions, GlbTemplate
from service.meshes import MeshFile
from service.metrics import FIT_SECONDS, encode_timer


@lru_cache(maxsize=2)
def fitter_for(humans: HumanModel) -> Fitter:
    """One fitter per loaded model, built on the first fit (about 0.4 s)."""
    return Fitter(humans)


def pose_quaternions(rotations: dict[str, list[float]], joints: list[str]) -> np.ndarray:
    """(C, 4) unit quaternions of the joints, identity where `rotations` names none."""
    unknown = sorted(set(rotations) - set(joints))
    if unknown:
        raise DomainError(f"Unknown joint {unknown[0]!r}; the joints are {', '.join(joints)}.",
                          "unknown_joint")
    quats = np.tile(np.array([1.0, 0.0, 0.0, 0.0], dtype=np.float32), (len(joints), 1))
    for name, q in rotations.items():
        q = np.asarray(q, dtype=np.float64)
        scale = np.abs(q).max()  # |q / scale| is in [1, 2]: it cannot overflow, as the norm
        if scale < 1e-6:  # of [1e308, 1e308, 0, 0] did (to inf, which passed a zero check)
            raise DomainError(f"The quaternion of {name!r} is zero.", "invalid_rotation")
        unit = q / scale
        quats[joints.index(name)] = unit / np.linalg.norm(unit)
    return quats


def check_vertex_count(humans: HumanModel, vertices: np.ndarray) -> None:
    """JSON vertices are in the template's order: as many as it has."""
    vertex_count = humans.config.vertex_count
    if len(vertices) != vertex_count:
        raise DomainError(f"Got {len(vertices)} vertices; the template has {vertex_count}.",
                          "vertex_count_mismatch")


def reconstruct_mesh(humans: HumanModel, glb: GlbTemplate, mesh: MeshFile, up: str | None,
                     unit: str | None, fit: str, fmt: str, fit_seconds: float,
                     options: GlbOptions = DEFAULT_OPTIONS) -> Output:
    """A mesh file: the template path when it is the template, else a fit (of at most
    `fit_seconds`). `options`: how a GLB or VRM answer is written."""
    start = time.perf_counter()
    require_finite("uploaded mesh", mesh.vertices)  # 1e39 in an OBJ is inf as float32
    faces = humans.faces.cpu().numpy()
    ordered = None if fit == "always" else mesh.template_order(faces)
    if (ordered is None or mesh.posed) and fit == "never":
        vertex_count = humans.config.vertex_count
        if len(mesh.vertices) != vertex_count:
            raise DomainError(
                f"The mesh has {len(mesh.vertices)} vertices; the template has {vertex_count} "
                "(vertices in the template's order). Leave out fit=never to fit it.",
                "vertex_count_mismatch")
        raise DomainError(
            "The mesh has the template's vertex count but "
            + ("is skinned into a pose" if mesh.posed else "not its faces")
            + ". Leave out fit=never to fit it.", "not_template_topology")
    placement = detect_placement(mesh.vertices, up, unit)
    fitter = fitter_for(humans)
    if ordered is not None and not mesh.posed:
        vertices = fitter.to_rest_frame(to_anny_axes(ordered, placement))
        return reconstruct_shape(humans, glb, vertices, fmt, placement, start,
                                 {"flipped_diagonals": mesh.flipped_diagonals}, options)
    try:
        if ordered is not None:  # the template, posed by the file's skeleton
            result = fitter.fit(to_anny_axes(ordered, placement), faces, pose=True,
                                seconds=fit_seconds, template_order=True)
        else:
            result = fitter.fit(to_anny_axes(mesh.vertices, placement), mesh.faces,
                                seconds=fit_seconds)
    except FitError:
        FIT_SECONDS.labels("refused").observe(time.perf_counter() - start)
        raise
    FIT_SECONDS.labels("fitted").observe(result.wall_seconds)
    return fitted_output(humans, glb, result, placement, fmt, start, options)


def placement_fields(placement: Placement | None) -> dict:
    if placement is None:
        return {}
    return {"up": placement.up, "unit": placement.unit,
            "detected": {"up": placement.up_detected, "unit": placement.unit_detected}}


@torch.inference_mode()
def reconstruct_shape(humans: HumanModel, glb: GlbTemplate, vertices: np.ndarray, fmt: str,
                      placement: Placement | None = None, start: float | None = None,
                      topology: dict | None = None,
                      options: GlbOptions = DEFAULT_OPTIONS) -> Output:
    """The template path: the shape encoder, then the decoder. `topology`: how an uploaded
    mesh matched the template (its quads split along the other diagonal)."""
    start = time.perf_counter() if start is None else start
    shapes, errors = humans.reconstruct_shapes(torch.from_numpy(vertices)[None])
    check_outputs(shapes, None)
    require_finite("reconstruction error", *errors.values())
    error = {k: round(float(v[0]), 4) for k, v in errors.items()}
    return reconstruction_output(humans, glb, fmt, Reconstruction(
        "template", shapes, error, {**placement_fields(placement), **(topology or {})},
        start, options=options))


@torch.inference_mode()
def fitted_output(humans: HumanModel, glb: GlbTemplate, result: FitResult,
                  placement: Placement, fmt: str, start: float,
                  options: GlbOptions = DEFAULT_OPTIONS) -> Output:
    shapes = humans.decode_shapes(result.shape_code)
    poses = None
    if result.pose_code is not None:
        poses = Poses(result.pose_code.to(humans.device), result.quats.to(humans.device))
    check_outputs(shapes, poses)
    error = {"mean_mm": round(result.mean_mm, 4), "p95_mm": round(result.p95_mm, 4)}
    fit = {"cpu_seconds": round(result.seconds, 4),
           "seconds": round(result.wall_seconds, 4), "timed_out": result.timed_out,
           "rounds": result.rounds, "heading_deg": round(result.heading_deg, 3),
           "translation_m": result.translation.round(5)}
    return reconstruction_output(humans, glb, fmt, Reconstruction(
        "fit", shapes, error, placement_fields(placement), start, poses,
        result.posed_vertices, fit, options))


def reconstruction_output(humans: HumanModel, glb: GlbTemplate, fmt: str,
                          reconstruction: Reconstruction) -> Output:
    with encode_timer(fmt):
        body = FORMATS[fmt].reconstruction(humans, glb, reconstruction)
    return FORMATS[fmt].output(body, "reconstruction")


@torch.inference_mode()
def reconstruct_pose(humans: HumanModel, quats: np.ndarray) -> Output:
    """(C, 4) quaternions through the pose encoder and decoder: always JSON."""
    poses, degrees = humans.reconstruct_poses(torch.from_numpy(quats)[None])
    check_outputs(None, poses)
    require_finite("reconstruction error", degrees)
    degrees = degrees[0].cpu().numpy()
    with encode_timer("json"):
        return JSON.output(orjson.dumps({
            "model": humans.bundle.bundle_id, "what": "pose",
            "latent": poses.codes[0].cpu().numpy(),
            "pose": pose_dicts(poses.quats, humans.joints)[0],
            "error": {"mean_deg": round(float(degrees.mean()), 4),
                      "max_deg": round(float(degrees.max()), 4),
                      "per_joint_deg": dict(zip(humans.joints, degrees.round(4).tolist(),
                                                strict=True))}}, option=JSON_OPTIONS),
            "reconstruction")


