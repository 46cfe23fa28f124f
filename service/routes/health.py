"""Liveness, readiness, metrics, the loaded model and the template topology."""

import gzip
import hashlib

import orjson
from fastapi import APIRouter, Request, Response
from prometheus_client import CONTENT_TYPE_LATEST

from model.conditions import ADULT_AGES, UNITS
from model.skinning import humanoid_map
from service.metrics import exposition
from service.routes.common import json_response
from service.schemas import ModelInfo, Topology, error_responses
from service.state import ReadyState, ServiceState

router = APIRouter()
NOT_READY = error_responses(503)
MODEL_ROUTE_ERRORS = error_responses(401, 429, 503)
TEXT = {200: {"content": {"text/plain": {"schema": {"type": "string"}}},
              "description": "Prometheus text exposition format"}}


# /healthz and /metrics are async: they answer on the event loop and never queue for a thread
# behind generation work (sync routes share one thread pool with it).
@router.get("/healthz", tags=["ops"])
async def healthz() -> dict:
    """The process is alive."""
    return {"status": "ok"}


@router.get("/readyz", tags=["ops"], responses=NOT_READY)
def readyz(state: ReadyState) -> dict:
    """200 once the bundle is loaded and warmed up, 503 before."""
    return {"status": "ready", "bundle_id": state.bundle.bundle_id}


@router.get("/metrics", tags=["ops"], response_class=Response, responses=TEXT)
async def metrics() -> Response:
    """Prometheus text format."""
    return Response(exposition(), media_type=CONTENT_TYPE_LATEST)


def public_manifest(manifest: dict) -> dict:
    """The manifest without what names the training machine's files (data set directories,
    attachments' run paths)."""
    training = dict(manifest.get("training") or {})
    config = dict(training.get("config") or {})
    if "train" in config:
        config["train"] = {k: v for k, v in config["train"].items()
                           if k not in ("shapes", "poses")}
        training["config"] = config
    keys = ("bundle_id", "format_version", "created", "git_commit", "latent", "counts", "joints",
            "metrics", "data", "model")
    return {**{k: manifest.get(k) for k in keys}, "training": training or None}


def body_conditions(humans) -> dict:
    spans = humans.body_spans()
    if spans is None:
        return {}
    fields = {name: {"unit": UNITS[name], "range": span} for name, span in spans.items()}
    return {"fields": fields, "default": {"age": list(ADULT_AGES)}}


@router.get("/v1/models", tags=["model"], responses=MODEL_ROUTE_ERRORS,
            response_model=ModelInfo, response_model_exclude_none=True)
def models(state: ReadyState) -> dict:
    """The loaded bundle's manifest: id, sizes, joints, metrics, device, the integrity check it
    passed at load (sha256 of every file, bundle id recomputed), and the pose categories a
    request can name (`pose_category`), with their clips and frames per split, and the everyday
    ones a human is drawn from by default (empty for a bundle without categories)."""
    categories = state.humans.categories if state.humans.conditional else None
    pose_categories = {
        "names": categories.names if categories else [],
        "everyday": categories.everyday if categories else [],
        "counts": categories.counts if categories else {},
    }
    return {**public_manifest(state.bundle.manifest), "integrity": state.bundle.integrity,
            "pose_categories": pose_categories, "body_conditions": body_conditions(state.humans),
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


@router.get("/v1/topology", tags=["model"], response_class=Response, responses={
    200: {"model": Topology, "description": "the template topology (JSON)"},
    304: {"description": "not modified (If-None-Match)"}, **MODEL_ROUTE_ERRORS})
def topology(request: Request, state: ReadyState) -> Response:
    """Faces, UVs, bone names and parents of the template, and its humanoid bone map (Unity
    HumanBodyBones and Mixamo names for rig bones): static, cacheable (ETag)."""
    body, etag = topology_bytes(state)
    headers = {"ETag": etag, "Cache-Control": "public, max-age=3600"}
    if request.headers.get("if-none-match") == etag:
        return Response(status_code=304, headers=headers)
    if state.topology_gzip is None:
        state.topology_gzip = gzip.compress(body, 6, mtime=0)  # once: a static document
    return json_response(body, request, headers, compressed=state.topology_gzip)
