"""POST /v1/sample: random humans, shapes or poses. Parses, chooses a format and hands the job
to the batcher (service/batching.py) within the bound of bodies in flight (service/limits.py);
the work itself is service/generate.py."""

from fastapi import APIRouter, Depends, Request, Response

from model.conditions import BodyRequest
from service.checks import check_body, check_categories
from service.errors import ApiError
from service.formats import Output, check_format, choose_format, media_types
from service.generate import SampleJob
from service.gltf import GlbOptions
from service.routes.common import output_response, responses, unless_disconnected
from service.schemas import (
    POST_ERRORS,
    SampleRequest,
    SampleResponse,
    category_list,
    require_json,
)
from service.state import ReadyState, ServiceState

router = APIRouter(tags=["generate"])

RESPONSES = responses(SampleResponse, "GLB (one scene, humans side by side) or JSON samples", 406,
                      *POST_ERRORS)


def body_request(body: SampleRequest) -> BodyRequest | None:
    if body.body is None:
        return None
    return BodyRequest(**{name: value if name == "sex" else tuple(value)
                          for name, value in body.body.model_dump(exclude_none=True).items()})


def sample_job(body: SampleRequest, fmt: str) -> SampleJob:
    names = category_list(body.pose_category)
    return SampleJob(what=body.what, fmt=fmt, count=body.count, seed=body.seed,
                     truncation=body.truncation, with_body=body.with_body,
                     categories=None if names is None else tuple(names),
                     body=body_request(body),
                     options=GlbOptions(body.influences, body.skeleton, body.layout,
                                        body.compress, body.lod, body.bind, body.bone_axes))


@router.post("/v1/sample", responses=RESPONSES, response_class=Response,
             dependencies=[Depends(require_json)])
async def sample(body: SampleRequest, request: Request,
                 state: ReadyState) -> Response:
    """Random humans (a sampled shape skinned with a sampled pose), shapes (rest pose) or poses.

    Same seed, same bundle, same device: the same bytes, whatever other requests are served at
    the same time (concurrent requests of one kind share one batched forward pass). Sample i of
    a request uses seed + i. GLB humans are skinned meshes whose skeleton nodes carry the pose;
    JSON vertices are in Anny axes (Z-up, metres): posed and standing on z = 0 for humans, rest
    pose for shapes. Past the bound of bodies in flight a request waits, then gets 503 with
    Retry-After.
    """
    default = "json" if body.what == "pose" else "glb"
    check_categories(state.humans, body.what, category_list(body.pose_category))
    check_body(state.humans, body.what, body_request(body))
    fmt = choose_format(body.format, request.headers.get("accept"), default)
    if fmt is None:
        raise ApiError(406, "not_acceptable", f"Accept must admit {media_types()}.")
    check_format(fmt, "sample", body.what, body.count)
    job = sample_job(body, fmt)
    output = await unless_disconnected(request, generate(state, job))
    return output_response(output, request)


async def generate(state: ServiceState, job: SampleJob) -> Output:
    """The job's bytes, within the bound of bodies in flight."""
    async with state.limiter.hold(job.count):
        return await state.batcher.run(job)
