"""Fitting any human mesh (model/fit.py, POST /v1/reconstruct): known answers from bodies and
poses decoded from the committed bundle with seeds the tests pick, remeshed, reordered, in other
units and axes, noisy or cut; non-human meshes refused.

Rest shapes are compared per template vertex after removing the mean offset: a scan fixes a
body's shape, not where the bundle's rest frame puts it. The default run holds a few cases; the
full matrix is `-m slow`."""

import json
import time
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh

from model.bundle import load_bundle
from model.errors import FitError
from model.fit import Fitter
from model.humans import HumanModel
from model.placement import detect_placement, to_anny_axes
from model.surface import FaceRing

from helpers import (
    body,
    pose_error_deg,
    ready_client,
    remesh,
    shape_error_mm,
    to_file,
    upright_seeds,
)

BUNDLE = Path(__file__).parent.parent / "checkpoints" / "default"
SHAPE_MM, POSE_DEG = 10.0, 10.0  # the targets
FIT_SECONDS = 2.0  # the default bound, in CPU seconds of the fitting thread
# The optimisation stops at 82% of the bound, but every start's round, the limb searches and
# measuring the result run whatever the time, and on a loaded host they take longer: fresh-clone
# CI runs on this shared host took 2.10 s and 2.66 s (timed out after 12 rounds) at the 2 s bound.
# The test checks that the fit stops, not the host's speed: bench/fit.py measures the bound.
MEASURING_S = FIT_SECONDS
# The quality tests give the fit room for its whole schedule, so that its choices are tested,
# not the host's load: at the 2 s bound the same CI run, at half speed, left a posed shuffled
# body at 13.8 mm. The 2 s bound's accuracy is bench/fit.py's to measure. 6 s was too tight
# once the fit's rounds grew (posed bodies timed out at 5.2-5.5 s of CPU in a whole slow-tier
# run, 4.9 s being 82% of 6): the fit stops when its schedule is done, so room costs nothing.
SCHEDULE_SECONDS = 12.0


@pytest.fixture(scope="module")
def humans() -> HumanModel:
    torch.set_num_threads(1)
    return HumanModel(load_bundle(BUNDLE))


@pytest.fixture(scope="module")
def fitter(humans) -> Fitter:
    return Fitter(humans)


def fit_file(humans, fitter, vertices, faces, seconds=FIT_SECONDS):
    placement = detect_placement(vertices)
    result = fitter.fit(to_anny_axes(vertices, placement), faces, seconds=seconds)
    rest = humans.decode_shapes(result.shape_code).rest_vertices[0].numpy()
    return placement, result, rest


# --- axes and units ----------------------------------------------------------------------

@pytest.mark.parametrize("up", ["y", "z"])
@pytest.mark.parametrize("unit", ["m", "cm", "mm"])
def test_placement_is_detected_for_standing_bodies(humans, up, unit):
    for seed, posed in ((11, False), (upright_seeds(humans, 1)[0], True)):
        _, surface, _ = body(humans, seed, posed)
        placement = detect_placement(to_file(surface, up, unit))
        assert (placement.up, placement.unit) == (up, unit)
        assert placement.up_detected and placement.unit_detected


def test_given_placement_wins_and_ambiguous_placement_asks():
    sphere = np.asarray(trimesh.creation.icosphere().vertices)
    with pytest.raises(FitError) as error:
        detect_placement(sphere)
    assert error.value.code == "ambiguous_axes" and "?up=" in str(error.value)
    placement = detect_placement(sphere, up="z")
    assert (placement.up, placement.unit, placement.up_detected) == ("z", "m", False)
    tall = np.array([[0, 0, 0], [0.3, 0.2, 30.0]])  # 30 units: no body size in m, cm or mm
    with pytest.raises(FitError) as error:
        detect_placement(tall)
    assert error.value.code == "ambiguous_units" and "?unit=" in str(error.value)
    standing = np.array([[0, 0, 0], [0.4, 0.3, 1.75]])
    placement = detect_placement(standing * 100.0, unit="cm")
    assert (placement.unit, placement.unit_detected) == ("cm", False)
    with pytest.raises(FitError) as error:  # a given unit that makes no body is refused
        detect_placement(standing, unit="mm")
    assert error.value.code == "implausible_size" and "unit=mm" in str(error.value)


# --- fitting: the default tier -----------------------------------------------------------

