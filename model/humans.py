"""Humans from a bundle: sample, decode, encode, interpolate and pose. No HTTP here.

Noise is drawn on the CPU from a generator seeded per sample (sample i of a request with seed s
uses seed s + i), so a seed gives the same human alone or in a batch, on any device.

Batch invariance: every network runs on blocks of exactly `ROWS` rows, the shape basis product
on blocks of `BASIS_ROWS` (the last block padded with zeros), so a row's bits never depend on
what else is in the batch. The CPU's BLAS (MKL) picks its kernel by the row count: a row came
out different at batch 1 than at 2-10, and different again from 11 rows up, but a fixed block
shape gives the same bits at every position (tests/test_batching.py checks every batch size
1-64). Blocks of 2 rows keep one body's decode near its unblocked cost (padding rows are
computed for nothing); the timings of each block size are in docs/evaluation.md ("Block
sizes").
"""

import contextlib
from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import torch

from model import conditions, interpenetration, plausibility
from model.bundle import Bundle
from model.conditions import DEFAULT_BODY, BodyRequest
from model.errors import BodyConditionError, CategoryError
from model.measure import BodyMeasure
from model.rig import CANONICAL_JOINTS
from model.rotations import geodesic_deg, matrix_to_quat, quat_to_matrix

Timer = Callable[[str, str], contextlib.AbstractContextManager]
ROWS = 2  # the fixed block shape of every batched product (see the module docstring)
# The shape basis product (a 21 MB matrix) in blocks of 4: its cost is reading the basis, once
# a block (0.96 ms a body alone, 0.29 at batch 64; docs/evaluation.md, "Block sizes").
BASIS_ROWS = 4
# A body's condition draws (the training body whose conditions it takes, and the noise of its
# redraws) come from a stream of its own, apart from the seed's noise stream: (seed, this, attempt).
BODY_STREAM = 0xB0D7
# Bodies measured outside their asked ranges are drawn again, up to this many times.
BODY_REDRAWS = 64


