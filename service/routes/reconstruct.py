"""POST /v1/reconstruct: encode a given shape (mesh) or pose; its code and reconstruction.

A mesh in the template topology and order is encoded by the shape encoder ("method":
"template"); any other mesh (a scan, another tool's export, a remeshed or reordered body) is
fitted by optimisation ("method": "fit", model/fit.py). Axes and units are detected from the
body unless `up` and `unit` are given.
"""

import time
from functools import lru_cache
from typing import Annotated, Literal

import numpy as np
import orjson
import torch
from fastapi import APIRouter, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from pydantic import TypeAdapter, ValidationError

from model.fit import (
    FitError,
    FitResult,
    Fitter,
    Placement,
    detect_placement,
    to_anny_axes,
)
from model.humans import HumanModel, Poses
from service.encode import GLB_TYPE, JSON_OPTIONS, measurement_dicts, pose_dicts
from service.errors import ApiError, require_finite, validation_api_error
from service.generate import check_outputs, human_geometries
from service.gltf import encode_humans, encode_shapes
from service.meshes import MeshFile, MeshLimits, mesh_format, read_mesh
from service.metrics import FIT_SECONDS, encode_timer
from service.routes.common import api_errors, glb_response, json_response
from service.schemas import (
    POST_ERRORS,
    PoseInput,
    PoseReconstruction,
    ReconstructJson,
    ShapeInput,
    ShapeReconstruction,
    error_responses,
)
from service.state import ReadyState, ServiceState

router = APIRouter(tags=["encode"])
RECONSTRUCT_JSON = TypeAdapter(ReconstructJson)

REQUEST_BODY = {"requestBody": {"required": True, "content": {
    "application/json": {"schema": {"oneOf": [ShapeInput.model_json_schema(),
                                              PoseInput.model_json_schema()]},
                         "example": {"what": "pose",
                                     "rotations": {"lowerarm01.L": [0.92388, 0, 0.38268, 0]}}},
    "multipart/form-data": {"schema": {"type": "object", "required": ["file"], "properties": {
        "file": {"type": "string", "format": "binary",
                 "description": "GLB, embedded glTF, OBJ, PLY or STL: any human mesh (the "
                                "template topology is encoded, any other is fitted)"}}}},
}}}
RESPONSES = {
    200: {"model": ShapeReconstruction | PoseReconstruction,
          "content": {GLB_TYPE: {"schema": {"type": "string", "format": "binary"}}},
          "description": "code, reconstruction (rest, and posed when fitted) and error "
                         "statistics (JSON, or GLB with format=glb for shapes). 422 codes of "
                         "uploads: invalid_mesh, unsupported_extension, ambiguous_axes, "
                         "ambiguous_units, implausible_size, not_a_human, or fit=never on "
                         "another topology"},
    **error_responses(*POST_ERRORS),
}


@lru_cache(maxsize=2)
def fitter_for(humans: HumanModel) -> Fitter:
    """One fitter per loaded model, built on the first fit (about 0.4 s)."""
    return Fitter(humans)


async def read_input(request: Request, state: ServiceState):
    """('shape', (V, 3) vertices), ('mesh', MeshFile) or ('pose', (C, 4) quaternions)."""
    media = request.headers.get("content-type", "").split(";")[0].strip().lower()
    vertex_count = state.humans.config.vertex_count
    if media == "application/json":
        try:
            payload = RECONSTRUCT_JSON.validate_json(await request.body())
        except ValidationError as error:
            raise validation_api_error(error) from None
        if isinstance(payload, ShapeInput):
            vertices = np.asarray(payload.vertices, dtype=np.float32)
            if len(vertices) != vertex_count:
                raise ApiError(422, "vertex_count_mismatch",
                               f"Got {len(vertices)} vertices; the template has {vertex_count}.")
            return "shape", vertices
        return "pose", pose_quaternions(payload.rotations, state.humans.joints)
    if media == "multipart/form-data":
        form = await request.form()
        upload = form.get("file")
        if upload is None or isinstance(upload, str):
            raise ApiError(422, "invalid_request", "multipart body needs a 'file' part")
        data = await upload.read()
        fmt = mesh_format(upload.filename, upload.content_type)
        limits = MeshLimits(state.settings.max_mesh_vertices, state.settings.max_mesh_faces)
        mesh = await run_in_threadpool(read_mesh, data, fmt, limits)
        require_finite("uploaded mesh", mesh.vertices)  # 1e39 in an OBJ is inf as float32
        return "mesh", mesh
    raise ApiError(415, "unsupported_media_type",
                   "Send application/json or multipart/form-data with a mesh file.")