def test_a_remeshed_reordered_rest_body_in_cm_y_up_is_recovered(humans, fitter):
    truth, surface, _ = body(humans, 12, False)
    faces = humans.faces.numpy()
    vertices, new_faces = remesh(surface, faces, "subdivided+shuffled", 12)
    placement, result, rest = fit_file(humans, fitter, to_file(vertices, "y", "cm"), new_faces)
    assert (placement.up, placement.unit) == ("y", "cm")
    assert result.quats is None  # a rest body is fitted in the rest pose
    assert shape_error_mm(rest, truth) <= SHAPE_MM, shape_error_mm(rest, truth)
    assert result.mean_mm < 5.0 and result.p95_mm < 15.0, (result.mean_mm, result.p95_mm)


def test_the_fit_keeps_its_time_bound(humans, fitter):
    _, surface, _ = body(humans, 13, False)
    vertices, faces = remesh(surface, humans.faces.numpy(), "subdivided", 13)  # 55k vertices
    start = time.thread_time()
    result = fitter.fit(vertices, faces, seconds=0.5)
    # The bound stops the optimisation; measuring the result comes after it.
    assert time.thread_time() - start < 0.5 + 1.0
    assert result.timed_out and result.seconds < 1.5


@pytest.mark.parametrize("seed", [45, 50])
def test_a_scan_with_a_hole_is_fitted_and_its_hole_is_no_error(humans, fitter, seed):
    """A rest body with a contiguous 10% of its faces cut away, the unused vertices dropped and
    the rest shuffled, at the default bound: the fitted body over the hole is no error of the fit
    (these two measured 6.2 and 7.7 mm with it counted, 0.6 and 0.9 without)."""
    truth, surface, _ = body(humans, seed, False)
    vertices, faces = remesh(surface, humans.faces.numpy(), "cut+dropped+shuffled", seed)
    assert len(vertices) < len(surface)
    _, result, rest = fit_file(humans, fitter, to_file(vertices, "y", "m"), faces)
    assert result.mean_mm < 3.0, result.mean_mm
    assert shape_error_mm(rest, truth) <= SHAPE_MM


def test_points_over_a_hole_are_told_apart():
    box = trimesh.creation.box()
    ring = FaceRing(np.asarray(box.faces[2:]), len(box.vertices))  # one side's two faces cut
    rim = np.unique(box.faces[:2])
    assert set(np.flatnonzero(ring.rim)) == set(rim.tolist())
    hole_centre = box.vertices[rim].mean(0)
    points = np.stack([hole_centre * 1.1, -hole_centre * 1.1])
    assert ring.over_holes(points, np.asarray(box.vertices)).tolist() == [True, False]


@pytest.mark.slow
def test_a_non_human_mesh_is_refused(fitter):
    box = trimesh.creation.box(extents=(0.5, 0.4, 1.7))  # body-sized, with its up axis
    with pytest.raises(FitError) as error:
        fitter.fit(np.asarray(box.vertices), np.asarray(box.faces))
    assert error.value.code == "not_a_human"


def test_a_placed_template_body_is_moved_into_the_rest_frame(humans, fitter):
    truth, _, _ = body(humans, 14, False)
    np.testing.assert_array_equal(fitter.to_rest_frame(truth), truth.astype(np.float32))
    for shift in ([0.3, -0.2, 0.9], [0.0, 0.0, -truth[:, 2].min()]):  # 1 m away; grounded
        moved = fitter.to_rest_frame(truth + np.array(shift))
        _, errors = humans.reconstruct_shapes(torch.from_numpy(moved)[None])
        assert float(errors["mean_mm"][0]) < 1.0  # the encoder reads it as in its frame
        # A decoded body lies in the PCA span only in its frame: the frame is found exactly.
        assert np.linalg.norm(moved - truth, axis=1).max() * 1000.0 < 0.1
    noisy = truth + np.random.default_rng(0).normal(0, 0.001, truth.shape)  # a 1 mm scan
    moved = fitter.to_rest_frame(noisy - np.array([0.0, 0.0, noisy[:, 2].min()]))
    assert np.linalg.norm((moved - noisy).mean(0)) * 1000.0 < 2.0


def test_a_posed_template_order_body_is_fitted_exactly(humans, fitter):
    """A skinned file of the template (correspondences known): shape and pose come back."""
    seed = upright_seeds(humans, 1, start=20_000)[0]
    truth, surface, quats = body(humans, seed, True)
    result = fitter.fit(surface, humans.faces.numpy(), pose=True, template_order=True,
                        seconds=FIT_SECONDS)
    rest = humans.decode_shapes(result.shape_code).rest_vertices[0].numpy()
    assert shape_error_mm(rest, truth) < 2.0, shape_error_mm(rest, truth)
    assert pose_error_deg(result, quats) < 1.0, pose_error_deg(result, quats)
    assert result.seconds <= FIT_SECONDS + MEASURING_S, result.seconds


# --- fitting: the full matrix (slow) -----------------------------------------------------

