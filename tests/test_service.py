"""The HTTP service, through httpx against the app, on the committed default bundle."""

import json
import time
from pathlib import Path

import numpy as np
import pytest
import trimesh
from fastapi.testclient import TestClient

from service.app import create_app
from service.settings import Settings

from helpers import wait_ready

DEFAULT_BUNDLE = Path(__file__).parent.parent / "checkpoints" / "default"
OPENAPI = Path(__file__).parent.parent / "openapi" / "openapi.json"
VERTICES, FACES = 13718, 27420


def sample(client, **body):
    response = client.post("/v1/sample", json=body)
    assert response.status_code == 200, response.text
    return response


def sample_json(client, **body):
    return sample(client, format="json", **body).json()


def assert_error(response, status: int, code: str, *fragments: str):
    assert response.status_code == status, response.text
    error = response.json()["error"]
    assert error["code"] == code, error
    for fragment in fragments:
        assert fragment in error["message"], error


# --- ops routes --------------------------------------------------------------------------

def test_health_and_readiness(client):
    assert client.get("/healthz").json() == {"status": "ok"}
    ready = client.get("/readyz").json()
    assert ready["status"] == "ready" and ready["bundle_id"].startswith("dspp-")


def test_model_routes_answer_503_until_ready():
    app = create_app(Settings(bundle=DEFAULT_BUNDLE, device="cpu"), load=False)
    with TestClient(app) as client:
        assert client.get("/healthz").status_code == 200
        assert_error(client.get("/readyz"), 503, "not_ready")
        assert_error(client.post("/v1/sample", json={}), 503, "not_ready")
        assert_error(client.get("/v1/models"), 503, "not_ready")


def test_a_missing_bundle_says_so(tmp_path):
    app = create_app(Settings(bundle=tmp_path / "nothing", device="cpu"))
    with TestClient(app) as client:
        deadline = time.time() + 60  # the load runs in a thread: wait for its verdict
        while "still loading" in client.get("/readyz").text and time.time() < deadline:
            time.sleep(0.05)
        assert_error(client.get("/readyz"), 503, "not_ready", "manifest.json")


def test_models_describes_the_bundle(client):
    models = client.get("/v1/models").json()
    assert models["counts"] == {"vertices": VERTICES, "faces": FACES, "bones": 104}
    assert len(models["joints"]) == 20 and models["device"] == "cpu"
    assert "reconstruction" in models["metrics"]


def test_topology_is_cacheable(client):
    response = client.get("/v1/topology")
    topology = response.json()
    assert len(topology["faces"]) == FACES and len(topology["bones"]) == 104
    etag = response.headers["etag"]
    again = client.get("/v1/topology", headers={"If-None-Match": etag})
    assert again.status_code == 304 and again.headers["etag"] == etag


def test_every_response_carries_a_request_id(client):
    assert len(client.get("/healthz").headers["x-request-id"]) >= 16
    echoed = client.get("/healthz", headers={"X-Request-ID": "abc-123"})
    assert echoed.headers["x-request-id"] == "abc-123"
    assert client.post("/v1/sample", json={"bogus": 1}).headers["x-request-id"]


# --- sampling ----------------------------------------------------------------------------

def test_sampled_humans_as_json(client):
    document = sample_json(client, what="human", count=2, seed=5)
    assert document["model"].startswith("dspp-")
    assert [s["seed"] for s in document["samples"]] == [5, 6]
    for s in document["samples"]:
        vertices = np.array(s["vertices"])
        assert vertices.shape == (VERTICES, 3) and np.isfinite(vertices).all()
        assert vertices[:, 2].min() == pytest.approx(0.0, abs=1e-5)  # standing on the ground
        quats = np.array([j["quat"] for j in s["pose"].values()])
        assert quats.shape == (20, 4)
        np.testing.assert_allclose(np.linalg.norm(quats, axis=1), 1.0, atol=1e-5)
        assert all(len(j["euler_xyz_deg"]) == 3 for j in s["pose"].values())
        assert 1.3 < s["measurements"]["height_m"] < 2.2
        assert 30 < s["measurements"]["mass_kg"] < 200
        assert len(s["latent"]["shape"]) == 32 and len(s["latent"]["pose"]) > 0


