"""Request and response models. Unknown fields, out-of-range numbers, NaN/Inf and numbers
outside the float32 range are 422s; types are strict (no "3" for 3, no 0 for false)."""

from typing import Annotated, Literal

from fastapi import Request
from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, model_validator
from pydantic_core import PydanticCustomError

from service.errors import ApiError
from service.formats import FORMATS
from service.gltf import BINDS, BONE_AXES, LODS

FLOAT32_MAX = 3.4028234663852886e38  # numpy.finfo(numpy.float32).max
# 2**53 - 1: the largest integer every JSON parser holds exactly (JavaScript's doubles, and the
# validators that compare numbers as doubles); above it a client reading our "seed" back would
# see another number.
SEED_MAX = 2**53 - 1
MAX_COUNT = 64
# The request's seed leaves room for its count: sample i uses seed + i, and the last one stays
# within SEED_MAX whatever the count (a bound the schema states, unlike a rule across fields).
REQUEST_SEED_MAX = SEED_MAX - (MAX_COUNT - 1)
# Finite in float32: a JSON number like 1e39 is finite as a float64 but infinite once the
# networks see it as a float32.
Finite = Annotated[float, Field(allow_inf_nan=False, ge=-FLOAT32_MAX, le=FLOAT32_MAX)]


def _no_text_or_bool(value):
    if isinstance(value, (str, bool)):  # bool too: to Python, True is the int 1
        raise PydanticCustomError("int_type", "Input should be a valid integer")
    return value


# A JSON integer: 3 or 3.0 (JSON Schema's "integer" admits both), never "3", true or 3.5.
Integer = Annotated[int, Field(strict=False), BeforeValidator(_no_text_or_bool)]
# Flat, not Annotated[Integer, Field(...)]: nested, pydantic writes "ge"/"le" into the schema
# instead of "minimum"/"maximum".
Seed = Annotated[int, Field(strict=False, ge=0, le=REQUEST_SEED_MAX,
                            description="non-negative integer"),
                 BeforeValidator(_no_text_or_bool)]
Format = Literal[tuple(FORMATS)]  # "glb", "json": the registry's names


def _levels_of_detail(allowed: tuple) -> BeforeValidator:
    """A level of detail among `allowed`, never true or false (to Python, True == 1)."""
    def check(value):
        if isinstance(value, bool) or value not in allowed:
            raise PydanticCustomError("literal_error", "Input should be one of {allowed}",
                                      {"allowed": ", ".join(map(repr, allowed))})
        return value
    return BeforeValidator(check)


# One schema per type of value (a mixed enum defeats typed client generators).
LevelOfDetail = Annotated[Literal[0, 1, 2, 3] | Literal["all"], _levels_of_detail(LODS)]
SequenceLevelOfDetail = Annotated[Literal[0, 1, 2, 3], _levels_of_detail(LODS[:-1])]
CategoryName = Annotated[str, Field(min_length=1, max_length=64)]
PoseCategory = Annotated[
    CategoryName | Annotated[list[CategoryName], Field(min_length=1, max_length=32)] | None,
    Field(description="pose categories to draw poses from (a name or a list; see /v1/models); "
                      "a sample's category is drawn from its seed in proportion to the "
                      "categories' training frames; default: the upright everyday categories "
                      "(a bundle trained with categories)")]


def category_list(value: str | list[str] | None) -> list[str] | None:
    return [value] if isinstance(value, str) else value


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, strict=True)


async def require_json(request: Request) -> None:
    """Dependency of the JSON routes: 415 for any other media type (a form post, text/plain,
    no Content-Type at all)."""
    media = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if media != "application/json" and not (media.startswith("application/")
                                            and media.endswith("+json")):
        raise ApiError(415, "unsupported_media_type",
                       "Send the request body as JSON with Content-Type: application/json.")


Range = Annotated[list[Finite], Field(min_length=2, max_length=2,
                                     description="[min, max], inclusive")]