def pose_quaternions(rotations: dict[str, list[float]], joints: list[str]) -> np.ndarray:
    unknown = sorted(set(rotations) - set(joints))
    if unknown:
        raise ApiError(422, "unknown_joint", f"Unknown joint {unknown[0]!r}; the joints are "
                       f"{', '.join(joints)}.")
    quats = np.tile(np.array([1.0, 0.0, 0.0, 0.0], dtype=np.float32), (len(joints), 1))
    for name, q in rotations.items():
        q = np.asarray(q, dtype=np.float64)
        scale = np.abs(q).max()  # |q / scale| is in [1, 2]: it cannot overflow, as the norm
        if scale < 1e-6:  # of [1e308, 1e308, 0, 0] did (to inf, which passed a zero check)
            raise ApiError(422, "invalid_rotation", f"The quaternion of {name!r} is zero.")
        unit = q / scale
        quats[joints.index(name)] = unit / np.linalg.norm(unit)
    return quats


def reconstruct_mesh(state: ServiceState, mesh: MeshFile, up: str | None, unit: str | None,
                     fit: str, fmt: str) -> Response:
    """A mesh file: the template path when it is the template, else a fit."""
    start = time.perf_counter()
    faces = state.humans.faces.cpu().numpy()
    ordered = None if fit == "always" else mesh.template_order(faces)
    if (ordered is None or mesh.posed) and fit == "never":
        vertex_count = state.humans.config.vertex_count
        if len(mesh.vertices) != vertex_count:
            raise ApiError(422, "vertex_count_mismatch", (
                f"The mesh has {len(mesh.vertices)} vertices; the template has {vertex_count} "
                "(vertices in the template's order). Leave out fit=never to fit it."))
        raise ApiError(422, "not_template_topology", (
            "The mesh has the template's vertex count but "
            + ("is skinned into a pose" if mesh.posed else "not its faces")
            + ". Leave out fit=never to fit it."))
    try:
        placement = detect_placement(mesh.vertices, up, unit)
    except FitError as error:
        raise ApiError(422, error.code, str(error)) from None
    fitter = fitter_for(state.humans)
    if ordered is not None and not mesh.posed:
        vertices = fitter.to_rest_frame(to_anny_axes(ordered, placement))
        return reconstruct_shape(state, vertices, fmt, placement, start)
    try:
        if ordered is not None:  # the template, posed by the file's skeleton
            result = fitter.fit(to_anny_axes(ordered, placement), faces, pose=True,
                                seconds=state.settings.fit_seconds, template_order=True)
        else:
            result = fitter.fit(to_anny_axes(mesh.vertices, placement), mesh.faces,
                                seconds=state.settings.fit_seconds)
    except FitError as error:
        FIT_SECONDS.labels("refused").observe(time.perf_counter() - start)
        raise ApiError(422, error.code, str(error)) from None
    FIT_SECONDS.labels("fitted").observe(result.wall_seconds)
    return fitted_response(state, result, placement, fmt, start)


def placement_fields(placement: Placement | None) -> dict:
    if placement is None:
        return {}
    return {"up": placement.up, "unit": placement.unit,
            "detected": {"up": placement.up_detected, "unit": placement.unit_detected}}


@torch.inference_mode()
def reconstruct_shape(state: ServiceState, vertices: np.ndarray, fmt: str,
                      placement: Placement | None = None,
                      start: float | None = None) -> Response:
    """The template path: the shape encoder, then the decoder."""
    start = time.perf_counter() if start is None else start
    humans = state.humans
    shapes, errors = humans.reconstruct_shapes(torch.from_numpy(vertices)[None])
    check_outputs(shapes, None)
    require_finite("reconstruction error", *errors.values())
    error = {k: round(float(v[0]), 4) for k, v in errors.items()}
    if fmt == "glb":
        with encode_timer("glb"):
            geometry = human_geometries(shapes, None, [None])
            geometry[0].extras.update({"reconstruction_error": error, "method": "template",
                                       **placement_fields(placement)})
            return glb_response(encode_shapes(state.glb, geometry), "reconstruction")
    with encode_timer("json"):
        return json_response(orjson.dumps({
            "model": state.bundle.bundle_id, "what": "shape", "method": "template",
            **placement_fields(placement),
            "latent": shapes.codes[0].cpu().numpy(),
            "vertices": shapes.rest_vertices[0].cpu().numpy(),
            "measurements": measurement_dicts(shapes.measurements)[0],
            "error": error, "seconds": round(time.perf_counter() - start, 4)},
            option=JSON_OPTIONS))