def test_same_seed_same_bytes_and_seeds_are_per_sample(client):
    for fmt in ("glb", "json"):
        a = sample(client, what="human", count=2, seed=11, format=fmt).content
        assert a == sample(client, what="human", count=2, seed=11, format=fmt).content
    pair = sample_json(client, what="shape", count=2, seed=20)["samples"]
    alone = sample_json(client, what="shape", seed=21)["samples"][0]
    # the same human; batched matrix products may round the last float bit differently
    np.testing.assert_allclose(pair[1]["vertices"], alone["vertices"], atol=1e-6)
    assert not np.allclose(pair[0]["vertices"], pair[1]["vertices"], atol=1e-3)


def test_truncation_shrinks_the_variety(client):
    def spread(truncation):
        samples = sample_json(client, what="shape", count=8, seed=3,
                              truncation=truncation)["samples"]
        return np.std([s["latent"]["shape"] for s in samples], axis=0).mean()

    assert spread(0.2) < 0.5 * spread(1.0)


def test_shapes_are_rest_poses_and_poses_come_alone(client):
    shape = sample_json(client, what="shape", seed=1)["samples"][0]
    assert "pose" not in shape and np.array(shape["vertices"]).shape == (VERTICES, 3)
    pose = client.post("/v1/sample", json={"what": "pose", "seed": 1})  # JSON by default
    assert pose.headers["content-type"] == "application/json"
    pose = pose.json()["samples"][0]
    assert "vertices" not in pose and len(pose["pose"]) == 20
    with_body = sample_json(client, what="pose", seed=1, with_body=True)["samples"][0]
    assert np.array(with_body["vertices"]).shape == (VERTICES, 3)
    assert with_body["pose"] == pose["pose"]


def test_glb_by_default_and_by_accept(client):
    glb = client.post("/v1/sample", json={"seed": 2})
    assert glb.headers["content-type"] == "model/gltf-binary" and glb.content[:4] == b"glTF"
    as_json = client.post("/v1/sample", json={"seed": 2}, headers={"Accept": "application/json"})
    assert as_json.headers["content-type"] == "application/json"
    assert_error(client.post("/v1/sample", json={}, headers={"Accept": "text/html"}), 406,
                 "not_acceptable")


def glb_json(data: bytes) -> dict:
    length = int.from_bytes(data[12:16], "little")
    return json.loads(data[20:20 + length])


def test_glb_humans_are_skinned_and_side_by_side(client):
    document = glb_json(sample(client, what="human", count=3, seed=4).content)
    assert len(document["skins"]) == 3
    assert all(len(skin["joints"]) == 104 for skin in document["skins"])
    attributes = document["meshes"][0]["primitives"][0]["attributes"]
    # 4 influences by default, what three.js and most engines read (8 on request)
    assert {"POSITION", "NORMAL", "TEXCOORD_0", "_TEMPLATE_INDEX", "JOINTS_0",
            "WEIGHTS_0"} == set(attributes)
    # UV seams are split: more vertices than the template, mapped back by _TEMPLATE_INDEX
    assert document["accessors"][attributes["POSITION"]]["count"] > VERTICES


# --- reconstruction ----------------------------------------------------------------------

def test_reconstruct_json_shape_round_trip(client):
    shape = sample_json(client, what="shape", seed=8)["samples"][0]
    response = client.post("/v1/reconstruct", json={"what": "shape",
                                                    "vertices": shape["vertices"]})
    assert response.status_code == 200, response.text
    result = response.json()
    assert result["error"]["mean_mm"] < 5.0, result["error"]
    assert np.array(result["vertices"]).shape == (VERTICES, 3)
    assert len(result["latent"]) == 32


