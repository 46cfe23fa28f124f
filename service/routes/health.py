"""Liveness, readiness, metrics, the loaded model and the template topology."""

import hashlib

import orjson
from fastapi import APIRouter, Request, Response
from prometheus_client import CONTENT_TYPE_LATEST

from model.skinning import humanoid_map
from service.metrics import exposition
from service.schemas import ErrorResponse
from service.state import ReadyState, ServiceState

router = APIRouter()
NOT_READY = {503: {"model": ErrorResponse, "description": "the bundle is not loaded yet"}}


@router.get("/healthz", tags=["ops"])
def healthz() -> dict:
    """The process is alive."""
    return {"status": "ok"}


@router.get("/readyz", tags=["ops"], responses=NOT_READY)
def readyz(state: ReadyState) -> dict:
    """200 once the bundle is loaded and warmed up, 503 before."""
    return {"status": "ready", "bundle_id": state.bundle.bundle_id}


@router.get("/metrics", tags=["ops"], response_class=Response)
def metrics() -> Response:
    """Prometheus text format."""
    return Response(exposition(), media_type=CONTENT_TYPE_LATEST)


@router.get("/v1/models", tags=["model"], responses=NOT_READY)
def models(state: ReadyState) -> dict:
    """The loaded bundle's manifest: id, sizes, joints, metrics, device, and the pose categories
    a request can name (`pose_category`), with their clips and frames per split, and the
    everyday ones a human is drawn from by default (empty for a bundle without categories)."""
    manifest = state.bundle.manifest
    keys = ("bundle_id", "format_version", "created", "git_commit", "latent", "counts", "joints",
            "metrics", "training", "data", "model")
    categories = state.humans.categories if state.humans.conditional else None
    pose_categories = {
        "names": categories.names if categories else [],
        "everyday": categories.everyday if categories else [],
        "counts": categories.counts if categories else {},
    }
    return {**{k: manifest.get(k) for k in keys}, "pose_categories": pose_categories,
            "device": str(state.humans.device)}


def topology_bytes(state: ServiceState) -> tuple[bytes, str]:
    """The topology document and its ETag, built once per bundle."""
    if state.topology is None:
        assets, manifest = state.bundle.assets, state.bundle.manifest
        body = orjson.dumps({
            "model": manifest["bundle_id"],
            "axes": "Anny: Z-up, metres, facing -Y, left at +X (GLB output is glTF Y-up)",
            "vertex_count": manifest["counts"]["vertices"],
            "faces": assets["faces"].cpu().numpy(),
            "uvs": assets["uvs"].cpu().numpy(),
            "face_uvs": assets["face_uvs"].cpu().numpy(),
            "bones": manifest["bone_names"],
            "bone_parents": assets["bone_parents"].cpu().numpy(),
            "joints": manifest["joints"],
            # Unity HumanBodyBones name, Mixamo name, rig bone (GLB skins carry it too)
            "humanoid_bones": humanoid_map(manifest["bone_names"]),
        }, option=orjson.OPT_SERIALIZE_NUMPY)
        state.topology = body, '"' + hashlib.sha256(body).hexdigest()[:32] + '"'
    return state.topology


@router.get("/v1/topology", tags=["model"], responses=NOT_READY)
def topology(request: Request, state: ReadyState) -> Response:
    """Faces, UVs, bone names and parents of the template, and its humanoid bone map (Unity
    HumanBodyBones and Mixamo names for rig bones): static, cacheable (ETag)."""
    body, etag = topology_bytes(state)
    headers = {"ETag": etag, "Cache-Control": "public, max-age=3600"}
    if request.headers.get("if-none-match") == etag:
        return Response(status_code=304, headers=headers)
    return Response(body, media_type="application/json", headers=headers)