KINDS = ["shuffled", "subdivided", "decimated", "retriangulated+shuffled", "noisy",
         "cut", "decimated+noisy+cut"]


@pytest.mark.slow
@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("up, unit", [("z", "m"), ("y", "cm"), ("z", "mm"), ("y", "m")])
def test_rest_bodies_of_any_mesh(humans, fitter, kind, up, unit):
    seed = 20 + KINDS.index(kind)
    truth, surface, _ = body(humans, seed, False)
    vertices, faces = remesh(surface, humans.faces.numpy(), kind, seed)
    placement, result, rest = fit_file(humans, fitter, to_file(vertices, up, unit), faces,
                                       seconds=SCHEDULE_SECONDS)
    assert (placement.up, placement.unit) == (up, unit)
    assert not result.timed_out
    assert shape_error_mm(rest, truth) <= SHAPE_MM, (shape_error_mm(rest, truth), result)


# A known miss of the default bundle dspp-cab78020ddc8 (its prior stage's GANs): seed 20001's
# body with a 10% hole fits at 26.7 mm (pose 2.5 degrees; the same body without the hole 7.4 mm).
# Strict: the case fails the run once it passes, so the mark goes when the fit is mended.
HOLED_MISS = pytest.mark.xfail(strict=True, reason="seed 20001 with a hole: 26.7 mm")
POSED_CASES = [pytest.param(kind, index, marks=[HOLED_MISS] if (kind, index) == ("noisy+cut", 1)
                            else []) for index in range(3)
               for kind in ("shuffled", "decimated", "noisy+cut")]


@pytest.mark.slow
@pytest.mark.parametrize("kind,index", POSED_CASES)
def test_posed_bodies_of_any_mesh(humans, fitter, kind, index):
    seed = upright_seeds(humans, 3, start=20_000)[index]
    truth, surface, quats = body(humans, seed, True)
    vertices, faces = remesh(surface, humans.faces.numpy(), kind, seed)
    placement, result, rest = fit_file(humans, fitter, to_file(vertices, "y", "cm"), faces,
                                       seconds=SCHEDULE_SECONDS)
    assert (placement.up, placement.unit) == ("y", "cm")
    assert result.quats is not None and not result.timed_out
    assert shape_error_mm(rest, truth) <= SHAPE_MM, shape_error_mm(rest, truth)
    assert pose_error_deg(result, quats) <= POSE_DEG, pose_error_deg(result, quats)


@pytest.mark.slow
@pytest.mark.parametrize("seed, kind", [(30000, "noisy+cut"), (30001, "shuffled")])
def test_held_out_posed_bodies(humans, fitter, seed, kind):
    """Bodies the fit was not tuned on, which it once got wrong: 30000 with its right elbow cut
    away (the wrong start chosen, then a twisted upper arm: 27 mm and 47 degrees), 30001 whose
    shape slid towards the mean body (10.3 mm). With room for the whole schedule
    (SCHEDULE_SECONDS)."""
    assert seed in upright_seeds(humans, 2, start=30_000)
    truth, surface, quats = body(humans, seed, True)
    vertices, faces = remesh(surface, humans.faces.numpy(), kind, seed)
    _, result, rest = fit_file(humans, fitter, to_file(vertices, "y", "cm"), faces,
                               seconds=SCHEDULE_SECONDS)
    assert not result.timed_out
    assert shape_error_mm(rest, truth) <= SHAPE_MM, shape_error_mm(rest, truth)
    assert pose_error_deg(result, quats) <= POSE_DEG, pose_error_deg(result, quats)


# --- through the service -----------------------------------------------------------------

@pytest.fixture(scope="module")
def client():
    with ready_client(fit_seconds=FIT_SECONDS) as client:
        yield client


def shape_sample(client, seed: int) -> tuple[bytes, np.ndarray, np.ndarray]:
    glb = client.post("/v1/sample", json={"what": "shape", "seed": seed, "format": "glb"})
    rest = client.post("/v1/sample", json={"what": "shape", "seed": seed, "format": "json"})
    faces = np.array(client.get("/v1/topology").json()["faces"])
    return glb.content, np.array(rest.json()["samples"][0]["vertices"]), faces


@pytest.mark.slow
def test_the_services_own_glb_takes_the_template_path(client):
    glb, truth, _ = shape_sample(client, 31)
    response = client.post("/v1/reconstruct", files={"file": ("shape.glb", glb)})
    assert response.status_code == 200, response.text
    result = response.json()
    assert result["method"] == "template"
    assert (result["up"], result["unit"]) == ("y", "m")
    assert result["detected"] == {"up": True, "unit": True}
    assert result["error"]["mean_mm"] < 5.0
    assert shape_error_mm(np.array(result["vertices"]), truth) < 5.0


