"""Request -> HumanModel -> bytes: the work behind POST /v1/sample and /v1/interpolate, without
the web framework (the routes parse, choose a format and hand a job over; `bench/inprocess.py`
calls this module directly).

A sample job is drawn in two steps: `draw` runs the networks for a whole batch of jobs of one kind
at once (cross-request batching, service/batching.py), `encode` turns one job's share into bytes by
its format's encoder (service/formats.py). The model is batch-invariant (model/humans.py), so a
job's bytes are the same whatever other jobs shared its batch.
"""

import secrets
from dataclasses import dataclass, field

import torch

from model.conditions import BodyRequest
from model.errors import InvalidLatent
from model.humans import HumanModel, Poses, Shapes, interpolate_codes
from service.checks import require_finite
from service.formats import FORMATS, Output, Samples, Sequence
from service.gltf import GlbOptions, GlbTemplate
from service.metrics import BATCH_SIZE, encode_timer


@dataclass(frozen=True)
class SampleJob:
    """One POST /v1/sample, parsed: sample i uses seed + i."""

    what: str = "human"
    fmt: str = "glb"
    count: int = 1
    seed: int | None = None
    truncation: float = 1.0
    with_body: bool = False
    categories: tuple[str, ...] | None = None
    body: BodyRequest | None = None
    options: GlbOptions = field(default_factory=GlbOptions)

    def __post_init__(self):
        if self.seed is None:
            object.__setattr__(self, "seed", secrets.randbelow(2**31))

    @property
    def seeds(self) -> list[int]:
        return [self.seed + i for i in range(self.count)]

    @property
    def kind(self) -> str:
        """Jobs of one kind share a batched forward pass."""
        return self.what

    @property
    def inline(self) -> bool:
        """Cheap enough (about a millisecond) to run on the event loop: less than a thread hop."""
        return self.what == "pose" and self.fmt == "json" and not self.with_body


@dataclass
class Drawn:
    """A job's share of a batch: its shapes and/or poses."""

    shapes: Shapes | None
    poses: Poses | None


def _rows(value, start: int, stop: int):
    if value is None:
        return None
    if isinstance(value, Shapes):
        return Shapes(value.codes[start:stop], value.rest_vertices[start:stop],
                      value.bone_heads[start:stop],
                      {k: v[start:stop] for k, v in value.measurements.items()})
    return Poses(value.codes[start:stop], value.quats[start:stop])


@torch.inference_mode()
def draw(humans: HumanModel, jobs: list[SampleJob]) -> list[Drawn]:
    """One batched forward pass for jobs of one kind (each job's seeds, truncation, body
    conditions and pose categories row by row); raises model.errors.CategoryError for a
    category the bundle lacks, BodyConditionError for conditions it cannot meet."""
    what = {job.what for job in jobs}
    if len(what) != 1:
        raise ValueError(f"one kind per batch, got {sorted(what)}")
    what = what.pop()
    seeds = [seed for job in jobs for seed in job.seeds]
    truncation = [job.truncation for job in jobs for _ in range(job.count)]
    BATCH_SIZE.observe(len(seeds))
    shapes = poses = None
    if what in ("human", "shape"):
        bodies = [job.body for job in jobs for _ in range(job.count)]
        shapes = humans.sample_shapes(seeds, truncation, bodies)
    if what in ("human", "pose"):
        per_seed = [None if job.categories is None else list(job.categories)
                    for job in jobs for _ in range(job.count)]
        poses = humans.sample_poses(seeds, truncation, per_seed=per_seed)
    if what == "human":  # each pose on its own body: no arm or leg sunk into it
        poses, _ = humans.clear_of_bodies(shapes, poses)
    drawn, start = [], 0
    for job in jobs:
        drawn.append(Drawn(_rows(shapes, start, start + job.count),
                           _rows(poses, start, start + job.count)))
        start += job.count
    return drawn


