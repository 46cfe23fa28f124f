"""The output formats, one registry: each format's media type, download name and encoders.
Adding a format is one more `OutputFormat` in `FORMATS`; the request schemas, content
negotiation, /v1/sample, /v1/interpolate and /v1/reconstruct read them from here, and a format's
`check` refuses, before any work, what it cannot hold (a VRM is one avatar).

Encoders get the network outputs already checked finite (service/generate.py) and return bytes.
A pose reconstruction (no body) is JSON whatever the format.
"""

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import orjson
import torch

from model.errors import DomainError
from model.humans import HumanModel, Poses, Shapes
from service.checks import require_finite
from service.encode import (
    GLB_TYPE,
    JSON_OPTIONS,
    JSON_TYPE,
    VRM_TYPE,
    measurement_dicts,
    pose_dicts,
    samples_document,
)
from service.gltf import (
    GlbOptions,
    GlbTemplate,
    HumanGeometry,
    encode_humans,
    encode_morph_sequence,
    encode_shapes,
)
from service.gltf.vrm import encode_vrm


@dataclass(frozen=True)
class Output:
    body: bytes
    media_type: str
    filename: str | None = None  # a download's Content-Disposition name; None: inline JSON


@dataclass(frozen=True)
class Samples:
    """What one sample job encodes: `shapes` (the mean body for poses shown on a body), `poses`
    (None for shapes), sample i from seed i."""

    what: str
    seeds: list[int]
    shapes: Shapes | None
    poses: Poses | None
    with_body: bool = False
    options: GlbOptions = field(default_factory=GlbOptions)


@dataclass(frozen=True)
class Sequence:
    """Interpolation frames: `frames` (T, V, 3) vertices, `codes` per domain (T, latent)."""

    what: str
    method: str
    codes: dict[str, torch.Tensor]
    shapes: Shapes
    poses: Poses | None
    frames: torch.Tensor
    lod: int = 0  # GLB level of detail


@dataclass(frozen=True)
class Reconstruction:
    """A reconstructed shape: by the template encoder (`method` "template") or by the fit
    ("fit": `fit` statistics, and `poses` and `posed_vertices` when it fitted a pose)."""

    method: str
    shapes: Shapes
    error: dict
    placement: dict
    start: float  # time.perf_counter() at the request's start: JSON reports the seconds
    poses: Poses | None = None
    posed_vertices: torch.Tensor | None = None
    fit: dict | None = None
    options: GlbOptions = field(default_factory=GlbOptions)  # how a GLB or VRM is written


@dataclass(frozen=True)
class OutputFormat:
    media_type: str
    extension: str | None  # a download's file extension; None: an inline JSON body
    samples: Callable[[HumanModel, GlbTemplate, Samples], bytes]
    sequence: Callable[[HumanModel, GlbTemplate, Sequence], bytes]
    reconstruction: Callable[[HumanModel, GlbTemplate, Reconstruction], bytes]
    # (route, what, count) -> None, or raises DomainError for what the format cannot hold
    check: Callable[[str, str, int], None] | None = None

    def output(self, body: bytes, name: str) -> Output:
        filename = None if self.extension is None else name + self.extension
        return Output(body, self.media_type, filename)


def human_geometries(shapes: Shapes, poses: Poses | None, seeds) -> list[HumanGeometry]:
    measurements = measurement_dicts(shapes.measurements)
    count = len(seeds)
    rest = shapes.rest_vertices.expand(count, -1, -1).cpu().numpy()
    heads = shapes.bone_heads.expand(count, -1, -1).cpu().numpy()
    quats = None if poses is None else poses.quats.cpu().numpy()
    last = len(measurements) - 1
    return [HumanGeometry(rest[i], heads[i], None if quats is None else quats[i],
                          {"seed": seed, "measurements": measurements[min(i, last)]})
            for i, seed in enumerate(seeds)]


# ---- GLB ----------------------------------------------------------------------------------

def glb_samples(humans: HumanModel, glb: GlbTemplate, job: Samples) -> bytes:
    if job.what == "shape":
        return encode_shapes(glb, human_geometries(job.shapes, None, job.seeds), job.options)
    return encode_humans(glb, human_geometries(job.shapes, job.poses, job.seeds), job.options)


def glb_sequence(humans: HumanModel, glb: GlbTemplate, job: Sequence) -> bytes:
    return encode_morph_sequence(glb, job.frames.cpu().numpy(), {
        "what": job.what, "steps": len(job.frames), "method": job.method}, lod=job.lod)


def glb_reconstruction(humans: HumanModel, glb: GlbTemplate, job: Reconstruction) -> bytes:
    geometry = human_geometries(job.shapes, job.poses, [None])
    if job.method == "template":
        extras = {"reconstruction_error": job.error, "method": "template"}
    else:
        extras = {"fit_error": job.error, "method": "fit", "fit": job.fit}
    geometry[0].extras.update({**extras, **job.placement,
                               "phenotype": humans.phenotypes(job.shapes)[0]})
    return encode_humans(glb, geometry, job.options)  # rigged as sampled; at rest if unposed


# ---- VRM ----------------------------------------------------------------------------------

def vrm_check(route: str, what: str, count: int) -> None:
    """A VRM file is one avatar: a human or shape of /v1/sample, count 1, or a reconstruction."""
    if route == "interpolate" or what == "pose" or count != 1:
        raise DomainError("format vrm holds one avatar: what=human or shape with count 1 on "
                          "/v1/sample, or a /v1/reconstruct body; use glb for the rest.",
                          "unsupported_format")