@pytest.mark.parametrize("what", ["shape", "human"])
def test_an_exported_glb_posted_back_reconstructs(client, what):
    glb = sample(client, what=what, seed=9, format="glb").content
    response = client.post("/v1/reconstruct",
                           files={"file": ("body.glb", glb, "model/gltf-binary")})
    assert response.status_code == 200, response.text
    assert response.json()["error"]["mean_mm"] < 5.0


def test_a_reconstruction_as_glb_is_a_rigged_human_at_rest(client):
    """The same skinned, rigged human that sample returns (issue 26), at rest when no pose
    was fitted; posted back, it reconstructs the same body."""
    shape = sample_json(client, what="shape", seed=12)["samples"][0]
    data = client.post("/v1/reconstruct?format=glb", json={
        "what": "shape", "vertices": shape["vertices"]}).content
    document = glb_json(data)
    assert len(document["skins"]) == 1 and len(document["skins"][0]["joints"]) == 104
    human = glb_json(sample(client, what="human", seed=12, format="glb").content)
    assert [n["name"] for n in document["nodes"]] == [n["name"] for n in human["nodes"]]
    bones = [document["nodes"][j] for j in document["skins"][0]["joints"]]
    assert not any("rotation" in bone for bone in bones)  # the rest pose
    again = client.post("/v1/reconstruct", files={"file": ("rigged.glb", data)})
    assert again.status_code == 200, again.text
    assert np.abs(np.array(again.json()["vertices"]) - np.array(shape["vertices"])).max() < 0.01


@pytest.mark.parametrize("fmt", ["obj", "ply", "stl"])
def test_other_mesh_formats_reconstruct(client, fmt):
    shape = sample_json(client, what="shape", seed=10)["samples"][0]
    faces = np.array(client.get("/v1/topology").json()["faces"])
    mesh = trimesh.Trimesh(np.array(shape["vertices"]), faces, process=False)
    data = mesh.export(file_type=fmt)
    data = data.encode() if isinstance(data, str) else data
    response = client.post("/v1/reconstruct", files={"file": (f"body.{fmt}", data)})
    assert response.status_code == 200, response.text
    assert response.json()["error"]["mean_mm"] < 5.0


def test_units_are_honoured(client):
    shape = sample_json(client, what="shape", seed=12)["samples"][0]
    faces = np.array(client.get("/v1/topology").json()["faces"])
    mesh = trimesh.Trimesh(np.array(shape["vertices"]) * 1000.0, faces, process=False)
    data = mesh.export(file_type="ply")
    response = client.post("/v1/reconstruct?unit=mm", files={"file": ("body.ply", data)})
    assert response.json()["error"]["mean_mm"] < 5.0


def test_reconstruct_pose(client):
    pose = sample_json(client, what="pose", seed=13)["samples"][0]["pose"]
    rotations = {joint: value["quat"] for joint, value in pose.items()}
    result = client.post("/v1/reconstruct", json={"what": "pose", "rotations": rotations}).json()
    assert result["error"]["mean_deg"] < 5.0, result["error"]
    assert set(result["error"]["per_joint_deg"]) == set(pose)


# --- interpolation -----------------------------------------------------------------------

@pytest.mark.parametrize("method", ["linear", "slerp"])
def test_interpolation_ends_are_the_decoded_endpoints(client, method):
    result = client.post("/v1/interpolate", json={"what": "shape", "start": {"seed": 1},
                                                  "end": {"seed": 2}, "steps": 5,
                                                  "method": method}).json()
    frames = result["frames"]
    assert len(frames) == 5 and frames[0]["t"] == 0.0 and frames[-1]["t"] == 1.0
    for frame, seed in ((frames[0], 1), (frames[-1], 2)):
        expected = np.array(sample_json(client, what="shape", seed=seed)["samples"][0]["vertices"])
        np.testing.assert_allclose(np.array(frame["vertices"]), expected, atol=1e-5)
    middle = np.array(frames[2]["vertices"])
    assert not np.allclose(middle, np.array(frames[0]["vertices"]), atol=1e-3)


