"""Fitting the bundle's shape code, and the pose, to any human surface. No HTTP here.

A mesh from another tool or a scan shares neither the template's topology nor its vertex order,
so its code cannot come from the encoder: it is found by optimisation instead. The model is the
decoded body (shape code -> PCA coefficients -> vertices, bone heads), skinned with a decoded
pose (pose code -> joint rotations, each turned a little further by its own rotation vector),
turned about the vertical by a heading and moved by a translation. The loss is a symmetric
point-to-plane distance between the model's vertices and points sampled on the mesh (nearest
neighbours from k-d trees, plus a little point-to-point), with priors on the shape and pose
codes (against the codes the generators draw) and on the turns. Each round fixes the
correspondences and takes Levenberg-Marquardt steps on all the parameters at once (analytic
Jacobian of the pose, normal equations summed per model point). It runs coarse to fine (120,
250, 800 and 2,500 template vertices) within a CPU-time bound, from the best few of 65 typical
poses x 8 headings, the two whose bodies lie nearest the mesh's samples refined through the
first stage before one is kept, with a search that swaps each limb for the candidates' (before
and after that stage), and is measured on all vertices (bench/fit.py: docs/evaluation.md).

Axes and units are found from the body before fitting (model/placement.py, re-exported here); a
surface that no human fits (a sphere, a cube) is a FitError with a hint. The surface measurements
and targets are model/surface.py's.
"""

import copy
import math
import time
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import torch
from scipy.spatial import cKDTree

from model.errors import FitError
from model.geometry import vertex_normals
from model.humans import HumanModel
from model.placement import Placement, detect_placement, to_anny_axes
from model.rig import blend, canonical_transforms
from model.rotations import (
    axis_angle_to_matrix,
    heading_matrices,
    matrix_to_axis_angle,
    matrix_to_quat,
    right_jacobian,
    sixd_to_matrix,
)
from model.surface import (
    FaceRing,
    KnownTarget,
    Target,
    _Pairs,
    sample_surface,
    spread_subset,
    surface_distances,
)

__all__ = ["FitError", "FitResult", "Fitter", "Placement", "cpu_clock", "detect_placement",
           "to_anny_axes"]


# Limbs whose rotations are swapped for the candidate poses' after the starts (an arm stuck
# across the chest is a local minimum no gradient leaves).
LIMBS = (("upperarm01.L", "lowerarm01.L", "wrist.L"), ("upperarm01.R", "lowerarm01.R", "wrist.R"),
         ("upperleg01.L", "lowerleg01.L", "foot.L"), ("upperleg01.R", "lowerleg01.R", "foot.R"))


NOT_HUMAN_MM = 25.0  # a fit whose mean surface distance is above this is no human: rest bodies


# fit within 3 mm, posed ones (bench/fit.py) within 10 mm; boxes of 0.5 x 0.4 x 1.7, 0.6 x 0.3 x 1.8
# and 0.4 x 0.4 x 1.5 m fit at 46, 42 and 37 mm, a 0.2 m x 1.7 m cylinder at 37
NOT_HUMAN_CODE = 4.0  # nor one whose shape code is this many standard deviations out (RMS)


def cpu_clock() -> float:
    """The fit's clock: CPU seconds of the calling thread, so that the bound means the same
    work on a busy machine (on 2 cores shared by 8 jobs, 2 s of wall time was 0.5 s of CPU
    and left the fit at its coarse stages). It does not count torch's intra-op threads: the
    service runs one (DSPP_TORCH_THREADS=1)."""
    return time.thread_time()


@dataclass
class FitResult:
    shape_code: torch.Tensor  # (1, shape_latent)
    pose_code: torch.Tensor | None  # (1, pose_latent), None when fitted in the rest pose
    quats: torch.Tensor | None  # (1, C, 4) canonical-joint rotations, None for the rest pose
    heading_deg: float  # rotation about +Z taking the model's facing (-Y) to the body's
    translation: np.ndarray  # (3,) metres
    posed_vertices: torch.Tensor  # (1, V, 3) the fitted body where the mesh is
    mean_mm: float  # symmetric surface distance, mean over both directions' points
    p95_mm: float
    seconds: float  # CPU time of the fitting thread
    wall_seconds: float
    rounds: int  # correspondence rounds run
    timed_out: bool