def vrm_samples(humans: HumanModel, glb: GlbTemplate, job: Samples) -> bytes:
    (body,) = human_geometries(job.shapes, None, job.seeds)
    return encode_vrm(glb, body, f"DSPP {job.what} {job.seeds[0]}", job.options)


def vrm_sequence(humans: HumanModel, glb: GlbTemplate, job: Sequence) -> bytes:
    vrm_check("interpolate", job.what, len(job.frames))  # raises: the route checks first


def vrm_reconstruction(humans: HumanModel, glb: GlbTemplate, job: Reconstruction) -> bytes:
    (body,) = human_geometries(job.shapes, None, [None])
    body.extras.update({"method": job.method, "phenotype": humans.phenotypes(job.shapes)[0]})
    return encode_vrm(glb, body, "DSPP reconstruction", job.options)


# ---- JSON ---------------------------------------------------------------------------------

def json_samples(humans: HumanModel, glb: GlbTemplate, job: Samples) -> bytes:
    shapes, poses = job.shapes, job.poses
    latents = {}
    if job.what in ("human", "shape"):
        latents["shape"] = shapes.codes
    if poses is not None:
        latents["pose"] = poses.codes
    vertices = None
    if job.what == "shape":
        vertices = shapes.rest_vertices
    elif job.what == "human" or job.with_body:
        vertices = humans.pose_vertices(shapes, poses)
        require_finite("posed body", vertices)
    return samples_document(
        humans.bundle.bundle_id, job.seeds, latents, vertices=vertices,
        poses=None if poses is None else pose_dicts(poses.quats, humans.joints),
        measurements=None if shapes is None or job.with_body else
        measurement_dicts(shapes.measurements))


def json_sequence(humans: HumanModel, glb: GlbTemplate, job: Sequence) -> bytes:
    steps = len(job.frames)
    frame_docs = []
    pose_docs = None if job.poses is None else pose_dicts(job.poses.quats, humans.joints)
    measures = measurement_dicts(job.shapes.measurements) if "shape" in job.codes else None
    vertices = job.frames.cpu().numpy()
    for i in range(steps):
        frame = {"t": i / (steps - 1),
                 "latent": {d: c[i].cpu().numpy() for d, c in job.codes.items()},
                 "vertices": vertices[i]}
        if pose_docs is not None:
            frame["pose"] = pose_docs[i]
        if measures is not None:
            frame["measurements"] = measures[i]
        frame_docs.append(frame)
    return orjson.dumps({"model": humans.bundle.bundle_id, "what": job.what,
                         "method": job.method, "frames": frame_docs}, option=JSON_OPTIONS)


def json_reconstruction(humans: HumanModel, glb: GlbTemplate, job: Reconstruction) -> bytes:
    shapes, poses = job.shapes, job.poses
    document = {"model": humans.bundle.bundle_id, "what": "shape", "method": job.method,
                **job.placement, "latent": shapes.codes[0].cpu().numpy()}
    if job.method == "fit":
        document["pose_latent"] = None if poses is None else poses.codes[0].cpu().numpy()
    document["vertices"] = shapes.rest_vertices[0].cpu().numpy()
    if job.method == "fit":
        document["posed_vertices"] = job.posed_vertices[0].cpu().numpy()
        document["pose"] = None if poses is None else pose_dicts(poses.quats, humans.joints)[0]
    document["measurements"] = measurement_dicts(shapes.measurements)[0]
    document["phenotype"] = humans.phenotypes(shapes)[0]
    document["error"] = job.error
    if job.fit is not None:
        document["fit"] = job.fit
    document["seconds"] = round(time.perf_counter() - job.start, 4)
    return orjson.dumps(document, option=JSON_OPTIONS)


# The registry. Its order is the schemas' (OpenAPI enum) order.
FORMATS: dict[str, OutputFormat] = {
    "glb": OutputFormat(GLB_TYPE, ".glb", glb_samples, glb_sequence, glb_reconstruction),
    "json": OutputFormat(JSON_TYPE, None, json_samples, json_sequence, json_reconstruction),
    "vrm": OutputFormat(VRM_TYPE, ".vrm", vrm_samples, vrm_sequence, vrm_reconstruction,
                        vrm_check),
}
JSON = FORMATS["json"]


def check_format(fmt: str, route: str, what: str, count: int) -> None:
    """DomainError if format `fmt` cannot hold what the request asks (before any work)."""
    check = FORMATS[fmt].check
    if check is not None:
        check(route, what, count)


def choose_format(requested: str | None, accept: str | None, default: str) -> str | None:
    """The explicit `format`, else the Accept header, else `default`; None if Accept admits
    none of the formats."""
    if requested:
        return requested
    if not accept:
        return default
    types = [part.split(";")[0].strip().lower() for part in accept.split(",")]
    named = [name for name, fmt in FORMATS.items() if fmt.media_type in types]
    if len(named) == 1:
        return named[0]
    if named:
        return default if default in named else named[0]
    if any(t in ("*/*", "model/*", "application/*") for t in types):
        return default
    return None


def media_types() -> str:
    """'model/gltf-binary or application/json': for the 406 answer."""
    return " or ".join(fmt.media_type for fmt in FORMATS.values())
