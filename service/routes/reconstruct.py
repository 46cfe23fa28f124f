"""POST /v1/reconstruct: encode a given shape (mesh) or pose; its code and reconstruction."""

from typing import Annotated, Literal

import numpy as np
import orjson
import torch
from fastapi import APIRouter, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from pydantic import TypeAdapter, ValidationError

from service.encode import GLB_TYPE, JSON_OPTIONS, measurement_dicts, pose_dicts
from service.errors import ApiError, require_finite, validation_api_error
from service.gltf import encode_shapes
from service.meshes import upload_to_vertices
from service.metrics import encode_timer
from service.routes.sample import check_outputs, glb_response, human_geometries, json_response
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
                 "description": "GLB, embedded glTF, OBJ, PLY or STL in the template topology"}}}},
}}}
RESPONSES = {
    200: {"model": ShapeReconstruction | PoseReconstruction,
          "content": {GLB_TYPE: {"schema": {"type": "string", "format": "binary"}}},
          "description": "code, reconstruction and error statistics (JSON, or GLB with "
                         "format=glb for shapes)"},
    **error_responses(*POST_ERRORS),
}


async def read_input(request: Request, state: ServiceState, up, unit):
    """('shape', (V, 3) vertices) or ('pose', (C, 4) quaternions) from JSON or multipart."""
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
        faces = state.bundle.assets["faces"].cpu().numpy()
        vertices = await run_in_threadpool(upload_to_vertices, data, upload.filename,
                                           upload.content_type, up, unit, faces, vertex_count)
        require_finite("uploaded mesh", vertices)  # 1e39 in an OBJ is inf as float32
        return "shape", vertices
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


@torch.inference_mode()
def reconstruct_shape(state: ServiceState, vertices: np.ndarray, fmt: str) -> Response:
    humans = state.humans
    shapes, errors = humans.reconstruct_shapes(torch.from_numpy(vertices)[None])
    check_outputs(shapes, None)
    require_finite("reconstruction error", *errors.values())
    error = {k: round(float(v[0]), 4) for k, v in errors.items()}
    if fmt == "glb":
        with encode_timer("glb"):
            geometry = human_geometries(shapes, None, [None])
            geometry[0].extras["reconstruction_error"] = error
            return glb_response(encode_shapes(state.glb, geometry), "reconstruction")
    with encode_timer("json"):
        return json_response(orjson.dumps({
            "model": state.bundle.bundle_id, "what": "shape",
            "latent": shapes.codes[0].cpu().numpy(),
            "vertices": shapes.rest_vertices[0].cpu().numpy(),
            "measurements": measurement_dicts(shapes.measurements)[0],
            "error": error}, option=JSON_OPTIONS))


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
        description="up axis of an uploaded mesh; default y for glTF/GLB (as the spec says), z "
                    "for OBJ/PLY/STL")] = None,
    unit: Annotated[Literal["m", "cm", "mm"], Query()] = "m",
) -> Response:
    """Encode a shape (a mesh in the template topology: multipart `file`, or JSON vertices) or
    a pose (JSON rotations); returns the latent code, the reconstruction and its errors
    (per-vertex mean/max in mm, or per-joint degrees). A GLB from /v1/sample posted back
    reconstructs its bind-pose (rest) body."""
    what, values = await read_input(request, state, up, unit)
    if what == "shape":
        return await run_in_threadpool(reconstruct_shape, state, values, format)
    return await run_in_threadpool(reconstruct_pose, state, values)