@torch.inference_mode()
def fitted_response(state: ServiceState, result: FitResult, placement: Placement, fmt: str,
                    start: float) -> Response:
    humans = state.humans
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
    if fmt == "glb":
        with encode_timer("glb"):
            geometry = human_geometries(shapes, poses, [None])
            geometry[0].extras.update({"fit_error": error, "method": "fit", "fit": fit,
                                       **placement_fields(placement)})
            encode = encode_shapes if poses is None else encode_humans
            return glb_response(encode(state.glb, geometry), "reconstruction")
    with encode_timer("json"):
        return json_response(orjson.dumps({
            "model": state.bundle.bundle_id, "what": "shape", "method": "fit",
            **placement_fields(placement),
            "latent": shapes.codes[0].cpu().numpy(),
            "pose_latent": None if poses is None else poses.codes[0].cpu().numpy(),
            "vertices": shapes.rest_vertices[0].cpu().numpy(),
            "posed_vertices": result.posed_vertices[0].cpu().numpy(),
            "pose": None if poses is None else pose_dicts(poses.quats, humans.joints)[0],
            "measurements": measurement_dicts(shapes.measurements)[0],
            "error": error, "fit": fit, "seconds": round(time.perf_counter() - start, 4)},
            option=JSON_OPTIONS))


@torch.inference_mode()
def reconstruct_pose(state: ServiceState, quats: np.ndarray) -> Response:
    humans = state.humans
    poses, degrees = humans.reconstruct_poses(torch.from_numpy(quats)[None])
    check_outputs(None, poses)
    require_finite("reconstruction error", degrees)
    degrees = degrees[0].cpu().numpy()
    with encode_timer("json"):
        return json_response(orjson.dumps({
            "model": state.bundle.bundle_id, "what": "pose",
            "latent": poses.codes[0].cpu().numpy(),
            "pose": pose_dicts(poses.quats, humans.joints)[0],
            "error": {"mean_deg": round(float(degrees.mean()), 4),
                      "max_deg": round(float(degrees.max()), 4),
                      "per_joint_deg": dict(zip(humans.joints, degrees.round(4).tolist(),
                                                strict=True))}}, option=JSON_OPTIONS))


@router.post("/v1/reconstruct", responses=RESPONSES, openapi_extra=REQUEST_BODY,
             response_class=Response)
async def reconstruct(
    request: Request, state: ReadyState,
    format: Annotated[Literal["json", "glb"], Query()] = "json",
    up: Annotated[Literal["y", "z"] | None, Query(
        description="up axis of an uploaded mesh; detected from the body (its long axis) "
                    "when absent")] = None,
    unit: Annotated[Literal["m", "cm", "mm"] | None, Query(
        description="unit of an uploaded mesh; detected from the body's size when "
                    "absent")] = None,
    fit: Annotated[Literal["auto", "always", "never"], Query(
        description="auto: encode a mesh in the template topology, fit any other; always: "
                    "fit even the template; never: refuse other topologies")] = "auto",
) -> Response:
    """Encode a shape or a pose; returns the latent code, the reconstruction and its errors.

    A mesh file (multipart `file`: GLB, embedded glTF, OBJ, PLY, STL) in the template topology
    is encoded (`"method": "template"`; error per vertex, mm); any other topology, vertex
    order or pose is fitted (`"method": "fit"`: shape code, pose, the rest and posed bodies in
    the template topology, the surface distance in mm and the time taken). The response says
    the `up` axis and `unit` it used and whether each was detected. JSON vertices (template
    order, Anny axes, metres) and JSON poses (rotations per joint) are encoded directly. A
    GLB from /v1/sample posted back reconstructs its bind-pose (rest) body."""
    what, values = await read_input(request, state)
    with api_errors():
        if what == "mesh":
            return await run_in_threadpool(reconstruct_mesh, state, values, up, unit, fit,
                                           format)
        if what == "shape":
            return await run_in_threadpool(reconstruct_shape, state, values, format)
        return await run_in_threadpool(reconstruct_pose, state, values)