def test_interpolate_between_latents(client):
    pose = sample_json(client, what="pose", seed=3)["samples"][0]["latent"]["pose"]
    result = client.post("/v1/interpolate", json={
        "what": "pose", "start": {"latent": pose}, "end": {"seed": 4}, "steps": 3})
    assert result.status_code == 200, result.text
    np.testing.assert_allclose(result.json()["frames"][0]["latent"]["pose"], pose, atol=1e-6)


def test_interpolation_as_glb_has_morph_targets_and_an_animation(client):
    response = client.post("/v1/interpolate", json={"what": "human", "start": {"seed": 1},
                                                    "end": {"seed": 2}, "steps": 6,
                                                    "format": "glb"})
    assert response.status_code == 200, response.text
    document = glb_json(response.content)
    targets = document["meshes"][0]["primitives"][0]["targets"]
    assert len(targets) >= 5
    assert document["animations"][0]["channels"][0]["target"]["path"] == "weights"


# --- errors ------------------------------------------------------------------------------

@pytest.mark.parametrize("body, fragment", [
    ({"bogus": 1}, "bogus"),
    ({"count": 0}, "count"),
    ({"count": 65}, "count"),
    ({"truncation": -1}, "truncation"),
    ({"seed": -3}, "seed"),
    ({"what": "dragon"}, "what"),
    ({"format": "fbx"}, "format"),
])
def test_bad_sample_requests_are_422(client, body, fragment):
    assert_error(client.post("/v1/sample", json=body), 422, "invalid_request", fragment)


def test_nan_and_infinity_are_422(client):
    for raw, code in (('{"truncation": NaN}', "invalid_request"),
                      ('{"truncation": Infinity}', "invalid_request"),
                      ("{not json", "invalid_json")):
        response = client.post("/v1/sample", content=raw,
                               headers={"Content-Type": "application/json"})
        assert response.status_code == 422, raw
        assert response.json()["error"]["code"] == code
    vertices = "[" + ",".join(["[0, 0, Infinity]"] * 3) + "]"
    response = client.post("/v1/reconstruct", content='{"what": "shape", "vertices": '
                           + vertices + "}", headers={"Content-Type": "application/json"})
    assert_error(response, 422, "invalid_request")


def test_wrong_vertex_count_says_expected_and_given(client):
    response = client.post("/v1/reconstruct", json={"what": "shape", "vertices": [[0, 0, 0]] * 10})
    assert_error(response, 422, "vertex_count_mismatch", "10", str(VERTICES))
    cube = trimesh.creation.box().export(file_type="obj")
    response = client.post("/v1/reconstruct?fit=never", files={"file": ("cube.obj", cube.encode())})
    assert_error(response, 422, "vertex_count_mismatch", "8", str(VERTICES))


def test_files_that_are_not_meshes(client):
    response = client.post("/v1/reconstruct", files={"file": ("junk.glb", b"not a glb at all")})
    assert_error(response, 422, "invalid_mesh")
    response = client.post("/v1/reconstruct", files={"file": ("notes.docx", b"PK\x03\x04")})
    assert_error(response, 415, "unsupported_media_type")
    response = client.post("/v1/reconstruct", content=b"hello",
                           headers={"Content-Type": "text/plain"})
    assert_error(response, 415, "unsupported_media_type")
    response = client.post("/v1/reconstruct", data={"other": "field"})
    assert response.status_code in (415, 422)


def test_unknown_joint_and_bad_latents(client):
    response = client.post("/v1/reconstruct", json={"what": "pose",
                                                    "rotations": {"tail": [1, 0, 0, 0]}})
    assert_error(response, 422, "unknown_joint", "tail")
    response = client.post("/v1/interpolate", json={"what": "shape", "start": {"latent": [1, 2]},
                                                    "end": {"seed": 1}})
    assert_error(response, 422, "invalid_latent", "32")
    response = client.post("/v1/interpolate", json={"start": {"seed": 1, "latent": [1]},
                                                    "end": {"seed": 2}})
    assert_error(response, 422, "invalid_request", "exactly one")
    response = client.post("/v1/interpolate", json={"start": {"seed": 1}, "end": {"seed": 2},
                                                    "steps": 1})
    assert_error(response, 422, "invalid_request", "steps")