class Fitter:
    """Fits one bundle's bodies to surfaces. Built once per model (vertex subsets, the
    collapsed rig, code statistics and pose candidates), then `fit` per mesh. It runs on the
    CPU: the k-d trees are there, and at a few thousand points per step a GPU would wait on
    the transfers."""

    LEVELS = (120, 250, 800, 2500, None)  # template vertices per stage; None: all of them
    CANDIDATE_POSES = 64  # generator poses tried as starting points, besides the rest pose
    HEADINGS = 8  # starting headings, 45 degrees apart
    KEEP = 5  # starts refined (bench/fit.py, 9 posed cases: 3 starts of 3 rounds, worst 12.8 mm
    # and 9.8 degrees; 5 of 2, 8.2 mm and 4.1 degrees, in the same CPU time)

    def __init__(self, humans: HumanModel, seed: int = 0):
        self.humans = humans
        net, config = humans.net, humans.config
        ae = net.shape_ae
        self.shape_decoder = _frozen_copy(ae.decoder)
        self.pose_decoder = _frozen_copy(net.pose_ae.decoder)
        joints = list(humans.joints)
        self.limbs = [[joints.index(name) for name in limb] for limb in LIMBS]
        self.limb_free = list(range(len(joints)))  # joints with a free turn
        self.mean = ae.mean.detach().cpu().unflatten(0, (-1, 3))  # (V, 3)
        self.basis = (ae.basis * ae.coeff_std[:, None]).detach().cpu().unflatten(1, (-1, 3))
        self.faces = humans.faces.cpu().numpy()
        self.ring = FaceRing(self.faces, config.vertex_count)
        self._level_bases: dict = {}
        self._collapse_rig(humans)
        generator = torch.Generator().manual_seed(seed)
        with torch.no_grad():
            z = torch.randn(1024, config.shape_noise, generator=generator).to(humans.device)
            # adults' codes: with every age's, the wider prior left an adult whose elbow was
            # cut away at 19 mm (tests/test_fit.py, held-out seed 30000)
            shape_codes = net.sample_shape_codes(z, generator=generator).cpu()
            z = torch.randn(1024, config.pose_noise, generator=generator).to(humans.device)
            # a conditioned pose generator: codes of every category alike
            labels = (torch.randint(config.pose_categories, (1024,), generator=generator)
                      .to(humans.device) if config.pose_categories else None)
            pose_codes = net.pose_gen(z, labels).cpu()
            identity = torch.eye(3, device=humans.device).expand(1, config.joint_count, 3, 3)
            rest_code = net.pose_ae.encode(identity).cpu()
        self.shape_mean, self.shape_std = shape_codes.mean(0), shape_codes.std(0)
        self.pose_mean, self.pose_std = pose_codes.mean(0), pose_codes.std(0)
        # Starting poses: the rest pose, then generator poses spread over the pose space
        # (farthest-point order on the codes).
        picked = _cluster_medoids(pose_codes.numpy(), self.CANDIDATE_POSES, seed)
        self.candidate_codes = torch.cat([rest_code, pose_codes[picked]])
        with torch.no_grad():
            self.candidate_rotations = self.rotations(self.candidate_codes)
            self.candidate_rotations[0] = torch.eye(3)
        # Gathered now, not in the first fit: it cost that fit 0.7 s of its 2 s bound.
        # Likewise the first torch optimizer, which imports torch._dynamo (torch 2.13: 3.7 s
        # of this thread's CPU, which left the first posed fit at 5 s of a 2 s bound).
        torch.optim.LBFGS([torch.zeros(1, requires_grad=True)])
        for index in self.subsets:
            self.level_basis(index)

    def _collapse_rig(self, humans: HumanModel) -> None:
        """Only the canonical joints rotate, so every other bone moves with its nearest
        canonical ancestor-or-self: skinning needs C transforms, not J (20 against 104)."""
        rig = humans.rig
        self.canonical_parent = rig.canonical_parent
        self.weights = rig.canonical_weights.detach().cpu()  # (V, C)
        bones = rig.canonical_bones.cpu()
        self.head_mean = humans.head_mean.detach().cpu().unflatten(0, (-1, 3))[bones]  # (C, 3)
        head_basis = humans.head_basis.detach().cpu().unflatten(1, (-1, 3))
        self.head_basis = head_basis[:, bones].flatten(1)  # (K, C * 3)

    def to_rest_frame(self, vertices: np.ndarray) -> np.ndarray:
        """(V, 3) template-ordered rest vertices moved into the bundle's rest frame.

        A file places a body anywhere (the service's own shape GLBs stand it on the ground),
        but the encoder reads absolute positions, and the rest frame is no fixed point of the
        body (no bone head is: the feet vary by 28 mm in height between bodies, the lowest
        point by 27 mm). The bodies the bundle knows lie in its PCA span, a shifted body does
        not: the shift is the one that leaves the least outside the span, a 3 x 3 least-squares
        problem (exact for a decoded body: within 0.01 mm; the earlier search of the
        auto-encoder's reconstruction landed 15-60 mm off, as that reconstruction is better
        a little off the true frame). A body the shift would bring closer to the span by less
        than KEEP_FRAME_MM (RMS) stays where it is.
        """
        points = torch.from_numpy(np.asarray(vertices, dtype=np.float64))
        basis = self.orthonormal_basis  # (K, V * 3), float64
        mean = self.mean.double()

        def outside(x: torch.Tensor) -> torch.Tensor:  # (..., V * 3) -> the part off the span
            return x - (x @ basis.T) @ basis

        offset = outside((points - mean).flatten())  # (V * 3,)
        axes = outside(torch.eye(3, dtype=torch.float64).repeat(1, len(points)))  # (3, V * 3)
        shift = torch.linalg.lstsq(axes.T, offset[:, None]).solution[:, 0]
        kept = offset.pow(2).mean().sqrt() * 1000.0
        moved = (offset - shift @ axes).pow(2).mean().sqrt() * 1000.0
        if kept - moved < self.KEEP_FRAME_MM:
            return np.asarray(vertices, dtype=np.float32)
        return (points - shift).numpy().astype(np.float32)

    KEEP_FRAME_MM = 0.1

    @cached_property
    def orthonormal_basis(self) -> torch.Tensor:
        """(K, V * 3) the shape basis (orthonormal rows, the bundle's PCA), float64."""
        return self.humans.net.shape_ae.basis.detach().cpu().double()

    @cached_property
    def subsets(self) -> list[torch.Tensor | None]:
        """Template vertex subsets per level, spread evenly over the mean body."""
        mean = self.mean.numpy()
        return [None if n is None else torch.from_numpy(spread_subset(mean, n))
                for n in self.LEVELS]

    # --- the model ---------------------------------------------------------------------------

    def rest(self, coefficients: torch.Tensor, index: torch.Tensor | None):
        """(B, K) whitened basis coefficients -> (B, P, 3) rest vertices of a subset and
        (B, C, 3) canonical bone heads."""
        basis, mean = self.level_basis(index)
        points = (coefficients @ basis).unflatten(1, (-1, 3)) + mean
        heads = (coefficients @ self.head_basis).unflatten(1, (-1, 3)) + self.head_mean
        return points, heads

    def level_basis(self, index: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        """(K, P * 3) basis and (P, 3) mean of a subset, gathered once per level (gathering
        them per step was the largest cost of a fit)."""
        key = None if index is None else len(index)
        if key not in self._level_bases:
            basis = self.basis if index is None else self.basis[:, index]
            mean = self.mean if index is None else self.mean[index]
            self._level_bases[key] = (basis.flatten(1).contiguous(), mean.contiguous())
        return self._level_bases[key]

    def rotations(self, pose_code: torch.Tensor) -> torch.Tensor:
        """(B, L) pose codes -> (B, C, 3, 3) joint rotations."""
        return sixd_to_matrix(self.pose_decoder(pose_code).unflatten(1, (-1, 6)))

    def bone_transforms(self, heads: torch.Tensor, rotations: torch.Tensor):
        """World rotations (B, C, 3, 3) and shifts (B, C, 3) of the canonical joints
        (`model.rig.canonical_transforms`)."""
        return canonical_transforms(heads, rotations, self.canonical_parent)

    def skin(self, points, heads, rotations, index):
        """Linear blend skinning with the collapsed rig: (B, P, 3) posed points."""
        world_rot, shift = self.bone_transforms(heads, rotations)
        weights = self.weights if index is None else self.weights[index]
        return blend(weights, world_rot, shift, points)

    # --- fitting -----------------------------------------------------------------------------

    def fit(self, vertices: np.ndarray, faces: np.ndarray, pose: bool | None = None,
            seconds: float = 2.0, samples: int = 4000, seed: int = 0,
            template_order: bool = False) -> FitResult:
        """Fit to a surface in Anny axes and metres. `pose`: True fits the pose, False keeps
        the rest pose, None fits it unless the rest pose is the best start.
        `template_order`: the vertices are the template's, in its order, but posed (a skinned
        file): each vertex is its own correspondence."""
        start, wall = cpu_clock(), time.perf_counter()
        deadline = start + 0.82 * seconds  # the rest goes to measuring the result
        vertices = np.asarray(vertices, dtype=np.float64)
        faces = np.asarray(faces, dtype=np.int64)
        prior_scale = 1.0
        if template_order:
            # known correspondences pin the surface: the priors only need to hold the
            # twists (3 posed bodies: 6.4-8.8 mm and 2.3-3.5 degrees with the surface
            # priors, 0.7-0.9 mm and 0.2 degrees with a tenth of them)
            prior_scale = self.KNOWN_PRIOR
            points = vertices
            normals = vertex_normals(vertices, self.faces)
            target = KnownTarget(torch.from_numpy(points).float(),
                                 torch.from_numpy(np.asarray(normals)).float(), self.subsets[0],
                                 self.subsets[1], self.subsets[self.COVER_LEVEL])
        else:
            points, normals = sample_surface(vertices, faces, samples, seed)
            target = Target(torch.from_numpy(points).float(), torch.from_numpy(normals).float())

        # Each stage gets its share of the time left, so that on a slow or busy machine the
        # fine stages still run (cut short, the coarse ones cost the most accuracy: with
        # the stages run in turn, a 2 s bound on a loaded machine left 17.7 mm where 6 s gave
        # 4.3 mm).
        begin = cpu_clock()
        shares = np.cumsum((self.START_SHARE,) + self.SHARES)
        stage_ends = [begin + share * (deadline - begin) for share in shares]
        rounds = 0
        starts = self._starts(target, pose, self.KEEP)
        level, count, trim, prior = self.START
        for i, state in enumerate(starts):
            # Every start gets its round, late or not: which one wins must not depend on
            # how busy the machine is.
            end = max(begin + (i + 1) / len(starts) * (stage_ends[0] - begin), cpu_clock())
            rounds += self._rounds(state, target, level, count, trim, prior * prior_scale,
                                   end + 1e-3)
        finalists = sorted(starts, key=lambda s: self._selection_cost(s, target))
        finalists = finalists[: self.FINALISTS]
        for state in finalists:
            self._limb_search(state, target)
        rounds += self._finalists_stage(finalists, target, self.SCHEDULE[0], prior_scale,
                                        stage_ends[1])
        state = min(finalists, key=lambda s: self._selection_cost(s, target))
        # and again on the one chosen, its shape and place now nearer (body 20003 noisy+cut,
        # left hand cut away, right forearm twisted: 9.6 mm and 6.8 degrees -> 7.1 and 1.7)
        self._limb_search(state, target)
        for (level, count, trim, prior), end in zip(self.SCHEDULE[1:], stage_ends[2:],
                                                    strict=True):
            rounds += self._rounds(state, target, level, count, trim, prior * prior_scale, end)
        timed_out = rounds < (len(starts) * self.START[1] + len(finalists) * self.SCHEDULE[0][1]
                              + sum(s[1] for s in self.SCHEDULE[1:]))
        code, pose_code, heading, translation = self._unpack(state["x"], state["posed"])
        code = code[None].clone()
        with torch.no_grad():
            posed = self._points(state["x"], state["posed"], None)
        posed_np = posed.numpy().astype(np.float64)
        spread = self.subsets[3].numpy()
        scan = FaceRing(faces, len(vertices))
        fitted = posed_np[spread]
        # the fitted body where the mesh has a hole is no error of the fit
        there = surface_distances(fitted, vertices, scan)[~scan.over_holes(fitted, vertices)]
        back = surface_distances(points, posed_np, self.ring)
        both = np.concatenate([there, back]) * 1000.0
        typical = float((((code[0] - self.shape_mean) / self.shape_std) ** 2).mean().sqrt())
        if typical > NOT_HUMAN_CODE:
            raise FitError("not_a_human", (
                f"No human body fits this mesh: the closest shape lies {typical:.1f} standard "
                "deviations from the bodies the model knows. Is it a human body, with its up "
                "axis and unit right?"))
        if both.mean() > NOT_HUMAN_MM:
            raise FitError("not_a_human", (
                f"No human body fits this mesh: the closest fit lies {both.mean():.0f} mm from "
                f"its surface on average (bodies fit within {NOT_HUMAN_MM:.0f} mm). Is it a "
                "human body, with its up axis and unit right?"))
        quats = None
        if pose_code is not None:
            rotations = self.pose_rotations(pose_code[None])
            quats = matrix_to_quat(rotations)
            pose_code = self._pose_code_of(rotations, pose_code[: self.pose_mean.numel()])
        return FitResult(code, pose_code, quats, math.degrees(float(heading)) % 360.0,
                         translation.numpy().astype(np.float64), posed[None],
                         float(both.mean()), float(np.percentile(both, 95)),
                         cpu_clock() - start, time.perf_counter() - wall, rounds, timed_out)

    # (level, rounds, trim distance in m, prior scale) per stage; the starts run START each.
    # The prior loosens as the fit settles (9 posed cases at 6 s: 5.8 mm and 2.4 degrees
    # against 8.5 and 4.2 with it at 1.0 throughout); how each value was chosen:
    # docs/evaluation.md, "Tuning the schedule".
    START = (0, 2, 0.25, 4.0)
    SCHEDULE = ((1, 4, 0.12, 2.0), (2, 10, 0.06, 1.0), (3, 10, 0.03, 0.3))
    START_SHARE = 0.3  # of the time bound for the starts
    SHARES = (0.15, 0.2, 0.35)  # per stage
    SHAPE_PRIOR = 1e-3  # metres of residual that one standard deviation of a shape code costs
    POSE_PRIOR = 1e-3  # the same for the pose code
    JOINT_PRIOR = 3e-2  # metres of residual that a joint's turn off its decoding costs per radian
    POINT_WEIGHT = 0.1  # point-to-point beside point-to-plane (squared residual's share)
    LM_STEPS = 2  # Levenberg-Marquardt steps per correspondence round
    KNOWN_PRIOR = 0.1  # the priors' scale when the correspondences are known
    BACK_RATIO = 2.0  # mesh samples per model point in the mesh -> model direction

    def _unpack(self, x: torch.Tensor, posed: bool):
        """Flat parameters (..., N) -> shape codes (..., L), pose parameters (..., M + 3C) or
        None, headings (...,), translations (..., 3). The pose parameters are a pose code
        and a rotation vector per joint that turns its decoded rotation further."""
        n = self.shape_mean.numel()
        m = self.pose_mean.numel() + 3 * len(self.limb_free) if posed else 0
        return (x[..., :n], (x[..., n:n + m] if posed else None), x[..., n + m],
                x[..., n + m + 1:n + m + 4])

    # The starts are told apart at 2,500 vertices by how far the mesh's samples lie from the
    # model (bench/fit.py --pose-seeds 30000: body 30000 had one right start of five, which the
    # both-ways chamfer at 120 vertices ranked fourth in one mesh of three, this first in all).
    COVER_LEVEL = 3
    # The best starts that take the limb search and the first stage before one is chosen:
    # then the cover cost tells the right start from the wrong (bench/fit.py --pose-seeds 40000
    # --seconds 6: body 40001 in shuffled and noisy+cut took a start that ends 15-18 degrees
    # off, ranked first before the search; body 40002 in noisy+cut one that ends 10 degrees
    # off, ranked first after the search, 15.1 against 12.8 mm after the stage).
    FINALISTS = 2

    def _finalists_stage(self, finalists, target, stage, prior_scale, deadline) -> int:
        """The first stage for every finalist, a round each in turn, so that all have had as
        many when the bound stops them (the first round, late or not)."""
        level, count, trim, prior = stage
        done = 0
        for i in range(count):
            if i and cpu_clock() > deadline:
                break
            for state in finalists:
                done += self._rounds(state, target, level, 1, trim, prior * prior_scale, math.inf)
        return done

    def _selection_cost(self, state: dict, target: "Target") -> float:
        """How far the mesh's samples lie from the state's body at COVER_LEVEL (m)."""
        with torch.no_grad():
            placed = self._points(state["x"], state["posed"], self.subsets[self.COVER_LEVEL])
        cost = float(target.cover_cost(placed[None])[0])
        # the rest pose, unless a pose fits clearly better
        return cost if state["posed"] else 0.9 * cost

    def pose_rotations(self, pose: torch.Tensor) -> torch.Tensor:
        """(B, M + 3C) pose parameters -> (B, C, 3, 3) joint rotations."""
        m = self.pose_mean.numel()
        turn = axis_angle_to_matrix(pose[:, m:].unflatten(1, (-1, 3)))
        return self.rotations(pose[:, :m]) @ turn

    def _points(self, x: torch.Tensor, posed: bool, index) -> torch.Tensor:
        """(B, N) flat parameters -> (B, P, 3) the placed model points of a subset; (N,) ->
        (P, 3)."""
        if x.dim() == 1:
            return self._points(x[None], posed, index)[0]
        code, pose_code, heading, translation = self._unpack(x, posed)
        points, heads = self.rest(self.shape_decoder(code), index)
        if posed:
            points = self.skin(points, heads, self.pose_rotations(pose_code), index)
        return points @ heading_matrices(heading).transpose(-1, -2) + translation[:, None]

    @torch.no_grad()
    def _normals(self, x: torch.Tensor, posed: bool, index) -> torch.Tensor:
        """(P, 3) unit vertex normals of the placed model at a subset's vertices (zero where a
        vertex has no area)."""
        full = self._points(x, posed, None).numpy()
        normals = torch.from_numpy(vertex_normals(full, self.faces, degenerate=(0.0, 0.0, 0.0)))
        return normals if index is None else normals[index]

    def _rounds(self, state, target, level, count, trim, prior, deadline) -> int:
        """Rounds of: correspondences both ways, then Levenberg-Marquardt steps on all the
        parameters at once (shape code, pose code, heading, translation)."""
        index = self.subsets[level]
        done = 0
        for _ in range(count):
            if cpu_clock() > deadline:
                break
            done += 1
            x, posed = state["x"], state["posed"]
            with torch.no_grad():
                model = self._points(x, posed, index)
            normals = self._normals(x, posed, index)
            # the mesh -> model direction sees at most BACK_RATIO samples per model point
            # (all 4,000 against 800 points cost as much as the rest of the round)
            there, keep_there, back, samples = target.correspondences(
                model, trim, normals, index, int(self.BACK_RATIO * len(model)))
            pairs = _Pairs(there[keep_there], keep_there, back, samples, target, normals)
            self._lm(state, index, pairs, prior)
        return done

    def _residuals(self, model, x, posed, pairs, prior) -> torch.Tensor:
        """Each direction's mean squared distance (point-to-plane plus a little point-to-point)
        and the priors, as one residual vector whose squared norm is the loss."""
        alpha = math.sqrt(self.POINT_WEIGHT)
        rows = []
        for chosen, points, normals in ((pairs.keep_there, pairs.there_points,
                                         pairs.there_normals),
                                        (pairs.back, pairs.back_points, pairs.back_normals)):
            if not len(chosen):
                continue
            offset = model[chosen].T - points  # (3, Q)
            scale = 1.0 / math.sqrt(len(chosen))
            rows += [scale * (offset * normals).sum(0), (scale * alpha) * offset.flatten()]
        centre = torch.cat([self.shape_mean] + ([self.pose_mean, torch.zeros(
            3 * len(self.limb_free))] if posed else []) + [torch.zeros(4)])
        rows.append(self._prior_weights(posed, prior) * (x - centre))
        return torch.cat(rows)

    def _normal_equations(self, model, derivative, x, posed, pairs, prior):
        """J^T J (N, N) and J^T r (N,) of `_residuals`, float64, without forming J: the pairs'
        3 x 3 metrics s^2 (n n^T + w I) are summed per model point, then three products of
        (N, P) blocks (gathering J's 21,000 rows per pair took more than the Jacobian)."""
        metric = torch.zeros(len(model), 3, 3)
        pull = torch.zeros(len(model), 3)
        eye = self.POINT_WEIGHT * torch.eye(3)
        for chosen, points, normals in ((pairs.keep_there, pairs.there_points,
                                         pairs.there_normals),
                                        (pairs.back, pairs.back_points, pairs.back_normals)):
            if not len(chosen):
                continue
            n = normals.T  # (Q, 3)
            each = (n[:, :, None] * n[:, None, :] + eye) / len(chosen)  # (Q, 3, 3)
            metric.index_add_(0, chosen, each)
            offset = model[chosen] - points.T
            pull.index_add_(0, chosen, (each @ offset[..., None])[..., 0])
        d = derivative.permute(2, 0, 1).contiguous()  # (3, N, P)
        hessian = torch.zeros(len(x), len(x))
        gradient = torch.zeros(len(x))
        for j in range(3):
            weighted = d[0] * metric[:, 0, j] + d[1] * metric[:, 1, j] + d[2] * metric[:, 2, j]
            hessian += weighted @ d[j].T
            gradient += d[j] @ pull[:, j]
        weights = self._prior_weights(posed, prior)
        centre = torch.cat([self.shape_mean] + ([self.pose_mean, torch.zeros(
            3 * len(self.limb_free))] if posed else []) + [torch.zeros(4)])
        hessian += torch.diag(weights ** 2)
        gradient += weights ** 2 * (x - centre)
        return hessian.double(), gradient.double()

    def _prior_weights(self, posed: bool, prior: float) -> torch.Tensor:
        """(N,) the priors' weight per parameter (none on the heading and translation)."""
        joints = 3 * len(self.limb_free)
        return torch.cat([(prior * self.SHAPE_PRIOR) / self.shape_std]
                         + ([(prior * self.POSE_PRIOR) / self.pose_std,
                             torch.full((joints,), prior * self.JOINT_PRIOR)] if posed else [])
                         + [torch.zeros(4)])

    @torch.no_grad()
    def _point_jacobian(self, x: torch.Tensor, posed: bool, index):
        """(P, 3) model points and their (N, P, 3) derivatives by the flat parameters.

        The shape columns by forward differences (one batched pass over the L codes); the
        pose columns analytically: turning joint c by a small world rotation a moves every
        point by a x (A_pc - S_pc j_c), where A_pc is the point's weighted sum of the
        transforms of c and its descendants, S_pc their total weight and j_c the posed joint.
        (Forward differences over all N = 120 parameters cost 29 ms per Jacobian at 2,500
        points, this 6 ms.)"""
        code, pose, heading, translation = self._unpack(x, posed)
        turn = heading_matrices(heading)
        steps = self.shape_std * 1e-3
        coefficients = self.shape_decoder(torch.cat([code[None], code + torch.diag(steps)]))
        slope = (coefficients[1:] - coefficients[:1]) / steps[:, None]  # (L, K)
        points, heads = self.rest(coefficients[:1], index)  # (1, P, 3), (1, C, 3)
        basis, _ = self.level_basis(index)
        shape_points = (slope @ basis).unflatten(1, (-1, 3))  # (L, P, 3) rest-point slopes
        columns = []
        if posed:
            m = self.pose_mean.numel()
            rotations = self.pose_rotations(pose[None])  # (1, C, 3, 3)
            world, shift = self.bone_transforms(heads, rotations)  # (1, C, 3, 3), (1, C, 3)
            world, shift = world[0], shift[0]
            weights = self.weights if index is None else self.weights[index]  # (P, C)
            # skinning is linear in the rest points and heads for fixed rotations
            shape_heads = (slope @ self.head_basis).unflatten(1, (-1, 3))  # (L, C, 3)
            _, shape_shift = self.bone_transforms(shape_heads, rotations)  # (L, C, 3)
            blended = torch.einsum("pc,cij->pij", weights, world)  # (P, 3, 3)
            columns.append(torch.einsum("pij,lpj->lpi", blended, shape_points)
                           + weights @ shape_shift)
            # local rotations' right derivatives by the pose code, by forward differences
            h = 1e-3
            local = self.rotations(torch.cat([pose[None, :m], pose[:m] + h * torch.eye(m)]))
            delta = local[:1].transpose(-1, -2) @ (local[1:] - local[:1]) / h  # (M, C, 3, 3)
            eta = 0.5 * torch.stack([delta[..., 2, 1] - delta[..., 1, 2],
                                     delta[..., 0, 2] - delta[..., 2, 0],
                                     delta[..., 1, 0] - delta[..., 0, 1]], -1)  # (M, C, 3)
            turns = axis_angle_to_matrix(pose[m:].unflatten(0, (-1, 3)))  # (C, 3, 3)
            joints = (world @ heads[0, :, :, None])[..., 0] + shift  # (C, 3) posed joints
            moved = torch.einsum("dij,pj->pdi", world, points[0]) + shift  # (P, C, 3)
            weighted = weights[..., None] * moved
            below = self.descendants  # (C, C): c's row marks c and its descendants
            total = torch.einsum("cd,pdi->pci", below, weighted)  # (P, C, 3)
            lever = total - (weights @ below.T)[..., None] * joints  # (P, C, 3)
            # a x lever = -[lever]x a: one product per column kind
            zero = torch.zeros_like(lever[..., 0])
            skew = -torch.stack([zero, -lever[..., 2], lever[..., 1],
                                 lever[..., 2], zero, -lever[..., 0],
                                 -lever[..., 1], lever[..., 0], zero], -1).unflatten(-1, (3, 3))
            # world axes: a code step turns joint c about W_c E_c^T eta, a step of its turn
            # about W_c J_c (J_c the right Jacobian of the rotation vector)
            code_axes = torch.einsum("cij,ckj,mck->mci", world, turns, eta)  # (M, C, 3)
            flat = skew.permute(0, 2, 1, 3).flatten(2).flatten(0, 1)  # (P * 3, C * 3)
            columns.append((code_axes.flatten(1) @ flat.T).unflatten(1, (-1, 3)))
            turn_axes = world @ right_jacobian(pose[m:].unflatten(0, (-1, 3)))  # (C, 3, 3)
            moved_by = torch.einsum("pcij,cjk->ckpi", skew, turn_axes)  # (C, 3, P, 3)
            columns.append(moved_by.flatten(0, 1))
            base = weighted.sum(1)  # (P, 3) skinned
        else:
            columns.append(shape_points)
            base = points[0]
        derivative = torch.cat(columns) @ turn.T  # (N - 4, P, 3) placed
        placed = base @ turn.T + translation
        spin = torch.stack([-(placed[:, 1] - translation[1]), placed[:, 0] - translation[0],
                            torch.zeros(len(placed))], -1)  # d/d heading: e_z x (H p)
        eye = torch.eye(3)[:, None].expand(3, len(placed), 3)
        return placed, torch.cat([derivative, spin[None], eye])

    @cached_property
    def descendants(self) -> torch.Tensor:
        """(C, C) 1 where column d is row c or below it in the canonical hierarchy."""
        count = len(self.canonical_parent)
        below = torch.eye(count)
        for d, p in enumerate(self.canonical_parent):  # parents first
            if p >= 0:
                below[:, d] += below[:, p]
        return below.clamp(max=1.0)

    @torch.no_grad()
    def _lm(self, state, index, pairs, prior) -> None:
        """Levenberg-Marquardt steps with the correspondences fixed (Marquardt's diagonal
        scaling; a step that does not lower the loss raises the damping and is retried).
        torch.func.jacfwd took 97 ms per Jacobian at 2,500 points, most of it vmap overhead;
        forward differences in one batched pass 29 ms; `_point_jacobian` 17 ms."""
        x, posed = state["x"], state["posed"]
        r = self._residuals(self._points(x, posed, index), x, posed, pairs, prior)
        cost = float(r.pow(2).sum())
        damping = state["damping"]
        for _ in range(self.LM_STEPS):
            model, derivative = self._point_jacobian(x, posed, index)  # (P, 3), (N, P, 3)
            hessian, gradient = self._normal_equations(model, derivative, x, posed, pairs,
                                                       prior)
            diagonal = torch.diag(hessian).clamp_min(1e-12)
            for _ in range(6):
                step = torch.linalg.solve(hessian + torch.diag(damping * diagonal), -gradient)
                candidate = x + step.float()
                r_new = self._residuals(self._points(candidate, posed, index), candidate,
                                        posed, pairs, prior)
                new_cost = float(r_new.pow(2).sum())
                if new_cost < cost:
                    x, r, cost = candidate, r_new, new_cost
                    damping = max(damping / 3.0, 1e-7)
                    break
                damping *= 4.0
            else:
                break
        state["x"], state["damping"] = x, damping

    @torch.no_grad()
    def _limb_search(self, state: dict, target: "Target") -> None:
        """Each limb in turn takes the rotations of the candidate pose that fits best there (all
        candidates in one batch, the rest of the body as fitted), when the swap also brings the
        model nearer the mesh's samples at the finer level; the joints' turns take the
        swapped limbs there."""
        if not state["posed"]:
            return
        x = state["x"]
        code, pose, heading, translation = self._unpack(x, True)
        coefficients = self.shape_decoder(code[None])
        turn = heading_matrices(heading)
        rests = {level: self.rest(coefficients, self.subsets[level])  # the same for every limb
                 for level in (1, self.COVER_LEVEL)}

        def placed(rotations: torch.Tensor, level: int) -> torch.Tensor:
            points, heads = rests[level]
            posed = self.skin(points.expand(len(rotations), -1, -1),
                              heads.expand(len(rotations), -1, -1), rotations,
                              self.subsets[level])
            return posed @ turn.T + translation

        before = self.pose_rotations(pose[None])
        current = before
        candidates = self.candidate_rotations
        for joints, moved in zip(self.limbs, self.limb_moved, strict=True):
            trial = current.expand(len(candidates) + 1, -1, -1, -1).clone()  # 0: as it is
            trial[1:, joints] = candidates[:, joints]
            costs = target.limb_cost(placed(trial, 1), moved)
            k = int(torch.argmin(costs))
            if k == 0:
                continue
            # the chamfer at 250 vertices alone took a twisted upper arm for the right one
            # where the mesh had lost its elbow (body 30000 noisy+cut: 4.9 -> 15.2 degrees)
            covers = target.cover_cost(placed(trial[[0, k]], self.COVER_LEVEL))
            if float(covers[1]) < float(covers[0]):
                current = trial[k:k + 1]
        if current is before:
            return
        # the pose code stays; the joints' turns take the swapped limbs there
        m = self.pose_mean.numel()
        decoded = self.rotations(pose[None, :m])
        turns = matrix_to_axis_angle(decoded.transpose(-1, -2) @ current)[0]  # (C, 3)
        n = self.shape_mean.numel()
        state["x"] = torch.cat([x[:n + m], turns.flatten(), x[n + len(pose):]])

    @cached_property
    def limb_moved(self) -> list[torch.Tensor]:
        """Per limb, (P,) the level-1 points that its joints (and those below them) move."""
        weights = self.weights[self.subsets[1]]
        return [(weights[:, self.descendants[joints].amax(0) > 0] > 0).any(1)
                for joints in self.limbs]

    def _pose_code_of(self, rotations: torch.Tensor, start: torch.Tensor) -> torch.Tensor:
        """(1, M) the pose code whose decoding is nearest (1, C, 3, 3) rotations, from
        `start` (M,)."""
        code = start.clone().requires_grad_()
        optimizer = torch.optim.LBFGS([code], max_iter=30, line_search_fn="strong_wolfe")

        def closure():
            optimizer.zero_grad()
            loss = (self.rotations(code[None]) - rotations).pow(2).sum()
            loss.backward()
            return loss

        with torch.enable_grad():
            optimizer.step(closure)
        return code.detach()[None]

    @torch.no_grad()
    def _starts(self, target: "Target", pose: bool | None, keep: int = 3) -> list[dict]:
        """The best few (pose, heading) starts by the chamfer distance of the mean body, in
        one batch: each candidate centred on the mesh and scaled to its spread."""
        rotations = self.candidate_rotations[:1] if pose is False else self.candidate_rotations
        index = self.subsets[0]  # the coarsest: scoring is the cost of the fit's first step
        points, heads = self.rest(self.shape_decoder(self.shape_mean[None]), index)
        posed = self.skin(points.expand(len(rotations), -1, -1),
                          heads.expand(len(rotations), -1, -1), rotations, index)  # (N, P, 3)
        angles = torch.arange(self.HEADINGS) * (2 * math.pi / self.HEADINGS)
        turned = (posed[:, None] @ heading_matrices(angles)[None].transpose(-1, -2)).flatten(0, 1)
        centre = turned.mean(1, keepdim=True)
        scale = (target.coarse.var(0).sum() / (turned - centre).pow(2).sum(-1).mean(1)).sqrt()
        placed = (turned - centre) * scale[:, None, None] + target.coarse.mean(0)
        cost = torch.cat([target.start_cost(chunk) for chunk in placed.split(64)])
        cost[: self.HEADINGS] *= 0.9  # the rest pose, unless a pose fits clearly better
        starts, seen = [], set()
        for flat in torch.argsort(cost).tolist():
            k, h = divmod(flat, self.HEADINGS)
            if k in seen:
                continue
            seen.add(k)
            use_pose = pose is True or (pose is None and k != 0)
            starts.append(self._state(self.candidate_codes[k] if use_pose else None,
                                      float(angles[h]), target))
            if len(starts) == keep:
                break
        return starts

    def _state(self, pose_code, heading: float, target: "Target") -> dict:
        posed = pose_code is not None
        parts = [self.shape_mean] + ([pose_code, torch.zeros(3 * len(self.limb_free))]
                                     if posed else [])
        x = torch.cat(parts + [torch.tensor([heading]), torch.zeros(3)])
        centre = self._points(x, posed, self.subsets[1]).mean(0)
        x[-3:] = target.coarse.mean(0) - centre
        return {"x": x, "posed": posed, "damping": 1e-3}


def _cluster_medoids(points: np.ndarray, count: int, seed: int) -> np.ndarray:
    """Indices of the points nearest the centres of `count` k-means clusters: typical poses
    of each region of the pose space (farthest-point order picks the extremes)."""
    from scipy.cluster.vq import kmeans2

    centres, _ = kmeans2(points.astype(np.float64), count, minit="++", seed=seed)
    return np.unique(cKDTree(points).query(centres)[1])


def _frozen_copy(module: torch.nn.Module) -> torch.nn.Module:
    module = copy.deepcopy(module).cpu().eval()
    for parameter in module.parameters():
        parameter.requires_grad_(False)
    return module