class BodyConditions(Strict):
    """What a sampled body must be; every field optional (see /v1/models for the ranges the
    bundle spans). No field asked: adults 18-80, as without `body`."""

    sex: Literal["female", "male"] | None = Field(
        None, description="anny's gender parameter up to (male) or above (female) 0.5")
    age: Range | None = Field(None, description="morphological age in years, as anny's "
                              "calibrated distribution maps it; default 18-80")
    height_m: Range | None = Field(None, description="measured height, m")
    mass_kg: Range | None = Field(None, description="measured mass, kg")
    bmi: Range | None = Field(None, description="measured mass / height^2, kg/m^2")
    waist_m: Range | None = Field(None, description="measured waist circumference, m")

    model_config = ConfigDict(extra="forbid", strict=True, json_schema_extra={
        "examples": [{"sex": "female", "age": [65, 80]}, {"age": [6, 10]},
                     {"sex": "male", "height_m": [1.85, 2.0], "bmi": [27, 35]}]})

    @model_validator(mode="after")
    def ordered(self):
        for name in ("age", "height_m", "mass_kg", "bmi", "waist_m"):
            bounds = getattr(self, name)
            if bounds is not None and bounds[0] > bounds[1]:
                raise ValueError(f"{name}: min must not exceed max")
        return self


class SampleRequest(Strict):
    what: Literal["human", "shape", "pose"] = Field("human", description="what to sample")
    count: Integer = Field(1, ge=1, le=MAX_COUNT)
    seed: Seed | None = Field(None, description="sample i uses seed + i; random when absent")
    truncation: float = Field(1.0, gt=0.0, le=4.0, description="scale of z ~ N(0, I)")
    format: Format | None = Field(None, description="default: glb, or json for poses; "
                                  "without it the Accept header decides; vrm: one VRM 1.0 "
                                  "avatar (what=human or shape, count 1), T-pose, no pose")
    with_body: bool = Field(False, description="pose only: also return the mean body in the "
                            "sampled pose")
    pose_category: PoseCategory = None
    body: BodyConditions | None = Field(None, description="human or shape only: sex, age, "
                                        "height, mass, BMI and waist ranges the body meets")
    # GLB options (#13); JSON ignores them.
    influences: Literal[4, 8] = Field(4, description="GLB skin influences per vertex: 4 (the "
                                      "default, what three.js and most engines read; re-fitted "
                                      "over the training poses) or 8 (two sets)")
    skeleton: Literal["full", "humanoid"] = Field(
        "full", description="GLB skeleton: the full rig, or only the humanoid bones (Unity "
        "HumanBodyBones names) with the other bones' weights merged into them")
    layout: Literal["row", "grid", "scatter"] = Field(
        "row", description="GLB placement of several bodies by their posed footprints, at "
        "least 5 cm apart: one row along +X facing +Z, a grid of rows, or scattered at random "
        "places and headings drawn from the seed (the same seed, the same crowd)")
    compress: Literal["none", "quantize", "meshopt", "draco"] = Field(
        "none", description="GLB compression: KHR_mesh_quantization, EXT_meshopt_compression "
        "(quantized), or KHR_draco_mesh_compression")
    lod: LevelOfDetail = Field(
        0, description="GLB level of detail: 0 (every triangle), 1, 2 or 3 (about 50, 25 and 10% "
        "of them: a subset of the vertices with new triangles, UV seams and skin kept), or all "
        "(every level in one file: each body's finest mesh node names the coarser ones with "
        "MSFT_lod)")
    bind: Literal[BINDS] = Field(
        "a", description="GLB bind pose of rigged bodies: a (the template's rest, upper arms 48 "
        "degrees below horizontal) or t (upper arms horizontal, forearms and knees straight: "
        "the rest body posed into it and skinned from there); the pose shown is the same in "
        "world space either way")
    bone_axes: Literal[BONE_AXES] = Field(
        "world", description="GLB bone frames: world (every bone's bind frame the world's "
        "axes) or limb (each bone's +Y from its head towards its child, the mean of its "
        "children where several, +Z forward; bind matrices to match), as Blender's import and "
        "Mixamo-style retargeting expect")

    model_config = ConfigDict(extra="forbid", strict=True, json_schema_extra={
        "examples": [{"what": "human", "count": 2, "seed": 7, "format": "json"},
                     {"what": "pose", "count": 4, "seed": 1, "pose_category": ["walk", "run"]},
                     {"what": "human", "count": 8, "seed": 3,
                      "body": {"sex": "female", "age": [65, 80]}}]})


