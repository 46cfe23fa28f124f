"""Fitting the bundle's shape code, and the pose, to any human surface. No HTTP here.

A mesh from another tool or a scan shares neither the template's topology nor its vertex order,
so its code cannot come from the encoder: it is found by optimisation instead. The model is the
decoded body (shape code -> PCA coefficients -> vertices, bone heads), skinned with a decoded
pose (pose code -> joint rotations), turned about the vertical by a heading and moved by a
translation. The loss is a symmetric point-to-surface distance between the model's vertices and
points sampled on the mesh (nearest neighbours from k-d trees, point-to-plane towards the mesh),
plus priors: on the whitened shape coefficients, and on the pose code against the codes the
pose generator draws. With the pose fixed the body is affine in the shape coefficients, so each
round solves the shape (and translation) by linear least squares, then takes gradient steps on
the pose and heading; the shape code is the one whose decoding is nearest the solved
coefficients. It runs coarse to fine (250, 800 and 2,500 template vertices) within a time
bound, from the best few of 65 starting poses x 8 headings, and is measured on all vertices.

Axes and units are found from the body before fitting: the up axis is its long one among Y and Z
and the unit is the one that makes it between 0.4 and 2.6 m across; evidence that points nowhere
is a FitError with a hint, as is a surface that no human fits (a sphere, a cube).
"""

import copy
import math
import time
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import torch
import trimesh
from scipy.spatial import cKDTree

from model.humans import HumanModel
from model.rotations import matrix_to_quat, sixd_to_matrix

UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001}
# (x, y, z) Y-up -> (x, -z, y) Z-up: the inverse of the service's glTF export, a proper rotation.
Y_UP_TO_Z_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
BODY_SIZE_M = (0.4, 2.6)  # the largest extent of a body (height or arm span), any age
UP_RATIO = 1.4  # the up axis' extent over the other candidate's, at least
NOT_HUMAN_MM = 50.0  # a fit whose mean surface distance is above this is no human: rest bodies
# fit within 3 mm, the weakest posed fits measured 24 mm (one reached 55), a 0.5 x 0.4 x 1.7 m box 65
NOT_HUMAN_CODE = 4.0  # nor one whose shape code is this many standard deviations out (RMS)


def cpu_clock() -> float:
    """The fit's clock: CPU seconds of the calling thread, so that the bound means the same
    work on a busy machine (on 2 cores shared by 8 jobs, 2 s of wall time was 0.5 s of CPU
    and left the fit at its coarse stages). It does not count torch's intra-op threads: the
    service runs one (DSPP_TORCH_THREADS=1)."""
    return time.thread_time()


class FitError(ValueError):
    """A surface that cannot be fitted; `code` names the reason for the service."""

    def __init__(self, code: str, message: str):
        super().__init__(message)
        self.code = code


@dataclass
class Placement:
    up: str  # "y" or "z": the file's up axis
    unit: str  # "m", "cm" or "mm"
    up_detected: bool
    unit_detected: bool