def in_blocks(function: Callable[..., tuple[torch.Tensor, ...]], *inputs: torch.Tensor,
              rows: int = ROWS) -> tuple[torch.Tensor, ...]:
    """`function` over blocks of exactly `rows` rows of `inputs` (the last block padded with
    zeros), its outputs' rows concatenated and cut back to the batch: batch-invariant bits."""
    count = len(inputs[0])
    padded = -(-count // rows) * rows
    if padded != count:
        inputs = tuple(torch.cat([x, x.new_zeros((padded - count, *x.shape[1:]))]) for x in inputs)
    blocks = [function(*(x[start:start + rows] for x in inputs))
              for start in range(0, padded, rows)]
    return tuple(torch.cat(parts)[:count] for parts in zip(*blocks, strict=True))


def no_timer(network: str, op: str) -> contextlib.AbstractContextManager:
    return contextlib.nullcontext()


@dataclass
class Shapes:
    codes: torch.Tensor  # (B, shape_latent)
    rest_vertices: torch.Tensor  # (B, V, 3), metres, Anny axes
    bone_heads: torch.Tensor  # (B, J, 3)
    measurements: dict[str, torch.Tensor]  # height_m, waist_m, mass_kg: (B,)


@dataclass
class Poses:
    codes: torch.Tensor  # (B, pose_latent)
    quats: torch.Tensor  # (B, C, 4) unit quaternions (w, x, y, z), w >= 0


@dataclass
class PoseCategories:
    """The pose categories of a bundle (manifest `pose_categories`): names in label order, the
    upright everyday ones, and clip/frame counts per category and split."""

    names: list[str]
    everyday: list[str]
    counts: dict[str, dict]

    @classmethod
    def from_manifest(cls, manifest: dict) -> "PoseCategories":
        entry = manifest.get("pose_categories") or {}
        return cls(list(entry.get("names", [])), list(entry.get("everyday", [])),
                   dict(entry.get("counts", {})))

    def weights(self, names: list[str]) -> torch.Tensor:
        """Sampling weights of the named categories: their training frames (1 where unknown)."""
        frames = [self.counts.get(n, {}).get("splits", {}).get("train", {}).get("frames", 1)
                  for n in names]
        return torch.tensor([max(f, 1) for f in frames], dtype=torch.float64)


class HumanModel:
    def __init__(self, bundle: Bundle, device: str | torch.device = "cpu", timer: Timer = no_timer):
        self.bundle = bundle
        self.device = torch.device(device)
        self.net = bundle.model.to(self.device).eval()
        self.config = self.net.config
        self.rig = bundle.rig().to(self.device)
        self.faces = bundle.assets["faces"].long().to(self.device)
        self.waist_loop = bundle.assets["waist_loop"].long().to(self.device)
        self.measure = BodyMeasure(self.faces, self.waist_loop)
        self.timer = timer
        self.joints = list(CANONICAL_JOINTS)
        self.head_mean, self.head_basis = self._compose_head_regressor()
        self.categories = PoseCategories.from_manifest(bundle.manifest)
        self.conditional = getattr(self.config, "pose_categories", 0) > 0
        # Pose samples beyond the learned rotation limits or penetrating themselves are drawn
        # again (model/plausibility.py); None for bundles saved without the limits.
        self.plausibility = plausibility.bundle_check(bundle)
        self.pose_redraws = plausibility.REDRAWS
        self.limb_clearing = True  # humans' limbs cleared of their own bodies (clear_of_bodies)
        # The training bodies' conditions that conditioned draws pick from; None for a bundle
        # whose shape prior is unconditioned.
        self.body_conditioned = getattr(self.config, "shape_conditions", 0) > 0
        self.condition_table = self.net.condition_table.cpu() if self.body_conditioned else None
        self._candidates: dict = {}  # per body request: its rows, and ("mean", body): their mean

    def _compose_head_regressor(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The vertex -> bone-head regressor composed with the shape basis, in float64: (J * 3,)
        and (K, J * 3), so that the heads of a decoded body are one small product of its basis
        coefficients. Reading the (J, V) regressor per body cost more than the whole product,
        and this is closer to the exact heads (the regressor's rows have large cancelling
        coefficients, which amplify the float32 rounding of the vertices)."""
        ae = self.net.shape_ae
        regressor = self.bundle.regressor.double()
        basis = ae.basis.double() * ae.coeff_std.double()[:, None]  # (K, V * 3)
        per_vertex = basis.unflatten(1, (-1, 3)).permute(1, 0, 2).flatten(1)  # (V, K * 3)
        heads = (regressor @ per_vertex).unflatten(1, (-1, 3))  # (J, K, 3)
        mean = regressor @ ae.mean.double().unflatten(0, (-1, 3))  # (J, 3)
        return mean.flatten().float(), heads.permute(1, 0, 2).flatten(1).float().contiguous()

    # --- noise and codes -------------------------------------------------------------------

    def noise(self, seeds: list[int], size: int, truncation: float | list[float],
              offset: int = 0) -> torch.Tensor:
        """(B, size) z ~ N(0, I) * truncation (one number, or one per seed), one CPU generator
        per seed."""
        rows = []
        generator = torch.Generator()
        for seed in seeds:
            generator.manual_seed(seed)
            if offset:
                torch.randn(offset, generator=generator)
            rows.append(torch.randn(size, generator=generator))
        scale = torch.as_tensor(truncation, dtype=torch.float32)
        return (torch.stack(rows) * (scale[:, None] if scale.dim() else scale)).to(self.device)

    @torch.no_grad()
    def shape_codes_from_seeds(self, seeds: list[int],
                               truncation: float | list[float] = 1.0) -> torch.Tensor:
        """(B, shape_latent) codes of the seeds' default bodies (adults, no measured range):
        the codes of `sample_shapes(seeds, truncation)`."""
        z = self.noise(seeds, self.config.shape_noise, truncation)
        scales = [truncation] * len(seeds) if isinstance(truncation, int | float) else truncation
        table = self._conditions_of(seeds, [DEFAULT_BODY] * len(seeds), torch.arange(len(seeds)),
                                    0, scales)
        return self._shape_codes(z, table)

    def _shape_codes(self, z: torch.Tensor, table: torch.Tensor | None) -> torch.Tensor:
        with self.timer("shape", "sample"):
            if table is None:
                return in_blocks(lambda z: (self.net.shape_gen(z),), z)[0]
            return in_blocks(lambda z, c: (self.net.sample_shape_codes(z, c),), z,
                             table.to(self.device))[0]

    def body_spans(self) -> dict | None:
        """The range of every body condition over the bundle's bodies (None: unconditioned)."""
        return None if self.condition_table is None else conditions.spans(self.condition_table)

    def candidate_rows(self, body: BodyRequest) -> torch.Tensor:
        """The condition table's rows a draw for `body` picks from (`conditions.reaching_rows`;
        checked: BodyConditionError when none meets it)."""
        if not self.body_conditioned:
            if body.asked:
                raise BodyConditionError(f"this bundle ({self.bundle.bundle_id}) was trained "
                                         "without body conditions, so body cannot be honoured",
                                         condition="body")
            return torch.zeros(0, dtype=torch.long)
        if body not in self._candidates:
            self._candidates[body] = conditions.reaching_rows(self.condition_table, body)
        return self._candidates[body]

    def _conditions_of(self, seeds: list[int], bodies: list[BodyRequest], rows: torch.Tensor,
                       attempt: int, truncation: list[float]) -> torch.Tensor | None:
        """(len(rows), C) raw conditions of those rows' `attempt`-th draws (None:
        unconditioned): a training body that meets the row's request, picked by its stream.
        A truncation below 1 pulls the conditions towards the mean of the bodies that meet the
        request, as it pulls the noise towards 0 (a convex blend: they still meet it)."""
        if not self.body_conditioned:
            return None
        picked = []
        for row in rows.tolist():
            candidates = self.candidate_rows(bodies[row])
            u = np.random.default_rng([seeds[row], BODY_STREAM, attempt]).random()
            values = self.condition_table[candidates[min(int(u * len(candidates)),
                                                         len(candidates) - 1)]]
            if truncation[row] < 1.0:
                mean = self._candidate_mean(bodies[row])
                values = mean + truncation[row] * (values - mean)
            picked.append(values)
        return torch.stack(picked)

    def _candidate_mean(self, body: BodyRequest) -> torch.Tensor:
        key = ("mean", body)
        if key not in self._candidates:
            self._candidates[key] = self.condition_table[self.candidate_rows(body)].mean(0)
        return self._candidates[key]

    def _body_noise(self, seeds: list[int], rows: torch.Tensor, attempt: int,
                    scales: list[float]) -> torch.Tensor:
        """Shape noise of the rows' `attempt`-th redraws (attempt >= 1), from the body streams."""
        noise = []
        for row in rows.tolist():
            rng = np.random.default_rng([seeds[row], BODY_STREAM, attempt])
            rng.random()  # the condition pick
            noise.append(torch.from_numpy(rng.standard_normal(self.config.shape_noise)).float()
                         * scales[row])
        return torch.stack(noise).to(self.device)

    @torch.no_grad()
    def sample_shapes(self, seeds: list[int], truncation: float | list[float] = 1.0,
                      bodies: list[BodyRequest | None] | None = None) -> Shapes:
        """Decoded shapes of the seeds, each meeting its body request (`bodies`, one per seed;
        None: the default adult draw). A body measured outside its asked ranges is drawn again
        from its own stream, up to BODY_REDRAWS times; BodyConditionError when no body of the
        bundle meets a request, or when the redraws run out."""
        bodies = [body or DEFAULT_BODY for body in (bodies or [None] * len(seeds))]
        for body in dict.fromkeys(bodies):
            self.candidate_rows(body)  # refuses what the bundle cannot meet, before any work
        z = self.noise(seeds, self.config.shape_noise, truncation)
        scales = [truncation] * len(seeds) if isinstance(truncation, int | float) else truncation

        def draw(rows: torch.Tensor, attempt: int) -> tuple[torch.Tensor, ...]:
            noise = z[rows] if attempt == 0 else self._body_noise(seeds, rows, attempt, scales)
            codes = self._shape_codes(noise, self._conditions_of(seeds, bodies, rows, attempt,
                                                                 scales))
            shapes = self.decode_shapes(codes)
            measured = shapes.measurements
            return (codes, shapes.rest_vertices, shapes.bone_heads, measured["height_m"],
                    measured["waist_m"], measured["mass_kg"], rows.clone())

        low, high = conditions.measured_bounds(bodies)

        def unmet(samples: tuple[torch.Tensor, ...]) -> torch.Tensor:
            height, waist, mass, rows = samples[3:]
            values = conditions.measured_values(height, mass, waist)
            return ((values < low[rows]) | (values > high[rows])).any(1)

        if not any(body.measured for body in bodies):
            samples = draw(torch.arange(len(seeds)), 0)
        else:
            samples = plausibility.redraw_implausible(draw, unmet, len(seeds), BODY_REDRAWS)
            failing = unmet(samples).nonzero()[:, 0]
            if len(failing):
                body = bodies[int(failing[0])]
                raise BodyConditionError(
                    f"no body met {body.measured} in {BODY_REDRAWS + 1} draws: the bundle's "
                    "bodies rarely measure so; widen the range", condition="combination")
        codes, vertices, heads, height, waist, mass, _ = samples
        return Shapes(codes, vertices, heads, {"height_m": height, "waist_m": waist,
                                               "mass_kg": mass})

    def resolve_categories(self, names: list[str] | None) -> list[str] | None:
        """The categories a request draws poses from: the named ones (checked), or the everyday
        ones when none are named; None for a bundle without categories (asked for none)."""
        if not self.conditional:
            if names:
                raise CategoryError(f"this bundle ({self.bundle.bundle_id}) was trained without "
                                    "pose categories, so pose_category cannot be honoured")
            return None
        known = self.categories.names
        if not names:
            return list(self.categories.everyday or known)
        unknown = [n for n in names if n not in known]
        if unknown:
            raise CategoryError(f"unknown pose categor{'y' if len(unknown) == 1 else 'ies'} "
                                f"{', '.join(map(repr, unknown))}; this bundle has "
                                f"{', '.join(known)}")
        return list(dict.fromkeys(names))

    def category_labels(self, seeds: list[int], names: list[str]) -> list[str]:
        """One category per seed: the only one, or drawn from the seed's own stream after its
        shape and pose noise, in proportion to the categories' training frames."""
        if len(names) == 1:
            return names * len(seeds)
        cumulative = torch.cumsum(self.categories.weights(names), 0)
        cumulative = cumulative / cumulative[-1]
        labels = []
        for seed in seeds:
            u = torch.rand(1, generator=self._after_noise(seed), dtype=torch.float64)
            labels.append(names[int(torch.searchsorted(cumulative, u).clamp(max=len(names) - 1))])
        return labels

    @torch.no_grad()
    def pose_codes_from_seeds(self, seeds: list[int], truncation: float | list[float] = 1.0,
                              categories: list[str] | None = None,
                              per_seed: list[list[str] | None] | None = None) -> torch.Tensor:
        """(B, pose_latent) codes. `categories`: the pose categories to draw from (a
        conditional bundle; the everyday ones when None), or `per_seed` such lists (a batch of
        several requests); see `category_labels`. A pose that fails the bundle's plausibility
        check is drawn again from its seed's stream (`redraw_noise`), up to `pose_redraws`
        times."""
        return self._draw_poses(seeds, truncation, categories, per_seed)[0]

    @torch.no_grad()
    def sample_poses(self, seeds: list[int], truncation: float | list[float] = 1.0,
                     categories: list[str] | None = None,
                     per_seed: list[list[str] | None] | None = None) -> Poses:
        """`decode_poses(pose_codes_from_seeds(...))` with the same bits, without decoding
        the poses a second time: the plausibility check has decoded them already."""
        codes, rotations = self._draw_poses(seeds, truncation, categories, per_seed)
        return Poses(codes, matrix_to_quat(rotations))

    def _draw_poses(self, seeds, truncation, categories, per_seed
                    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, pose_latent) codes and their (B, C, 3, 3) decoded rotations (see
        `pose_codes_from_seeds`)."""
        # The pose noise follows the shape noise in each seed's stream.
        z = self.noise(seeds, self.config.pose_noise, truncation, offset=self.config.shape_noise)
        per_seed = per_seed if per_seed is not None else [categories] * len(seeds)
        labels = self._pose_labels(seeds, per_seed)
        scales = [truncation] * len(seeds) if isinstance(truncation, int | float) else truncation

        def draw(rows: torch.Tensor, attempt: int) -> tuple[torch.Tensor, torch.Tensor]:
            picked = rows.tolist()
            noise = z[rows] if attempt == 0 else self.redraw_noise(
                [seeds[r] for r in picked], attempt, [scales[r] for r in picked])
            if labels is None:
                codes = in_blocks(lambda z: (self.net.pose_gen(z),), noise)[0]
            else:
                codes = in_blocks(lambda z, labels: (self.net.pose_gen(z, labels),), noise,
                                  labels[rows])[0]
            return codes, in_blocks(lambda c: (self.net.pose_ae.decode(c),), codes)[0]

        def implausible(samples: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
            return self.plausibility.implausible(samples[1])  # pose by pose: no blocks

        with self.timer("pose", "sample"):
            if self.plausibility is None or self.pose_redraws == 0:
                return draw(torch.arange(len(seeds)), 0)
            return plausibility.redraw_implausible(draw, implausible, len(seeds),
                                                   self.pose_redraws)

    @cached_property
    def limb_layout(self) -> interpenetration.PartLayout:
        """Which template vertices make up the torso, thighs and limbs (`clear_of_bodies`)."""
        return interpenetration.PartLayout.from_rig(self.rig.to("cpu"))

    @cached_property
    def canonical_parents(self) -> list[int]:
        return self.rig.canonical_tree()[0]

    @torch.no_grad()
    def clear_of_bodies(self, shapes: Shapes, poses: Poses) -> tuple[Poses, torch.Tensor]:
        """Pose b put on body b, each arm or leg that sinks into that body's torso or thighs
        turned outward at its shoulder or hip until it clears, inside the learned limits
        (`model.interpenetration.clear_limbs`); the poses of the other rows keep their bits.
        Returns the poses (their codes as drawn) and the (B, 4) turns in degrees (left arm,
        left leg, right arm, right leg). Bundles saved without learned limits, and
        `limb_clearing` off: as drawn."""
        turns = torch.zeros(len(poses.quats), len(interpenetration.LIMB_JOINTS))
        if self.plausibility is None or not self.limb_clearing:
            return poses, turns
        check, parents = self.plausibility, self.canonical_parents
        heads = shapes.bone_heads[:, self.rig.canonical_bones].cpu()
        profiles = interpenetration.body_profiles(self.limb_layout, heads,
                                                  shapes.rest_vertices.cpu(), parents)
        limits = np.stack([check.low.double().numpy(), check.high.double().numpy()])
        rotations = quat_to_matrix(poses.quats.cpu().double()).numpy()
        cleared, degrees = interpenetration.clear_limbs(rotations, self.limb_layout, profiles,
                                                        parents, limits)
        quats = poses.quats.clone()
        rows, limbs = np.nonzero(degrees)  # only the turned joints change
        if len(rows):
            joints = np.array([self.joints.index(j) for j in interpenetration.LIMB_JOINTS])[limbs]
            quats[rows, joints] = matrix_to_quat(torch.from_numpy(cleared[rows, joints])).to(quats)
        return Poses(poses.codes, quats), torch.from_numpy(degrees).float()

    def _pose_labels(self, seeds: list[int], per_seed: list[list[str] | None]
                     ) -> torch.Tensor | None:
        """(B,) the category label of each seed's pose (None for a bundle without
        categories), each drawn from its own seed's list of categories."""
        keys = [None if names is None else tuple(names) for names in per_seed]
        resolved = {key: self.resolve_categories(None if key is None else list(key))
                    for key in dict.fromkeys(keys)}  # refuses categories the bundle lacks
        if not self.conditional:
            return None
        labels = [0] * len(seeds)
        for key, names in resolved.items():  # one draw per seed, grouped by category list
            rows = [i for i, k in enumerate(keys) if k == key]
            drawn = self.category_labels([seeds[i] for i in rows], names)
            for i, label in zip(rows, drawn, strict=True):
                labels[i] = self.categories.names.index(label)
        return torch.tensor(labels, device=self.device)

    def _after_noise(self, seed: int) -> torch.Generator:
        """The seed's stream past its shape and pose noise, where its category draw and then
        its pose redraws come from."""
        generator = torch.Generator().manual_seed(seed)
        torch.randn(self.config.shape_noise + self.config.pose_noise, generator=generator)
        return generator

    def redraw_noise(self, seeds: list[int], attempt: int, truncation: list[float]) -> torch.Tensor:
        """(B, pose_noise) noise of a pose's `attempt`-th redraw: its seed's stream goes on past
        the shape noise, the first pose noise and the category draw."""
        rows = []
        for seed in seeds:
            generator = self._after_noise(seed)
            torch.rand(1, generator=generator, dtype=torch.float64)  # the category draw
            for _ in range(attempt):
                row = torch.randn(self.config.pose_noise, generator=generator)
            rows.append(row)
        scale = torch.tensor(truncation, dtype=torch.float32)[:, None]
        return (torch.stack(rows) * scale).to(self.device)

    # --- decoding --------------------------------------------------------------------------

    @torch.no_grad()
    def decode_shapes(self, codes: torch.Tensor) -> Shapes:
        codes = codes.to(self.device, torch.float32)

        def decode(codes):
            coefficients = self.net.shape_ae.decoder(codes)
            heads = torch.addmm(self.head_mean, coefficients, self.head_basis)
            return coefficients, heads.unflatten(1, (-1, 3))

        with self.timer("shape", "decode"):
            coefficients, heads = in_blocks(decode, codes)
            [vertices] = in_blocks(lambda c: (self.net.shape_ae.unproject(c),), coefficients,
                                   rows=BASIS_ROWS)
        # Measurements reduce each body on its own (row-invariant without blocks), and
        # the volume is the dearest part of a decode: padding rows would multiply it.
        return Shapes(codes, vertices, heads, self.measure(vertices))

    @torch.no_grad()
    def decode_poses(self, codes: torch.Tensor) -> Poses:
        codes = codes.to(self.device, torch.float32)
        with self.timer("pose", "decode"):
            [quats] = in_blocks(lambda c: (matrix_to_quat(self.net.pose_ae.decode(c)),), codes)
        return Poses(codes, quats)

    @cached_property
    def mean_shape(self) -> Shapes:
        """The mean training body (the centre of the shape basis), as a batch of one; built
        once, as pose samples and interpolations are shown on it."""
        vertices = self.net.shape_ae.mean.unflatten(0, (-1, 3))[None]
        with torch.no_grad():
            code = self.net.shape_ae.encode(vertices)
        heads = self.bundle.regress_bone_heads(vertices)
        return Shapes(code, vertices, heads, self.measure(vertices))

    @torch.no_grad()
    def pose_vertices(self, shapes: Shapes, poses: Poses) -> torch.Tensor:
        """(B, V, 3) posed bodies standing on z = 0 (linear blend skinning)."""
        rest, heads = shapes.rest_vertices, shapes.bone_heads
        if len(rest) == 1 and len(poses.quats) > 1:
            rest = rest.expand(len(poses.quats), -1, -1)
            heads = heads.expand(len(poses.quats), -1, -1)
        with self.timer("shape", "skin"):
            return self.rig.skin(rest, heads, poses.quats)

    # --- encoding (reconstruction) -----------------------------------------------------------

    @torch.no_grad()
    def reconstruct_shapes(self, vertices: torch.Tensor) -> tuple[Shapes, dict[str, torch.Tensor]]:
        """Encode and decode (B, V, 3) rest bodies; per-body vertex errors in mm."""
        vertices = vertices.to(self.device, torch.float32)
        with self.timer("shape", "encode"):
            codes = self.net.shape_ae.encode(vertices)
        shapes = self.decode_shapes(codes)
        error_mm = (shapes.rest_vertices - vertices).norm(dim=-1) * 1000.0
        return shapes, {"mean_mm": error_mm.mean(-1), "max_mm": error_mm.amax(-1)}

    @torch.no_grad()
    def phenotypes(self, shapes: Shapes) -> list[dict]:
        """Each body's estimated phenotype, the inverse of the body conditions: height, mass
        and BMI measured, and for a conditioned bundle the sex blend (0 male, 1 female), the
        sex it reads as and the age in years estimated from the code."""
        height = shapes.measurements["height_m"].double().cpu()
        mass = shapes.measurements["mass_kg"].double().cpu()
        rows = [{"height_m": round(float(h), 4), "mass_kg": round(float(m), 3),
                 "bmi": round(float(m / h**2), 3)} for h, m in zip(height, mass, strict=True)]
        estimate = self.net.estimate_phenotype(shapes.codes.to(self.device))
        if estimate is not None:
            for row, (blend, age) in zip(rows, estimate.double().cpu().tolist(), strict=True):
                row.update(sex_blend=round(blend, 4), sex="female" if blend > 0.5 else "male",
                           age_years=round(age, 2))
        return rows

    @torch.no_grad()
    def reconstruct_poses(self, quats: torch.Tensor) -> tuple[Poses, torch.Tensor]:
        """Encode and decode (B, C, 4) poses; per-joint geodesic errors (B, C) in degrees."""
        rotations = quat_to_matrix(quats.to(self.device, torch.float32))
        with self.timer("pose", "encode"):
            codes = self.net.pose_ae.encode(rotations)
        poses = self.decode_poses(codes)
        return poses, geodesic_deg(quat_to_matrix(poses.quats), rotations)


def interpolate_codes(start: torch.Tensor, end: torch.Tensor, steps: int,
                      method: str = "linear") -> torch.Tensor:
    """(steps, L) codes from `start` to `end` (both included). `slerp` turns the direction along
    the great circle and moves the norm linearly, which keeps codes off the low-density centre."""
    t = torch.linspace(0.0, 1.0, steps, dtype=start.dtype, device=start.device)[:, None]
    if method == "linear":
        return start + t * (end - start)
    if method != "slerp":
        raise ValueError(f"method must be 'linear' or 'slerp', got {method!r}")
    n0, n1 = start.norm(), end.norm()
    if n0 < 1e-8 or n1 < 1e-8:
        return start + t * (end - start)
    u0, u1 = start / n0, end / n1
    omega = torch.arccos((u0 @ u1).clamp(-1.0, 1.0))
    if omega < 1e-6:
        direction = u0 + t * (u1 - u0)
    else:
        direction = (torch.sin((1 - t) * omega) * u0 + torch.sin(t * omega) * u1) / torch.sin(omega)
    result = direction * (n0 + t * (n1 - n0))
    result[0], result[-1] = start, end  # exact end points
    return result
