"""POST /v1/sample: random humans, shapes or poses."""

import secrets

import torch
from fastapi import APIRouter, Depends, Request, Response
from fastapi.concurrency import run_in_threadpool

from model.humans import CategoryError, Poses, Shapes
from service.encode import (
    GLB_TYPE,
    JSON_TYPE,
    choose_format,
    measurement_dicts,
    pose_dicts,
    samples_document,
)
from service.errors import ApiError, require_finite
from service.gltf import GlbOptions, HumanGeometry, encode_humans, encode_shapes
from service.metrics import BATCH_SIZE, encode_timer
from service.schemas import (
    POST_ERRORS,
    SampleRequest,
    SampleResponse,
    category_list,
    error_responses,
    require_json,
)
from service.state import ReadyState, ServiceState

router = APIRouter(tags=["generate"])

RESPONSES = {
    200: {"model": SampleResponse,
          "content": {GLB_TYPE: {"schema": {"type": "string", "format": "binary"}}},
          "description": "GLB (one scene, humans side by side) or JSON samples"},
    **error_responses(406, *POST_ERRORS),
}


def glb_response(body: bytes, name: str) -> Response:
    return Response(body, media_type=GLB_TYPE,
                    headers={"Content-Disposition": f'attachment; filename="{name}.glb"'})


def json_response(body: bytes) -> Response:
    return Response(body, media_type=JSON_TYPE)


def human_geometries(shapes: Shapes, poses: Poses | None, seeds) -> list[HumanGeometry]:
    measurements = measurement_dicts(shapes.measurements)
    count = len(seeds)
    rest = shapes.rest_vertices.expand(count, -1, -1).cpu().numpy()
    heads = shapes.bone_heads.expand(count, -1, -1).cpu().numpy()
    quats = None if poses is None else poses.quats.cpu().numpy()
    return [HumanGeometry(rest[i], heads[i], None if quats is None else quats[i],
                          {"seed": seed, "measurements": measurements[min(i, len(measurements) - 1)]})
            for i, seed in enumerate(seeds)]


def pose_codes(humans, seeds: list[int], truncation: float,
               categories: list[str] | None) -> torch.Tensor:
    try:
        return humans.pose_codes_from_seeds(seeds, truncation, categories)
    except CategoryError as error:
        raise ApiError(422, "unknown_pose_category", f"{error}.") from None


def check_categories(humans, body) -> None:
    """Reject a bad pose_category before any work (and before a shape-only request ignores it)."""
    names = category_list(body.pose_category)
    if names and body.what == "shape":
        raise ApiError(422, "invalid_request", "pose_category applies to what=human or pose.")
    try:
        humans.resolve_categories(names)
    except CategoryError as error:
        raise ApiError(422, "unknown_pose_category", f"{error}.") from None


def check_outputs(shapes: Shapes | None, poses: Poses | None) -> None:
    """422 rather than a null in JSON or a refused GLB when a network output is not finite."""
    if shapes is not None:
        require_finite("shape", shapes.codes, shapes.rest_vertices, shapes.bone_heads,
                       *shapes.measurements.values())
    if poses is not None:
        require_finite("pose", poses.codes, poses.quats)


@torch.inference_mode()  # cheaper per tensor operation than no_grad
def run_sample(state: ServiceState, body: SampleRequest, fmt: str) -> Response:
    humans = state.humans
    seed = body.seed if body.seed is not None else secrets.randbelow(2**31)
    seeds = [seed + i for i in range(body.count)]
    BATCH_SIZE.observe(body.count)
    shapes = poses = None
    if body.what in ("human", "shape"):
        shapes = humans.decode_shapes(humans.shape_codes_from_seeds(seeds, body.truncation))
    if body.what in ("human", "pose"):
        codes = pose_codes(humans, seeds, body.truncation, category_list(body.pose_category))
        poses = humans.decode_poses(codes)
    with_body = body.what == "pose" and (body.with_body or fmt == "glb")
    if with_body:
        shapes = humans.mean_shape
    check_outputs(shapes, poses)
    name = f"{body.what}-{seed}" + (f"-x{body.count}" if body.count > 1 else "")

    if fmt == "glb":
        options = GlbOptions(body.influences, body.skeleton, body.layout, body.compress)
        with encode_timer("glb"):
            if body.what == "shape":
                data = encode_shapes(state.glb, human_geometries(shapes, None, seeds), options)
            else:
                data = encode_humans(state.glb, human_geometries(shapes, poses, seeds), options)
        return glb_response(data, name)

    with encode_timer("json"):
        latents = {}
        if body.what in ("human", "shape"):
            latents["shape"] = shapes.codes
        if poses is not None:
            latents["pose"] = poses.codes
        vertices = None
        if body.what == "shape":
            vertices = shapes.rest_vertices
        elif body.what == "human" or with_body:
            vertices = humans.pose_vertices(shapes, poses)
            require_finite("posed body", vertices)
        document = samples_document(
            state.bundle.bundle_id, seeds, latents, vertices=vertices,
            poses=None if poses is None else pose_dicts(poses.quats, humans.joints),
            measurements=None if shapes is None or with_body else
            measurement_dicts(shapes.measurements))
    return json_response(document)


@router.post("/v1/sample", responses=RESPONSES, response_class=Response,
             dependencies=[Depends(require_json)])
async def sample(body: SampleRequest, request: Request,
                 state: ReadyState) -> Response:
    """Random humans (a sampled shape skinned with a sampled pose), shapes (rest pose) or poses.

    Same seed, same bundle, same device: the same bytes. Sample i of a request uses seed + i.
    GLB humans are skinned meshes whose skeleton nodes carry the pose; JSON vertices are in
    Anny axes (Z-up, metres): posed and standing on z = 0 for humans, rest pose for shapes.
    """
    default = "json" if body.what == "pose" else "glb"
    check_categories(state.humans, body)
    fmt = choose_format(body.format, request.headers.get("accept"), default)
    if fmt is None:
        raise ApiError(406, "not_acceptable", f"Accept must admit {GLB_TYPE} or {JSON_TYPE}.")
    if body.what == "pose" and fmt == "json" and not body.with_body:
        return run_sample(state, body, fmt)  # about a millisecond: less than a thread hop costs
    return await run_in_threadpool(run_sample, state, body, fmt)


def warm_up(state: ServiceState) -> None:
    """One request of each kind, so the first real one does not pay for lazy initialisation."""
    for what in ("human", "shape", "pose"):
        for fmt in ("glb", "json"):
            run_sample(state, SampleRequest(what=what, seed=0, format=fmt), fmt)