def detect_placement(vertices: np.ndarray, up: str | None = None,
                     unit: str | None = None) -> Placement:
    """The file's up axis (Y or Z) and unit from the body's extents, unless given.

    Up is the long axis among Y and Z (a standing body is several times taller than deep), and
    it must be about as long as the longest extent (height against arm span); the unit is the
    one in which the largest extent is a body's size. Anything else is ambiguous: FitError.
    """
    extent = np.ptp(np.asarray(vertices, dtype=np.float64), axis=0)
    if not np.isfinite(extent).all() or extent.max() <= 0:
        raise FitError("invalid_mesh", "The mesh has no extent.")
    up_detected = up is None
    if up is None:
        ey, ez = extent[1], extent[2]
        long, short = max(ey, ez), min(ey, ez)
        if long < UP_RATIO * short or long < 0.7 * extent.max():
            raise FitError("ambiguous_axes", (
                f"Cannot tell the up axis: the body spans {extent[0]:.4g} x {ey:.4g} x "
                f"{ez:.4g} (x, y, z), with no clear long axis among y and z. Pass ?up=y "
                "or ?up=z."))
        up = "y" if ey > ez else "z"
    unit_detected = unit is None
    if unit is None:
        size = extent.max()
        fits = [name for name, scale in UNITS.items()
                if BODY_SIZE_M[0] <= size * scale <= BODY_SIZE_M[1]]
        if len(fits) != 1:
            raise FitError("ambiguous_units", (
                f"Cannot tell the unit: the body is {size:.4g} units across, which is no "
                f"human size ({BODY_SIZE_M[0]}-{BODY_SIZE_M[1]} m) in metres, centimetres or "
                "millimetres. Pass ?unit=m, ?unit=cm or ?unit=mm."))
        unit = fits[0]
    size = extent.max() * UNITS[unit]
    if not BODY_SIZE_M[0] <= size <= BODY_SIZE_M[1]:
        raise FitError("implausible_size", (
            f"In {unit} the body is {size:.3g} m across, which is no human size "
            f"({BODY_SIZE_M[0]}-{BODY_SIZE_M[1]} m): is ?unit={unit} right?"))
    return Placement(up, unit, up_detected, unit_detected)


def to_anny_axes(vertices: np.ndarray, placement: Placement) -> np.ndarray:
    """File coordinates -> Anny axes (Z-up) and metres, float64."""
    vertices = np.asarray(vertices, dtype=np.float64) * UNITS[placement.unit]
    return vertices @ Y_UP_TO_Z_UP.T if placement.up == "y" else vertices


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


