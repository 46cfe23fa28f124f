"""POST /v1/interpolate: a sequence between two codes or seeds."""

import orjson
import torch
from fastapi import APIRouter, Depends, Response

from model.humans import interpolate_codes
from service.encode import GLB_TYPE, JSON_OPTIONS, measurement_dicts, pose_dicts
from service.errors import ApiError, require_finite
from service.gltf import encode_morph_sequence
from service.metrics import BATCH_SIZE, encode_timer
from service.routes.sample import (
    check_categories,
    check_outputs,
    glb_response,
    json_response,
    pose_codes,
)
from service.schemas import (
    POST_ERRORS,
    Endpoint,
    InterpolateRequest,
    InterpolateResponse,
    category_list,
    error_responses,
    require_json,
)
from service.state import ReadyState, ServiceState

router = APIRouter(tags=["generate"])
RESPONSES = {
    200: {"model": InterpolateResponse,
          "content": {GLB_TYPE: {"schema": {"type": "string", "format": "binary"}}},
          "description": "JSON frames, or one GLB whose morph targets and animation play the "
                         "sequence"},
    **error_responses(*POST_ERRORS),
}


def endpoint_code(state: ServiceState, end: Endpoint, domain: str, truncation: float,
                  categories: list[str] | None = None):
    humans = state.humans
    size = humans.config.shape_latent if domain == "shape" else humans.config.pose_latent
    if end.latent is not None:
        if len(end.latent) != size:
            raise ApiError(422, "invalid_latent", f"A {domain} latent has {size} numbers, "
                           f"got {len(end.latent)}.")
        return torch.tensor(end.latent, dtype=torch.float32, device=humans.device)
    if domain == "shape":
        return humans.shape_codes_from_seeds([end.seed], truncation)[0]
    return pose_codes(humans, [end.seed], truncation, categories)[0]


@torch.inference_mode()
def run_interpolate(state: ServiceState, body: InterpolateRequest) -> Response:
    humans = state.humans
    if body.what == "human" and (body.start.latent is not None or body.end.latent is not None):
        raise ApiError(422, "invalid_request", "what=human interpolates between seeds; give "
                       "latents with what=shape or what=pose.")
    check_categories(humans, body)
    categories = category_list(body.pose_category)
    domains = {"shape": ["shape"], "pose": ["pose"], "human": ["shape", "pose"]}[body.what]
    codes = {d: interpolate_codes(endpoint_code(state, body.start, d, body.truncation, categories),
                                  endpoint_code(state, body.end, d, body.truncation, categories),
                                  body.steps, body.method) for d in domains}
    BATCH_SIZE.observe(body.steps)
    require_finite("interpolated latent", *codes.values())  # slerp of huge codes overflows
    shapes = humans.decode_shapes(codes["shape"]) if "shape" in codes else humans.mean_shape
    poses = humans.decode_poses(codes["pose"]) if "pose" in codes else None
    check_outputs(shapes, poses)
    if poses is None:
        frames = shapes.rest_vertices
    else:
        frames = humans.pose_vertices(shapes, poses)
        require_finite("posed body", frames)
    if body.format == "glb":
        with encode_timer("glb"):
            data = encode_morph_sequence(state.glb, frames.cpu().numpy(), {
                "what": body.what, "steps": body.steps, "method": body.method})
        return glb_response(data, f"interpolate-{body.what}")
    with encode_timer("json"):
        frame_docs = []
        pose_docs = None if poses is None else pose_dicts(poses.quats, humans.joints)
        measures = measurement_dicts(shapes.measurements) if "shape" in codes else None
        vertices = frames.cpu().numpy()
        for i in range(body.steps):
            frame = {"t": i / (body.steps - 1),
                     "latent": {d: c[i].cpu().numpy() for d, c in codes.items()},
                     "vertices": vertices[i]}
            if pose_docs is not None:
                frame["pose"] = pose_docs[i]
            if measures is not None:
                frame["measurements"] = measures[i]
            frame_docs.append(frame)
        return json_response(orjson.dumps({"model": state.bundle.bundle_id, "what": body.what,
                                           "method": body.method, "frames": frame_docs},
                                          option=JSON_OPTIONS))


@router.post("/v1/interpolate", responses=RESPONSES, response_class=Response,
             dependencies=[Depends(require_json)])
def interpolate(body: InterpolateRequest,
                state: ReadyState) -> Response:
    """A sequence of `steps` frames from `start` to `end` (each a seed or a latent code),
    `linear` or `slerp` in the latent space. Shapes are rest bodies, poses are shown on the mean
    body, humans interpolate shape and pose together; JSON vertices are in Anny axes. Seed
    endpoints of a pose draw from `pose_category` (as /v1/sample does)."""
    return run_interpolate(state, body)


