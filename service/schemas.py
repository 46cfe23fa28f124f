"""Request and response models. Unknown fields, out-of-range numbers and NaN/Inf are 422s."""

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

Finite = Annotated[float, Field(allow_inf_nan=False)]
Seed = Annotated[int, Field(ge=0, le=2**63 - 1, description="non-negative integer")]
Format = Literal["glb", "json"]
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
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class SampleRequest(Strict):
    what: Literal["human", "shape", "pose"] = Field("human", description="what to sample")
    count: int = Field(1, ge=1, le=64)
    seed: Seed | None = Field(None, description="sample i uses seed + i; random when absent")
    truncation: float = Field(1.0, gt=0.0, le=4.0, description="scale of z ~ N(0, I)")
    format: Format | None = Field(None, description="default: glb, or json for poses; "
                                  "without it the Accept header decides")
    with_body: bool = Field(False, description="pose only: also return the mean body in the "
                            "sampled pose")
    pose_category: PoseCategory = None
    # GLB options (#13); JSON ignores them.
    influences: Literal[4, 8] = Field(8, description="GLB skin influences per vertex: 8 (two "
                                      "sets) or 4, re-fitted over the training poses")
    skeleton: Literal["full", "humanoid"] = Field(
        "full", description="GLB skeleton: the full rig, or only the humanoid bones (Unity "
        "HumanBodyBones names) with the other bones' weights merged into them")
    layout: Literal["row", "grid"] = Field(
        "row", description="GLB placement of several bodies by their posed footprints, at "
        "least 5 cm apart: one row along +X, or a grid of rows")
    compress: Literal["none", "quantize", "meshopt", "draco"] = Field(
        "none", description="GLB compression: KHR_mesh_quantization, EXT_meshopt_compression "
        "(quantized), or KHR_draco_mesh_compression")

    model_config = ConfigDict(extra="forbid", json_schema_extra={
        "examples": [{"what": "human", "count": 2, "seed": 7, "format": "json"},
                     {"what": "pose", "count": 4, "seed": 1, "pose_category": ["walk", "run"]}]})


class ShapeInput(Strict):
    what: Literal["shape"]
    vertices: list[Annotated[list[Finite], Field(min_length=3, max_length=3)]] = Field(
        description="rest-pose vertices in the template order, metres, Anny axes (Z-up)")


class PoseInput(Strict):
    what: Literal["pose"]
    rotations: dict[str, Annotated[list[Finite], Field(min_length=4, max_length=4)]] = Field(
        description="unit quaternion (w, x, y, z) per canonical joint; absent joints: identity")

    model_config = ConfigDict(extra="forbid", json_schema_extra={
        "examples": [{"what": "pose", "rotations": {"lowerarm01.L": [0.92388, 0.0, 0.38268, 0.0]}}]})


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
    steps: int = Field(8, ge=2, le=64)
    method: Literal["linear", "slerp"] = "linear"
    truncation: float = Field(1.0, gt=0.0, le=4.0)
    format: Format = "json"
    pose_category: PoseCategory = None

    model_config = ConfigDict(extra="forbid", json_schema_extra={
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


class ErrorBody(BaseModel):
    code: str
    message: str


class ErrorResponse(BaseModel):
    error: ErrorBody

    model_config = ConfigDict(json_schema_extra={"examples": [{"error": {
        "code": "vertex_count_mismatch",
        "message": "The mesh has 8 vertices; the template has 13718 (vertices must be in the "
                   "template's order)."}}]})