def sample_surface(vertices: np.ndarray, faces: np.ndarray, count: int,
                   seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(count, 3) points spread over the surface by area, and their face normals."""
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    points, face_index = trimesh.sample.sample_surface(mesh, count, seed=seed)
    return np.asarray(points), np.asarray(mesh.face_normals[face_index])


def spread_subset(points: np.ndarray, count: int) -> np.ndarray:
    """Sorted indices of about `count` points spread evenly: one per cell of a cubic grid
    whose cell size is searched for (vectorised; greedy farthest-point sampling of 2,500 of
    the template's vertices took 1.9 s)."""
    low, high = 1e-4, float(np.ptp(points, axis=0).max())
    chosen = np.arange(len(points))
    for _ in range(30):
        size = math.sqrt(low * high)
        cells = np.floor((points - points.min(0)) / size).astype(np.int64)
        _, first = np.unique(cells, axis=0, return_index=True)
        if len(first) > count:
            low = size
        else:
            high = size
        if abs(len(first) - count) <= 0.02 * count:
            chosen = first
            break
        chosen = first
    return np.sort(chosen)


def heading_matrices(angle: torch.Tensor) -> torch.Tensor:
    """(...,) angles about +Z -> (..., 3, 3) rotations."""
    c, s = torch.cos(angle), torch.sin(angle)
    zero, one = torch.zeros_like(angle), torch.ones_like(angle)
    return torch.stack([c, -s, zero, s, c, zero, zero, zero, one], -1).unflatten(-1, (3, 3))


class FaceRing:
    """The faces around each vertex of a mesh, padded with -1, for `surface_distances`."""

    def __init__(self, faces: np.ndarray, vertex_count: int):
        flat = faces.reshape(-1)
        order = np.argsort(flat, kind="stable")
        vertex_of = flat[order]
        counts = np.bincount(vertex_of, minlength=vertex_count)
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        slot = np.arange(len(order)) - starts[vertex_of]
        self.ring = np.full((vertex_count, max(int(counts.max()), 1)), -1, dtype=np.int64)
        self.ring[vertex_of, slot] = order // 3
        self.faces = faces
        self.used = np.flatnonzero(counts)


def surface_distances(points: np.ndarray, vertices: np.ndarray, ring: FaceRing,
                      neighbours: int = 3) -> np.ndarray:
    """Distance of each point to the triangle mesh, exact whenever the closest point lies on a
    triangle around one of the point's `neighbours` nearest vertices."""
    used = ring.used  # vertices no face refers to (a cut mesh keeps them) have no ring
    _, nearest = cKDTree(vertices[used]).query(points, k=min(neighbours, len(used)))
    candidates = ring.ring[used[nearest]].reshape(len(points), -1)  # (N, k * D)
    rows, cols = np.nonzero(candidates >= 0)
    triangles = vertices[ring.faces[candidates[rows, cols]]]
    closest = trimesh.triangles.closest_point(triangles, points[rows])
    distance = np.full(candidates.shape, np.inf)
    distance[rows, cols] = np.linalg.norm(closest - points[rows], axis=1)
    return distance.min(1)


class Fitter:
    """Fits one bundle's bodies to surfaces. Built once per model (vertex subsets, the
    collapsed rig, code statistics and pose candidates), then `fit` per mesh. It runs on the
    CPU: the k-d trees are there, and at a few thousand points per step a GPU would wait on
    the transfers."""

    LEVELS = (120, 250, 800, 2500, None)  # template vertices per stage; None: all of them
    CANDIDATE_POSES = 64  # generator poses tried as starting points, besides the rest pose
    HEADINGS = 8  # starting headings, 45 degrees apart

    def __init__(self, humans: HumanModel, seed: int = 0):
        self.humans = humans
        net, config = humans.net, humans.config
        ae = net.shape_ae
        self.shape_decoder = _frozen_copy(ae.decoder)
        self.shape_encoder = _frozen_copy(ae.encoder)
        self.coeff_std = ae.coeff_std.detach().cpu()
        self.pose_decoder = _frozen_copy(net.pose_ae.decoder)
        self.mean = ae.mean.detach().cpu().unflatten(0, (-1, 3))  # (V, 3)
        self.basis = (ae.basis * ae.coeff_std[:, None]).detach().cpu().unflatten(1, (-1, 3))
        self.faces = humans.faces.cpu().numpy()
        self.ring = FaceRing(self.faces, config.vertex_count)
        self.faces_t = torch.from_numpy(self.faces.astype(np.int64))
        self._level_bases: dict = {}
        self._collapse_rig(humans)
        generator = torch.Generator().manual_seed(seed)
        with torch.no_grad():
            shape_codes = net.shape_gen(torch.randn(1024, config.shape_noise,
                                                    generator=generator).to(humans.device)).cpu()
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
        picked = _farthest(pose_codes.numpy(), self.CANDIDATE_POSES)
        self.candidate_codes = torch.cat([rest_code, pose_codes[picked]])
        with torch.no_grad():
            self.candidate_rotations = self.rotations(self.candidate_codes)
            self.candidate_rotations[0] = torch.eye(3)
        # Gathered now, not in the first fit: it cost that fit 0.7 s of its 2 s bound.
        for index in self.subsets:
            self.level_basis(index)

    def _collapse_rig(self, humans: HumanModel) -> None:
        """Only the canonical joints rotate, so every other bone moves with its nearest
        canonical ancestor-or-self: skinning needs C transforms, not J (20 against 104)."""
        rig = humans.rig
        names = rig.bone_names
        parents = rig.parents.tolist()
        canonical = {int(b): c for c, b in enumerate(rig.canonical_bones.tolist())}
        owner = [0] * len(names)
        self.canonical_parent = [-1] * len(canonical)
        for j, p in enumerate(parents):  # parents first
            if j in canonical:
                self.canonical_parent[canonical[j]] = -1 if p < 0 else owner[p]
                owner[j] = canonical[j]
            else:
                owner[j] = owner[p] if p >= 0 else 0
        if sorted(self.canonical_parent)[1] == -1:
            raise ValueError("the canonical joints must have one root")
        onehot = torch.zeros(len(names), len(canonical))
        onehot[torch.arange(len(names)), torch.tensor(owner)] = 1.0
        self.weights = rig.skin_weights.detach().cpu() @ onehot  # (V, C)
        bones = rig.canonical_bones.cpu()
        self.head_mean = humans.head_mean.detach().cpu().unflatten(0, (-1, 3))[bones]  # (C, 3)
        head_basis = humans.head_basis.detach().cpu().unflatten(1, (-1, 3))
        self.head_basis = head_basis[:, bones].flatten(1)  # (K, C * 3)

    def to_rest_frame(self, vertices: np.ndarray) -> np.ndarray:
        """(V, 3) template-ordered rest vertices moved into the bundle's rest frame.

        A file places a body anywhere (the service's own shape GLBs stand it on the ground),
        but the encoder reads absolute positions, and the rest frame is no fixed point of the
        body (the pelvis height varies by 6 cm between bodies). The shift is the one whose
        auto-encoder reconstruction is closest, searched from the mean body's centroid; a body
        the shift would improve by less than KEEP_FRAME_MM stays where it is (it is in the
        rest frame already: the search lands about 12 mm from the true frame, with a 0.4 mm
        better reconstruction, 1.4 mm against 1.8).
        """
        points = torch.from_numpy(np.asarray(vertices, dtype=np.float32))
        index = self.subsets[3]  # the projection sees the whole body; the error, a subset

        def residual(shift: torch.Tensor) -> torch.Tensor:  # mean squared, mm^2
            moved = points - shift
            coefficients = self.shape_decoder(self.shape_encoder(self.project(moved)[None]))
            decoded, _ = self.rest(coefficients, index)
            return (decoded[0] - moved[index]).pow(2).sum(-1).mean() * 1e6

        shift = (points.mean(0) - self.mean.mean(0)).requires_grad_()
        optimizer = torch.optim.LBFGS([shift], max_iter=15, line_search_fn="strong_wolfe")

        def closure():
            optimizer.zero_grad()
            loss = residual(shift)
            loss.backward()
            return loss

        optimizer.step(closure)
        with torch.no_grad():
            kept, moved = residual(torch.zeros(3)).sqrt(), residual(shift).sqrt()
        if kept - moved < self.KEEP_FRAME_MM:
            return points.numpy()
        return (points - shift.detach()).numpy()

    KEEP_FRAME_MM = 1.0

    def project(self, points: torch.Tensor) -> torch.Tensor:
        """(V, 3) vertices -> (K,) whitened basis coefficients."""
        return (self.basis.flatten(1) @ (points - self.mean).flatten()) / self.coeff_std ** 2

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
        """World rotations (B, C, 3, 3) and shifts (B, C, 3): a rest point x of bone c goes to
        R_c x + s_c. The shifts are linear in the heads."""
        world: list[torch.Tensor] = []
        posed: list[torch.Tensor] = []
        for c, p in enumerate(self.canonical_parent):  # parents first
            if p < 0:
                world.append(rotations[:, c].expand(len(heads), 3, 3))
                posed.append(heads[:, c])
            else:
                world.append(world[p] @ rotations[:, c])
                offset = (heads[:, c] - heads[:, p])[..., None]
                posed.append(posed[p] + (world[p] @ offset)[..., 0])
        world_rot = torch.stack(world, 1)
        return world_rot, torch.stack(posed, 1) - (world_rot @ heads[..., None])[..., 0]

    def skin(self, points, heads, rotations, index):
        """Linear blend skinning with the collapsed rig: (B, P, 3) posed points."""
        world_rot, shift = self.bone_transforms(heads, rotations)
        transforms = torch.cat([world_rot, shift[..., None]], -1).flatten(2)  # (B, C, 12)
        weights = self.weights if index is None else self.weights[index]
        blended = (weights @ transforms).unflatten(-1, (3, 4))  # (B, P, 3, 4)
        return (blended[..., :3] @ points[..., None])[..., 0] + blended[..., 3]

    def model_points(self, state: dict, index) -> torch.Tensor:
        """(P, 3) the model's points of a subset, placed."""
        points, heads = self.rest(state["coefficients"], index)
        if state["pose"] is not None:
            points = self.skin(points, heads, self.rotations(state["pose"]), index)
        turn = heading_matrices(state["heading"][0])
        return points[0] @ turn.T + state["translation"][0]

    @torch.no_grad()
    def model_normals(self, state: dict, index) -> torch.Tensor:
        """(P, 3) unit vertex normals of the placed model at a subset's vertices."""
        full = self.model_points(state, None)
        corners = full[self.faces_t]  # (F, 3, 3)
        face_normals = torch.linalg.cross(corners[:, 1] - corners[:, 0],
                                          corners[:, 2] - corners[:, 0])
        normals = torch.zeros_like(full).index_add_(0, self.faces_t.flatten(),
                                                    face_normals.repeat_interleave(3, 0))
        normals = normals / normals.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        return normals if index is None else normals[index]

    @torch.no_grad()
    def linear_model(self, state: dict, index) -> tuple[torch.Tensor, torch.Tensor]:
        """With the pose and heading fixed, the placed points are affine in the coefficients:
        (K, P, 3) and (P, 3) such that points = coefficients @ A + b (translation aside)."""
        basis, mean = self.level_basis(index)
        basis = basis.unflatten(1, (-1, 3))  # (K, P, 3)
        turn = heading_matrices(state["heading"][0])
        if state["pose"] is None:
            return basis @ turn.T, mean @ turn.T
        rotations = self.rotations(state["pose"])
        heads = torch.cat([self.head_mean[None], self.head_basis.unflatten(1, (-1, 3))])
        world_rot, shift = self.bone_transforms(heads, rotations)  # (1 + K, C, ...)
        weights = self.weights if index is None else self.weights[index]  # (P, C)
        blended = torch.einsum("pc,cij->pij", weights, world_rot[0])  # (P, 3, 3)
        moved = torch.einsum("pc,kci->kpi", weights, shift)  # (1 + K, P, 3)
        linear = torch.einsum("pij,kpj->kpi", blended, basis) + moved[1:]
        constant = torch.einsum("pij,pj->pi", blended, mean) + moved[0]
        return linear @ turn.T, constant @ turn.T

    # --- fitting -----------------------------------------------------------------------------

    def fit(self, vertices: np.ndarray, faces: np.ndarray, pose: bool | None = None,
            seconds: float = 2.0, samples: int = 4000, seed: int = 0,
            template_order: bool = False) -> FitResult:
        """Fit to a surface in Anny axes and metres. `pose`: True fits the pose, False keeps
        the rest pose, None fits it unless the rest pose is the best start.
        `template_order`: the vertices are the template's, in its order, but posed (a skinned
        file): each vertex is its own correspondence."""
        start, wall = cpu_clock(), time.perf_counter()
        deadline = start + 0.85 * seconds  # the rest goes to measuring the result
        vertices = np.asarray(vertices, dtype=np.float64)
        faces = np.asarray(faces, dtype=np.int64)
        if template_order:
            points = vertices
            normals = trimesh.Trimesh(vertices, self.faces, process=False).vertex_normals
            target = KnownTarget(torch.from_numpy(points).float(),
                                 torch.from_numpy(np.asarray(normals)).float(), self.subsets[0])
        else:
            points, normals = sample_surface(vertices, faces, samples, seed)
            target = Target(torch.from_numpy(points).float(), torch.from_numpy(normals).float())

        # Each stage gets its share of the time left, so that on a slow or busy machine the
        # fine stages still run (cut short, the coarse ones cost the most accuracy: with
        # the stages run in turn, a 2 s bound on a loaded machine left 17.7 mm where 6 s gave
        # 4.3 mm).
        begin = cpu_clock()
        shares = np.cumsum((0.15,) + self.SHARES)
        stage_ends = [begin + share * (deadline - begin) for share in shares]
        best, rounds = None, 0
        starts = self._starts(target, pose)
        for i, state in enumerate(starts):
            # Every start gets its round, late or not: which one wins must not depend on
            # how busy the machine is.
            end = max(begin + (i + 1) / len(starts) * (stage_ends[0] - begin), cpu_clock())
            loss, done = self._rounds(state, target, 1, 1, 0.25, 1e-2, end + 1e-3)
            if state["pose"] is None:
                loss *= 0.9  # the rest pose, unless a pose fits clearly better
            rounds += done
            if best is None or loss < best[0]:
                best = (loss, state)
        state = best[1]
        for (level, count, trim, prior), end in zip(self.SCHEDULE, stage_ends[1:], strict=True):
            rounds += self._rounds(state, target, level, count, trim, prior, end)[1]
        timed_out = rounds < len(starts) + sum(stage[1] for stage in self.SCHEDULE)
        code = self._code(state["coefficients"].detach())
        with torch.no_grad():
            state["coefficients"] = self.shape_decoder(code)
            posed = self.model_points(state, None)
        posed_np = posed.numpy().astype(np.float64)
        spread = self.subsets[3].numpy()
        there = surface_distances(posed_np[spread], vertices, FaceRing(faces, len(vertices)))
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
        pose_code = None if state["pose"] is None else state["pose"].detach()
        quats = None if pose_code is None else matrix_to_quat(self.rotations(pose_code))
        return FitResult(code, pose_code, quats,
                         math.degrees(float(state["heading"][0].detach())) % 360.0,
                         state["translation"][0].detach().numpy().copy(), posed[None],
                         float(both.mean()), float(np.percentile(both, 95)),
                         cpu_clock() - start, time.perf_counter() - wall, rounds, timed_out)

    # (level, rounds, trim distance in m, shape prior: metres of residual that one standard
    # deviation of a coefficient costs); the prior loosens as the pose settles.
    SCHEDULE = ((1, 2, 0.12, 5e-3), (2, 3, 0.06, 3e-3), (3, 4, 0.03, 1e-3))
    SHARES = (0.2, 0.25, 0.4)  # of the time bound per stage; the starts take 0.15

    def _rounds(self, state, target, level, count, trim, prior, deadline) -> tuple[float, int]:
        """Rounds of: correspondences, the shape by linear least squares, a few gradient
        steps on the pose, heading and translation."""
        index = self.subsets[level]
        if state["pose"] is not None:
            prior = prior * self.POSED_PRIOR
        loss, done = float("inf"), 0
        for _ in range(count):
            if cpu_clock() > deadline:
                break
            done += 1
            normals = self.model_normals(state, index)
            self._solve_shape(state, target, index, trim, prior, normals)
            steps = self.POSE_STEPS if state["pose"] is not None else self.PLACE_STEPS
            loss = self._pose_steps(state, target, index, trim, steps, normals)
        return loss, done

    # A posed body's shape is held closer to the mean: it otherwise takes up the pose's errors
    # (4 posed bodies: 22.5 mm with the rest pose's prior, 17.2 mm with 3 times, 20.0 with 8).
    POSED_PRIOR = 3.0
    POSE_STEPS = 12  # gradient steps on the pose per round (6: 18.4 degrees, 12: 15.8, 4 bodies)
    PLACE_STEPS = 3  # on the heading and translation alone, for a body in the rest pose

    @torch.no_grad()
    def _solve_shape(self, state, target, index, trim, shape_prior, normals) -> None:
        linear, constant = self.linear_model(state, index)  # (K, P, 3), (P, 3)
        model = torch.einsum("k,kpi->pi", state["coefficients"][0], linear) + constant
        model = model + state["translation"][0]
        there, keep_there, back, keep_back = target.correspondences(model, trim, normals, index)
        k = linear.shape[0]
        # Unknowns: K coefficients and the translation. Rows: model -> mesh along the mesh
        # normal (and a little along all axes), mesh -> model along all axes.
        eye = torch.eye(3).expand(len(constant), 3, 3)
        design = torch.cat([linear.permute(1, 2, 0), eye], -1)  # (P, 3, K + 3)
        normal = target.normals[there][keep_there]
        rows_there = torch.einsum("pi,pij->pj", normal, design[keep_there])
        rhs_there = (normal * (target.points[there][keep_there]
                               - constant[keep_there])).sum(-1)
        point_weight = math.sqrt(0.1)
        rows_point = point_weight * design[keep_there].flatten(0, 1)
        rhs_point = point_weight * (target.points[there][keep_there]
                                    - constant[keep_there]).flatten()
        scale = math.sqrt(len(rows_there) / max(int(keep_back.sum()), 1))
        rows_back = scale * design[back][keep_back].flatten(0, 1)
        rhs_back = scale * (target.points[keep_back] - constant[back][keep_back]).flatten()
        rows = torch.cat([rows_there, rows_point, rows_back]).double()
        rhs = torch.cat([rhs_there, rhs_point, rhs_back]).double()
        gram = rows.T @ rows
        prior = torch.zeros(k + 3, dtype=torch.float64)
        prior[:k] = shape_prior ** 2 * len(rows_there)
        solution = torch.linalg.solve(gram + torch.diag(prior), rows.T @ rhs).float()
        state["coefficients"].data.copy_(solution[:k][None])
        state["translation"].data.copy_(solution[k:][None])

    def _pose_steps(self, state, target, index, trim, steps, normals) -> float:
        optimizer = state["optimizer"]
        loss = float("inf")
        with torch.no_grad():
            fixed = target.correspondences(self.model_points(state, index), trim, normals, index)
        for _ in range(steps):
            optimizer.zero_grad()
            fit = target.fixed_loss(self.model_points(state, index), fixed)
            total = fit
            if state["pose"] is not None:
                prior = (((state["pose"][0] - self.pose_mean) / self.pose_std) ** 2).mean()
                total = fit + 1e-2 * prior
            total.backward()
            optimizer.step()
            loss = float(fit.detach())
        return loss

    def _code(self, coefficients: torch.Tensor) -> torch.Tensor:
        """The shape code whose decoding is nearest to the fitted coefficients in vertex
        space: the encoder's code, refined by a few steps."""
        with torch.no_grad():
            code = self.shape_encoder(coefficients).clone()
        code.requires_grad_()
        weight = self.coeff_std ** 2
        optimizer = torch.optim.LBFGS([code], max_iter=20, line_search_fn="strong_wolfe")

        def closure():
            optimizer.zero_grad()
            loss = (((self.shape_decoder(code) - coefficients) ** 2) * weight).sum() * 1e4
            loss.backward()
            return loss

        optimizer.step(closure)
        return code.detach()

    @torch.no_grad()
    def _starts(self, target: "Target", pose: bool | None, keep: int = 3) -> list[dict]:
        """The best few (pose, heading) starts by the chamfer distance of the mean body, in
        one batch: each candidate centred on the mesh and scaled to its spread."""
        rotations = self.candidate_rotations[:1] if pose is False else self.candidate_rotations
        index = self.subsets[0]  # the coarsest: scoring is the cost of the fit's first step
        points, heads = self.rest(torch.zeros(1, self.basis.shape[0]), index)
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
        state = {"coefficients": torch.zeros(1, self.basis.shape[0]),
                 "pose": None if pose_code is None else pose_code[None].clone().requires_grad_(),
                 "heading": torch.tensor([heading], requires_grad=True),
                 "translation": torch.zeros(1, 3)}
        with torch.no_grad():
            centre = self.model_points(state, self.subsets[1]).mean(0)
        state["translation"] = (target.coarse.mean(0) - centre)[None].clone().requires_grad_()
        params = [{"params": [state["heading"]], "lr": 0.03},
                  {"params": [state["translation"]], "lr": 0.005}]
        if state["pose"] is not None:
            params.append({"params": [state["pose"]], "lr": 0.05})
        state["optimizer"] = torch.optim.Adam(params)
        return state


class Target:
    """The mesh's surface samples, normals and k-d tree, and the symmetric loss against them."""

    def __init__(self, points: torch.Tensor, normals: torch.Tensor, coarse: int = 300):
        self.points, self.normals = points, normals
        self.tree = cKDTree(points.numpy())
        self.coarse = points[:: max(1, len(points) // coarse)]

    def start_cost(self, placed: torch.Tensor) -> torch.Tensor:
        """(B, P, 3) placed coarse model points -> (B,) chamfer distances to the mesh."""
        return _chamfer(placed, self.coarse)

    def correspondences(self, model: torch.Tensor, trim: float,
                        normals: torch.Tensor | None = None, index=None, agree: float = 0.3):
        """Nearest mesh sample of each model point and nearest model point of each sample,
        with masks that drop pairs farther than `trim` (parts missing from the mesh, or from
        a coarse model, pull nothing) or, given the model's normals, facing apart (an arm
        against the chest)."""
        detached = model.detach().numpy()
        distance, there = self.tree.query(detached)
        there = torch.from_numpy(there)
        keep_there = torch.from_numpy(distance < trim)
        distance, back = cKDTree(detached).query(self.points.numpy())
        back = torch.from_numpy(back)
        keep_back = torch.from_numpy(distance < trim)
        if normals is not None:
            keep_there &= (normals * self.normals[there]).sum(-1) > agree
            keep_back &= (normals[back] * self.normals).sum(-1) > agree
        return there, keep_there, back, keep_back

    def fixed_loss(self, model, fixed):
        there, keep_there, back, keep_back = fixed
        offset = model - self.points[there]
        plane = (offset * self.normals[there]).sum(-1)
        loss_there = (plane ** 2 + 0.1 * (offset ** 2).sum(-1))[keep_there].mean()
        loss_back = ((self.points - model[back]) ** 2).sum(-1)[keep_back].sum()
        return (loss_there + loss_back / max(int(keep_back.sum()), 1)) * 1e4  # cm^2


class KnownTarget(Target):
    """A posed mesh in the template's vertex order: model vertex i pairs with mesh vertex i,
    with no search and nothing dropped (the back direction adds nothing)."""

    def __init__(self, points: torch.Tensor, normals: torch.Tensor, coarse_index: torch.Tensor):
        self.points, self.normals = points, normals
        self.coarse = points[coarse_index]

    def start_cost(self, placed: torch.Tensor) -> torch.Tensor:
        return (placed - self.coarse).norm(dim=-1).mean(1)

    def correspondences(self, model, trim, normals=None, index=None, agree: float = 0.3):
        there = torch.arange(len(self.points)) if index is None else index
        keep = torch.ones(len(there), dtype=torch.bool)
        return (there, keep, torch.zeros(len(self.points), dtype=torch.long),
                torch.zeros(len(self.points), dtype=torch.bool))


def _chamfer(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(B, P, 3) against (Q, 3): mean nearest distances both ways, (B,)."""
    distance = torch.cdist(a, b.expand(len(a), -1, -1))
    return distance.amin(2).mean(1) + distance.amin(1).mean(1)


def _farthest(points: np.ndarray, count: int) -> np.ndarray:
    chosen = [0]
    distance = ((points - points[0]) ** 2).sum(1)
    for _ in range(count - 1):
        chosen.append(int(np.argmax(distance)))
        distance = np.minimum(distance, ((points - points[chosen[-1]]) ** 2).sum(1))
    return np.array(chosen)


def _frozen_copy(module: torch.nn.Module) -> torch.nn.Module:
    module = copy.deepcopy(module).cpu().eval()
    for parameter in module.parameters():
        parameter.requires_grad_(False)
    return module