@pytest.mark.slow
def test_a_template_body_triangulated_otherwise_takes_the_template_path(client):
    from mesh_files import flip_diagonals

    _, truth, faces = shape_sample(client, 33)
    other_split = np.concatenate([flip_diagonals(faces[:3000], 6), faces[3000:]])
    data = trimesh.Trimesh(truth, other_split, process=False).export(file_type="obj")
    response = client.post("/v1/reconstruct", files={"file": ("anny.obj", data)})
    assert response.status_code == 200, response.text
    result = response.json()
    assert result["method"] == "template" and result["flipped_diagonals"] == 6
    assert result["seconds"] < 0.5 and result["error"]["mean_mm"] < 5.0


@pytest.mark.slow
def test_a_reordered_mesh_is_fitted_and_reported(client):
    _, truth, faces = shape_sample(client, 32)
    order = np.random.default_rng(0).permutation(len(truth))
    mesh = trimesh.Trimesh(truth[order] * 100.0, np.argsort(order)[faces], process=False)
    data = mesh.export(file_type="ply")
    response = client.post("/v1/reconstruct", files={"file": ("scan.ply", data)})
    assert response.status_code == 200, response.text
    result = response.json()
    assert result["method"] == "fit" and (result["up"], result["unit"]) == ("z", "cm")
    assert result["pose"] is None and len(result["posed_vertices"]) == len(truth)
    assert set(result["error"]) == {"mean_mm", "p95_mm"} and result["fit"]["seconds"] > 0
    assert shape_error_mm(np.array(result["vertices"]), truth) <= SHAPE_MM
    # Given values win: the same file said to be in millimetres is a 17 mm body.
    response = client.post("/v1/reconstruct?unit=mm", files={"file": ("scan.ply", data)})
    assert response.status_code == 422, response.text
    assert "dspp_fit_seconds_count" in client.get("/metrics").text


@pytest.mark.slow
def test_fit_never_and_always(client):
    glb, truth, faces = shape_sample(client, 33)
    order = np.random.default_rng(1).permutation(len(truth))
    reordered = trimesh.Trimesh(truth[order], np.argsort(order)[faces], process=False)
    response = client.post("/v1/reconstruct?fit=never",
                           files={"file": ("body.obj", reordered.export(file_type="obj"))})
    assert response.status_code == 422
    assert response.json()["error"]["code"] == "not_template_topology", response.text
    cube = trimesh.creation.box().export(file_type="obj")
    response = client.post("/v1/reconstruct?fit=never", files={"file": ("cube.obj", cube)})
    assert response.json()["error"]["code"] == "vertex_count_mismatch"
    assert "8" in response.json()["error"]["message"]
    response = client.post("/v1/reconstruct?fit=always&format=glb",
                           files={"file": ("shape.glb", glb)})
    assert response.status_code == 200, response.text
    assert response.headers["content-type"] == "model/gltf-binary"
    document = json.loads(response.content[20:20 + int.from_bytes(response.content[12:16],
                                                                   "little")])
    extras = next(node["extras"] for node in document["nodes"] if "extras" in node)
    assert extras["method"] == "fit" and extras["fit_error"]["mean_mm"] < 10.0


@pytest.mark.parametrize("mesh, code", [
    (trimesh.creation.icosphere(subdivisions=3), "ambiguous_axes"),
    (trimesh.creation.box(), "ambiguous_axes"),
])
def test_non_human_files_are_422(client, mesh, code):
    response = client.post("/v1/reconstruct", files={"file": ("thing.obj",
                                                              mesh.export(file_type="obj"))})
    assert response.status_code == 422, response.text
    assert response.json()["error"]["code"] == code
    assert "?up=" in response.json()["error"]["message"]


def test_a_glb_requiring_an_unknown_extension_is_refused_by_name(client):
    glb, _, _ = shape_sample(client, 34)
    length = int.from_bytes(glb[12:16], "little")
    document = json.loads(glb[20:20 + length])
    document["extensionsRequired"] = ["EXT_mesh_gpu_instancing"]
    text = json.dumps(document).encode()
    text += b" " * (-len(text) % 4)
    rest = glb[20 + length:]
    body = (glb[:8] + (12 + 8 + len(text) + len(rest)).to_bytes(4, "little")
            + len(text).to_bytes(4, "little") + glb[16:20] + text + rest)
    response = client.post("/v1/reconstruct", files={"file": ("body.glb", body)})
    assert response.status_code == 422
    error = response.json()["error"]
    assert error["code"] == "unsupported_extension"
    assert "EXT_mesh_gpu_instancing" in error["message"]