def test_uploads_over_the_limit_are_413_before_reading_the_body():
    app = create_app(Settings(bundle=DEFAULT_BUNDLE, device="cpu", max_upload_mb=0.01))
    with TestClient(app) as client:
        wait_ready(client)
        big = b"x" * 20_000
        response = client.post("/v1/reconstruct", files={"file": ("big.obj", big)})
        assert_error(response, 413, "payload_too_large", "0.01 MB")

        def chunks():  # no Content-Length: streamed, cut off once over the cap
            for _ in range(10):
                yield b"y" * 4096

        response = client.post("/v1/reconstruct", content=chunks(),
                               headers={"Content-Type": "multipart/form-data; boundary=b"})
        assert_error(response, 413, "payload_too_large")


# --- metrics and the OpenAPI document ----------------------------------------------------

def test_metrics_after_requests(client):
    sample(client, what="human", seed=1, format="glb")
    sample(client, what="pose", seed=1, format="json")
    text = client.get("/metrics").text
    for line in [('dspp_http_request_duration_seconds_bucket{le="0.001",method="POST",'
                 'route="/v1/sample",status="200"}'),
                 'dspp_inference_seconds_count{device="cpu",network="shape",op="decode"}',
                 'dspp_inference_seconds_count{device="cpu",network="pose",op="sample"}',
                 'dspp_encode_seconds_count{format="glb"}',
                 'dspp_encode_seconds_count{format="json"}',
                 "dspp_batch_size_count"]:
        assert line in text, line
    assert 'dspp_model_info{bundle_id="dspp-' in text


def test_openapi_document_matches_the_app(client):
    committed = json.loads(OPENAPI.read_text())
    assert client.app.openapi() == committed, (
        "openapi/openapi.json is stale: regenerate it with `python -m service.write_openapi`")


@pytest.mark.slow
def test_glb_from_every_endpoint_passes_the_khronos_validator(client):
    from gltf_validator import validate_glb

    shape = sample_json(client, what="shape", seed=6)["samples"][0]
    glbs = {
        "human": sample(client, what="human", seed=6, format="glb").content,
        "humans x3": sample(client, what="human", count=3, seed=6, format="glb").content,
        "shape": sample(client, what="shape", seed=6, format="glb").content,
        "pose": sample(client, what="pose", seed=6, format="glb").content,
        "reconstruct": client.post("/v1/reconstruct?format=glb", json={
            "what": "shape", "vertices": shape["vertices"]}).content,
        "interpolate": client.post("/v1/interpolate", json={
            "what": "human", "start": {"seed": 1}, "end": {"seed": 2}, "steps": 4,
            "format": "glb"}).content,
    }
    for name, data in glbs.items():
        report = validate_glb(data)
        assert report["issues"]["numErrors"] == 0, (name, report["issues"]["messages"][:5])


def test_embedded_gltf_is_y_up_and_reconstructs(client):
    from service.gltf import to_gltf_axes

    shape = sample_json(client, what="shape", seed=14)["samples"][0]
    faces = np.array(client.get("/v1/topology").json()["faces"])
    mesh = trimesh.Trimesh(to_gltf_axes(np.array(shape["vertices"])), faces, process=False)
    files = trimesh.exchange.gltf.export_gltf(trimesh.Scene(mesh), embed_buffers=True)
    data = next(v for k, v in files.items() if k.endswith(".gltf"))
    response = client.post("/v1/reconstruct", files={"file": ("body.gltf", data)})
    assert response.status_code == 200, response.text
    assert response.json()["error"]["mean_mm"] < 5.0