def check_outputs(shapes: Shapes | None, poses: Poses | None) -> None:
    """OutOfRange rather than a null in JSON or a refused GLB when an output is not finite."""
    if shapes is not None:
        require_finite("shape", shapes.codes, shapes.rest_vertices, shapes.bone_heads,
                       *shapes.measurements.values())
    if poses is not None:
        require_finite("pose", poses.codes, poses.quats)


@torch.inference_mode()  # cheaper per tensor operation than no_grad
def encode(humans: HumanModel, glb: GlbTemplate, job: SampleJob, drawn: Drawn) -> Output:
    """One job's bytes from its share of a batch."""
    shapes, poses, seeds = drawn.shapes, drawn.poses, job.seeds
    with_body = job.what == "pose" and (job.with_body or job.fmt == "glb")
    if with_body:
        shapes = humans.mean_shape
    check_outputs(shapes, poses)
    name = f"{job.what}-{job.seed}" + (f"-x{job.count}" if job.count > 1 else "")
    fmt = FORMATS[job.fmt]
    with encode_timer(job.fmt):
        data = fmt.samples(humans, glb, Samples(job.what, seeds, shapes, poses, with_body,
                                                job.options))
    return fmt.output(data, name)


def run_sample(humans: HumanModel, glb: GlbTemplate, job: SampleJob) -> Output:
    """One job alone: `draw` then `encode` (what a batch of one does)."""
    return encode(humans, glb, job, draw(humans, [job])[0])


def warm_up(humans: HumanModel, glb: GlbTemplate) -> None:
    """One job of each kind, so the first real one does not pay for lazy initialisation."""
    for what in ("human", "shape", "pose"):
        for fmt in ("glb", "json"):
            run_sample(humans, glb, SampleJob(what=what, fmt=fmt, seed=0))


# ---- interpolation ------------------------------------------------------------------------

@dataclass(frozen=True)
class InterpolateJob:
    """One POST /v1/interpolate, parsed; `start`/`end` are ("seed", n) or ("latent", [...])."""

    what: str
    start: tuple
    end: tuple
    steps: int
    method: str = "linear"
    fmt: str = "json"
    truncation: float = 1.0
    categories: tuple[str, ...] | None = None
    lod: int = 0  # GLB level of detail


def endpoint_code(humans: HumanModel, end: tuple, domain: str, truncation: float,
                  categories: list[str] | None = None) -> torch.Tensor:
    size = humans.config.shape_latent if domain == "shape" else humans.config.pose_latent
    kind, value = end
    if kind == "latent":
        if len(value) != size:
            raise InvalidLatent(f"A {domain} latent has {size} numbers, got {len(value)}.")
        return torch.tensor(value, dtype=torch.float32, device=humans.device)
    if domain == "shape":
        return humans.shape_codes_from_seeds([value], truncation)[0]
    return humans.pose_codes_from_seeds([value], truncation, categories)[0]


@torch.inference_mode()
def run_interpolate(humans: HumanModel, glb: GlbTemplate, job: InterpolateJob) -> Output:
    categories = None if job.categories is None else list(job.categories)
    domains = {"shape": ["shape"], "pose": ["pose"], "human": ["shape", "pose"]}[job.what]
    codes = {d: interpolate_codes(endpoint_code(humans, job.start, d, job.truncation, categories),
                                  endpoint_code(humans, job.end, d, job.truncation, categories),
                                  job.steps, job.method) for d in domains}
    BATCH_SIZE.observe(job.steps)
    require_finite("interpolated latent", *codes.values())  # slerp of huge codes overflows
    shapes = humans.decode_shapes(codes["shape"]) if "shape" in codes else humans.mean_shape
    poses = humans.decode_poses(codes["pose"]) if "pose" in codes else None
    check_outputs(shapes, poses)
    if poses is None:
        frames = shapes.rest_vertices
    else:
        frames = humans.pose_vertices(shapes, poses)
        require_finite("posed body", frames)
    fmt = FORMATS[job.fmt]
    with encode_timer(job.fmt):
        data = fmt.sequence(humans, glb, Sequence(job.what, job.method, codes, shapes, poses,
                                                  frames, job.lod))
    return fmt.output(data, f"interpolate-{job.what}")