class ShapeInput(Strict):
    what: Literal["shape"]
    vertices: list[Annotated[list[Finite], Field(min_length=3, max_length=3)]] = Field(
        description="rest-pose vertices in the template order, metres, Anny axes (Z-up)")


class PoseInput(Strict):
    what: Literal["pose"]
    rotations: dict[str, Annotated[list[Finite], Field(min_length=4, max_length=4)]] = Field(
        description="unit quaternion (w, x, y, z) per canonical joint; absent joints: identity")

    model_config = ConfigDict(extra="forbid", strict=True, json_schema_extra={
        "examples": [{"what": "pose",
                      "rotations": {"lowerarm01.L": [0.92388, 0.0, 0.38268, 0.0]}}]})


ReconstructJson = Annotated[ShapeInput | PoseInput, Field(discriminator="what")]


class Endpoint(Strict):
    seed: Seed | None = None
    latent: list[Finite] | None = Field(None, min_length=1, max_length=1024)

    @model_validator(mode="after")
    def one_of(self):
        if (self.seed is None) == (self.latent is None):
            raise ValueError("give exactly one of seed or latent")
        return self


class InterpolateRequest(Strict):
    what: Literal["shape", "pose", "human"] = "shape"
    start: Endpoint
    end: Endpoint
    steps: Integer = Field(8, ge=2, le=64)
    method: Literal["linear", "slerp"] = "linear"
    truncation: float = Field(1.0, gt=0.0, le=4.0)
    format: Format = "json"
    pose_category: PoseCategory = None
    lod: SequenceLevelOfDetail = Field(0, description="GLB level of detail of the sequence's "
                                       "mesh, 0 to 3 as /v1/sample's; JSON ignores it")

    model_config = ConfigDict(extra="forbid", strict=True, json_schema_extra={
        "examples": [{"what": "shape", "start": {"seed": 1}, "end": {"seed": 2}, "steps": 8,
                      "method": "slerp", "format": "json"}]})


class JointRotation(BaseModel):
    quat: list[float] = Field(description="(w, x, y, z)")
    euler_xyz_deg: list[float] = Field(description="intrinsic XYZ Euler angles, degrees")


class Measurements(BaseModel):
    height_m: float
    waist_m: float
    mass_kg: float


class Sample(BaseModel):
    seed: int | None
    latent: dict[str, list[float]]
    vertices: list[list[float]] | None = None
    pose: dict[str, JointRotation] | None = None
    measurements: Measurements | None = None


class SampleResponse(BaseModel):
    model: str
    samples: list[Sample]

    model_config = ConfigDict(json_schema_extra={"examples": [{
        "model": "dspp-e7278f9d8922",
        "samples": [{"seed": 7, "latent": {"shape": [0.12, -0.05], "pose": [0.3, 0.01]},
                     "vertices": [[0.01, -0.02, 1.62], [0.02, -0.03, 1.61]],
                     "pose": {"lowerarm01.L": {"quat": [0.98, 0.0, 0.17, 0.0],
                                               "euler_xyz_deg": [0.0, 20.0, 0.0]}},
                     "measurements": {"height_m": 1.71, "waist_m": 0.84, "mass_kg": 68.2}}]}]})


class Frame(BaseModel):
    t: float = Field(description="0 at start, 1 at end")
    latent: dict[str, list[float]]
    vertices: list[list[float]] | None = None
    pose: dict[str, JointRotation] | None = None
    measurements: Measurements | None = None


class InterpolateResponse(BaseModel):
    model: str
    what: Literal["shape", "pose", "human"]
    method: Literal["linear", "slerp"]
    frames: list[Frame]


