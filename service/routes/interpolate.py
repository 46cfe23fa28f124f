"""POST /v1/interpolate: a sequence between two codes or seeds (the work: service/generate.py)."""

import asyncio

from fastapi import APIRouter, Depends, Request, Response

from service.checks import check_categories
from service.errors import ApiError
from service.formats import Output, check_format
from service.generate import InterpolateJob, run_interpolate
from service.routes.common import output_response, responses, unless_disconnected
from service.schemas import (
    POST_ERRORS,
    Endpoint,
    InterpolateRequest,
    InterpolateResponse,
    category_list,
    require_json,
)
from service.state import ReadyState, ServiceState

router = APIRouter(tags=["generate"])
RESPONSES = responses(InterpolateResponse, "JSON frames, or one GLB whose morph targets and "
                      "animation play the sequence", *POST_ERRORS)


def endpoint(end: Endpoint) -> tuple:
    return ("latent", end.latent) if end.latent is not None else ("seed", end.seed)


@router.post("/v1/interpolate", responses=RESPONSES, response_class=Response,
             dependencies=[Depends(require_json)])
async def interpolate(body: InterpolateRequest, request: Request,
                      state: ReadyState) -> Response:
    """A sequence of `steps` frames from `start` to `end` (each a seed or a latent code),
    `linear` or `slerp` in the latent space. Shapes are rest bodies, poses are shown on the mean
    body, humans interpolate shape and pose together; JSON vertices are in Anny axes. Seed
    endpoints of a pose draw from `pose_category` (as /v1/sample does)."""
    if body.what == "human" and (body.start.latent is not None or body.end.latent is not None):
        raise ApiError(422, "invalid_request", "what=human interpolates between seeds; give "
                       "latents with what=shape or what=pose.")
    names = category_list(body.pose_category)
    check_categories(state.humans, body.what, names)
    check_format(body.format, "interpolate", body.what, body.steps)
    job = InterpolateJob(body.what, endpoint(body.start), endpoint(body.end), body.steps,
                         body.method, body.format, body.truncation,
                         None if names is None else tuple(names), body.lod)
    output = await unless_disconnected(request, interpolate_within_bound(state, job))
    return output_response(output, request)


async def interpolate_within_bound(state: ServiceState, job: InterpolateJob) -> Output:
    """The job's bytes, within the bound of bodies in flight (a frame counts as a body)."""
    async with state.limiter.hold(job.steps):
        return await asyncio.get_running_loop().run_in_executor(
            state.batcher.encoders, run_interpolate, state.humans, state.glb, job)
