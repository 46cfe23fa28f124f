"""POST /v1/reconstruct: parses a shape (vertices or a mesh file) or a pose and hands it to
service/reconstruct.py, the work (the template encoder or the fit)."""

from typing import Annotated, Literal

import numpy as np
from fastapi import APIRouter, Depends, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from pydantic import TypeAdapter, ValidationError

from service.errors import ApiError, validation_api_error
from service.gltf import (
    BINDS,
    BONE_AXES,
    COMPRESSIONS,
    INFLUENCES,
    LODS,
    SKELETONS,
    GlbOptions,
)
from service.meshes import MeshLimits, mesh_format, read_mesh
from service.reconstruct import (  # noqa: F401 (pose_quaternions: tests/test_hardening.py)
    check_vertex_count,
    pose_quaternions,
    reconstruct_mesh,
    reconstruct_pose,
    reconstruct_shape,
)
from service.routes.common import output_response, responses
from service.schemas import (
    POST_ERRORS,
    Format,
    PoseInput,
    PoseReconstruction,
    ReconstructJson,
    ShapeInput,
    ShapeReconstruction,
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
RESPONSES = responses(
    ShapeReconstruction | PoseReconstruction,
    "code, reconstruction (rest, and posed when fitted) and error statistics (JSON, or GLB with "
    "format=glb for shapes). 422 codes of uploads: invalid_mesh, unsupported_extension, "
    "ambiguous_axes, ambiguous_units, implausible_size, not_a_human, or fit=never on another "
    "topology", *POST_ERRORS)


async def read_input(request: Request, state: ServiceState):
    """('shape', (V, 3) vertices), ('mesh', MeshFile) or ('pose', (C, 4) quaternions)."""
    media = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if media == "application/json":
        try:
            payload = RECONSTRUCT_JSON.validate_json(await request.body())
        except ValidationError as error:
            raise validation_api_error(error) from None
        if isinstance(payload, ShapeInput):
            vertices = np.asarray(payload.vertices, dtype=np.float32)
            check_vertex_count(state.humans, vertices)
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
        return "mesh", await run_in_threadpool(read_mesh, data, fmt, limits)
    raise ApiError(415, "unsupported_media_type",
                   "Send application/json or multipart/form-data with a mesh file.")


def _text(values: tuple) -> tuple[str, ...]:
    """Allowed option values as query strings."""
    return tuple(map(str, values))


def glb_options(
    influences: Annotated[Literal[_text(INFLUENCES)], Query(
        description="GLB/VRM skin influences per vertex, as /v1/sample's")] = "4",
    skeleton: Annotated[Literal[SKELETONS], Query(
        description="GLB/VRM skeleton, as /v1/sample's")] = "full",
    compress: Annotated[Literal[COMPRESSIONS], Query(
        description="GLB/VRM compression, as /v1/sample's")] = "none",
    lod: Annotated[Literal[_text(LODS)], Query(
        description="GLB/VRM level of detail, as /v1/sample's")] = "0",
    bind: Annotated[Literal[BINDS], Query(
        description="GLB bind pose, as /v1/sample's (a VRM is bound in t)")] = "a",
    bone_axes: Annotated[Literal[BONE_AXES], Query(
        description="GLB/VRM bone frames, as /v1/sample's")] = "world",
) -> GlbOptions:
    """The GLB options of a reconstruction's rigged answer (query strings: numbers as text)."""
    return GlbOptions(int(influences), skeleton, "row", compress,
                      lod if lod == "all" else int(lod), bind, bone_axes)


@router.post("/v1/reconstruct", responses=RESPONSES, openapi_extra=REQUEST_BODY,
             response_class=Response)
async def reconstruct(
    request: Request, state: ReadyState, options: Annotated[GlbOptions, Depends(glb_options)],
    format: Annotated[Format, Query()] = "json",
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
    GLB from /v1/sample posted back reconstructs its bind-pose (rest) body (a T-bound one, by
    the fit). `format=glb` answers the skinned, rigged human /v1/sample would, in the fitted pose
    (at rest when none), written with the GLB options of the query; `format=vrm`, the avatar."""
    what, values = await read_input(request, state)
    if what == "mesh":
        output = await run_in_threadpool(reconstruct_mesh, state.humans, state.glb, values, up,
                                         unit, fit, format, state.settings.fit_seconds, options)
    elif what == "shape":
        output = await run_in_threadpool(reconstruct_shape, state.humans, state.glb, values,
                                         format, options=options)
    else:
        output = await run_in_threadpool(reconstruct_pose, state.humans, values)
    return output_response(output)  # JSON not gzipped (unchanged)