class ShapeError(BaseModel):
    mean_mm: float
    max_mm: float


class Phenotype(BaseModel):
    """The posted body's estimated phenotype: the inverse of a sample's `body` conditions."""

    height_m: float
    mass_kg: float
    bmi: float
    sex_blend: float | None = Field(None, description="0 male .. 1 female, estimated from the "
                                    "code (a bundle with body conditions)")
    sex: Literal["female", "male"] | None = None
    age_years: float | None = Field(None, description="morphological age, estimated")


class ShapeReconstruction(BaseModel):
    model: str
    what: Literal["shape"]
    latent: list[float]
    vertices: list[list[float]]
    measurements: Measurements
    phenotype: Phenotype
    error: ShapeError


class PoseError(BaseModel):
    mean_deg: float
    max_deg: float
    per_joint_deg: dict[str, float]


class PoseReconstruction(BaseModel):
    model: str
    what: Literal["pose"]
    latent: list[float]
    pose: dict[str, JointRotation]
    error: PoseError


class Topology(BaseModel):
    model: str
    axes: str
    vertex_count: int
    faces: list[list[int]]
    uvs: list[list[float]]
    face_uvs: list[list[int]]
    bones: list[str]
    bone_parents: list[int]
    joints: list[str]


class Integrity(BaseModel):
    passed: bool
    format_version: int
    method: str
    files: dict[str, str] = Field(description="sha256 per file (format 2 bundles)")


class ModelInfo(BaseModel):
    bundle_id: str
    format_version: int
    created: str | None = None
    git_commit: str | None = None
    latent: dict[str, int]
    counts: dict[str, int]
    joints: list[str]
    metrics: dict | None = None
    training: dict | None = None
    data: dict | None = None
    model: dict
    integrity: Integrity
    pose_categories: dict = Field(description="names, everyday ones, clips and frames per split")
    body_conditions: dict = Field(description="the `body` fields a sample may ask, each with its "
                                  "unit and the range the bundle's bodies span, and the default "
                                  "draw (empty for a bundle whose shape prior is unconditioned)")
    device: str


class Health(BaseModel):
    """GET /healthz (documented in service/openapi.py)."""
    status: Literal["ok"]


class Ready(BaseModel):
    """GET /readyz when ready (documented in service/openapi.py)."""
    status: Literal["ready"]
    bundle_id: str


class ErrorItem(BaseModel):
    code: str
    field: str = Field(description="where in the request, dotted; empty for the whole body")
    message: str


class ErrorBody(BaseModel):
    code: str
    message: str
    errors: list[ErrorItem] | None = Field(None, description="every problem, when a request "
                                           "has several; the first is `code` and `message`")


class ErrorResponse(BaseModel):
    error: ErrorBody

    model_config = ConfigDict(json_schema_extra={"examples": [{"error": {
        "code": "vertex_count_mismatch",
        "message": "The mesh has 8 vertices; the template has 13718 (vertices must be in the "
                   "template's order)."}}]})


ERROR_DESCRIPTIONS = {
    401: "an API key is needed (when DSPP_API_KEYS is set)",
    406: "Accept admits neither GLB nor JSON",
    408: "the request body did not arrive within DSPP_BODY_TIMEOUT_S",
    413: "the body is over DSPP_MAX_UPLOAD_MB",
    415: "the body is not JSON (or, for /v1/reconstruct, not a mesh upload)",
    422: "invalid request: unknown field, wrong type, out-of-range or non-finite number, "
         "bytes that are not JSON, or an input the networks cannot take",
    429: "over the rate limit (DSPP_RATE_LIMIT_PER_MINUTE); see Retry-After",
    503: "the bundle is not loaded yet, or the work in flight is at its bound (Retry-After)",
}


def error_responses(*statuses: int) -> dict:
    """OpenAPI `responses` entries for the given error statuses."""
    return {status: {"model": ErrorResponse, "description": ERROR_DESCRIPTIONS[status]}
            for status in statuses}


POST_ERRORS = (401, 408, 413, 415, 422, 429, 503)
