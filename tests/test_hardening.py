"""Abuse from outside: huge numbers, malformed bodies, bad bundles, slow and abandoned uploads,
start-up failures, API keys and rate limits, and a schemathesis run (slow tier)."""

import asyncio
import io
import json
import re
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
import trimesh
from fastapi.testclient import TestClient
from prometheus_client import REGISTRY

import service.__main__ as service_main
from service.app import create_app
from service.settings import Settings

from helpers import ready_client, wait_loaded, wait_ready

ROOT = Path(__file__).parent.parent
DEFAULT_BUNDLE = ROOT / "checkpoints" / "default"
OPENAPI = ROOT / "openapi" / "openapi.json"
JSON_ROUTES = ["/v1/sample", "/v1/interpolate", "/v1/reconstruct"]


@pytest.fixture(scope="module")
def client():
    with ready_client(raise_server_exceptions=False) as client:
        yield client


@pytest.fixture(scope="module")
def shape_vertices(client) -> list:
    return client.post("/v1/sample", json={"what": "shape", "seed": 1, "format": "json"}
                       ).json()["samples"][0]["vertices"]


@pytest.fixture(scope="module")
def faces(client) -> np.ndarray:
    return np.array(client.get("/v1/topology").json()["faces"])


def error_of(response, status: int, code: str | None = None) -> dict:
    assert response.status_code == status, response.text
    error = response.json()["error"]
    if code:
        assert error["code"] == code, error
    return error


# --- 1. numbers checked where they enter, outputs before they are encoded ----------------

def interpolate(client, start, end, what="shape", fmt="json"):
    return client.post("/v1/interpolate", json={"what": what, "start": start, "end": end,
                                                "format": fmt})


@pytest.mark.parametrize("fmt", ["json", "glb"])
def test_finite_but_huge_latents_are_422_not_500_or_null(client, fmt):
    error = error_of(interpolate(client, {"latent": [1e300] * 32}, {"seed": 1}, fmt=fmt), 422,
                     "invalid_request")
    assert "at most 3.40282e+38" in error["message"]
    error_of(interpolate(client, {"latent": [1e38] * 32}, {"latent": [1e38] * 32}, fmt=fmt),
             422, "out_of_range")
    # The pose decoder orthonormalises whatever it gets: a 200 here must be finite, else 422.
    response = interpolate(client, {"latent": [1e38] * 24}, {"latent": [-1e38] * 24}, "pose",
                           fmt)
    if response.status_code == 200 and fmt == "json":
        assert "null" not in response.text and "NaN" not in response.text
    elif response.status_code != 200:
        error_of(response, 422, "out_of_range")


@pytest.mark.parametrize("fmt", ["json", "glb"])
def test_a_glb_position_of_3e38_is_422(client, shape_vertices, faces, fmt):
    vertices = np.array(shape_vertices)
    vertices[0] = [3e38, 0, 0]
    glb = trimesh.Trimesh(vertices, faces, process=False).export(file_type="glb")
    response = client.post(f"/v1/reconstruct?format={fmt}", files={"file": ("a.glb", glb)})
    # refused before the encoder sees it: the body has no human extent (axes) or overflows
    assert error_of(response, 422)["code"] in {"out_of_range", "ambiguous_axes"}


def test_a_vertex_infinite_as_float32_is_422(client, shape_vertices, faces):
    vertices = [list(v) for v in shape_vertices]
    vertices[0] = [1e39, 0, 0]  # finite as a float64
    response = client.post("/v1/reconstruct", json={"what": "shape", "vertices": vertices})
    assert "shape.vertices.0.0" in error_of(response, 422, "invalid_request")["message"]
    obj = ("".join(f"v {x} {y} {z}\n" for x, y, z in vertices)
           + "".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in faces)).encode()
    response = client.post("/v1/reconstruct", files={"file": ("a.obj", obj)})
    error_of(response, 422, "out_of_range")


def test_quaternion_norms_cannot_overflow(client):
    from service.routes.reconstruct import pose_quaternions

    response = client.post("/v1/reconstruct", json={"what": "pose",
                                                    "rotations": {"head": [1e308, 1e308, 0, 0]}})
    error_of(response, 422, "invalid_request")
    quats = pose_quaternions({"head": [3e38, 3e38, 0, 0]}, ["root", "head"])
    assert np.allclose(quats[1], [2**-0.5, 2**-0.5, 0, 0])
    with pytest.raises(Exception, match="zero"):
        pose_quaternions({"head": [1e-300, 0, 0, 0]}, ["head"])


def test_require_finite_sees_nan_and_inf_through_the_fast_path():
    import torch

    from model.errors import OutOfRange
    from service.checks import require_finite

    require_finite("x", torch.ones(3), np.ones(2), None, torch.empty(0))
    for bad in (torch.tensor([1.0, float("nan")]), torch.tensor([float("-inf"), 0.0]),
                np.array([1e39])):
        with pytest.raises(OutOfRange):
            require_finite("x", bad)


# --- 6. the JSON contract --------------------------------------------------------------------

@pytest.mark.parametrize("path", ["/v1/sample", "/v1/interpolate"])
@pytest.mark.parametrize("headers, body", [
    ({"Content-Type": "text/plain"}, b'{"what": "pose"}'),
    ({"Content-Type": "application/x-www-form-urlencoded"}, b"what=pose"),
    ({}, b'{"what": "pose"}'),
    ({"Content-Type": "multipart/form-data; boundary=x"}, b"--x--\r\n"),
    ({"Content-Type": "text/plain"}, b"\xff\xfe"),
])
def test_non_json_bodies_are_415(client, path, headers, body):
    error_of(client.post(path, content=body, headers=headers), 415, "unsupported_media_type")


@pytest.mark.parametrize("path", JSON_ROUTES)
@pytest.mark.parametrize("body", [b"\xff\xfe{", b"{not json", b'{"what": "pose"', b"\x00"])
def test_bytes_that_do_not_parse_are_422_everywhere(client, path, body):
    error = error_of(client.post(path, content=body,
                                 headers={"Content-Type": "application/json"}), 422,
                     "invalid_json")
    assert error["message"] == "The request body is not valid JSON (UTF-8)."


@pytest.mark.parametrize("content_type, body", [
    ("multipart/form-data", b"--x\r\n"),
    ("multipart/form-data; boundary=x", b"--x\r\nContent-Disposition: form-data\r\n\r\n"),
])
def test_multipart_that_does_not_parse_is_422(client, content_type, body):
    response = client.post("/v1/reconstruct", content=body, headers={"Content-Type": content_type})
    assert response.status_code == 422, response.text
    assert response.json()["error"]["code"] == "invalid_multipart"


@pytest.mark.parametrize("body, field", [
    ({"what": "pose", "count": "3"}, "count"),
    ({"what": "pose", "with_body": 0}, "with_body"),
    ({"what": "pose", "seed": False}, "seed"),
    ({"what": "pose", "seed": "7"}, "seed"),
    ({"what": "pose", "truncation": "1.0"}, "truncation"),
    ({"what": "pose", "count": 2.5}, "count"),
])
def test_types_are_strict(client, body, field):
    error = error_of(client.post("/v1/sample", json={**body, "format": "json"}), 422,
                     "invalid_request")
    assert error["errors"][0]["field"] == field


def test_integral_floats_are_integers(client):
    response = client.post("/v1/sample", json={"what": "pose", "seed": 5.0, "count": 2.0,
                                               "format": "json"})
    assert response.status_code == 200
    assert [s["seed"] for s in response.json()["samples"]] == [5, 6]


def test_every_validation_error_in_one_response(client):
    error = error_of(client.post("/v1/sample", json={"what": "x", "count": 0, "bogus": 1,
                                                     "truncation": "big"}), 422)
    fields = sorted(e["field"] for e in error["errors"])
    assert fields == ["bogus", "count", "truncation", "what"]
    assert (error["code"], error["message"]) == (error["errors"][0]["code"],
                                                 error["errors"][0]["message"])
    error = error_of(client.post("/v1/reconstruct", json={"what": "pose", "rotations": {
        "head": [1, 0], "neck01": ["a", 0, 0, 0]}}), 422)
    assert len(error["errors"]) == 2


def test_seeds_stay_within_the_maximum(client):
    top = 2**53 - 1  # exact in every JSON parser
    response = client.post("/v1/sample", json={"what": "pose", "seed": top - 63, "count": 64,
                                               "format": "json"})
    assert response.json()["samples"][-1]["seed"] == top
    error = error_of(client.post("/v1/sample", json={"what": "pose", "seed": top - 62,
                                                     "format": "json"}), 422)
    assert f"at most {top - 63}" in error["message"]
    document = json.loads(OPENAPI.read_text())
    seed = document["components"]["schemas"]["SampleRequest"]["properties"]["seed"]["anyOf"][0]
    assert seed["maximum"] == top - 63


def test_openapi_has_no_dangling_references_and_a_schema_for_every_200():
    document = json.loads(OPENAPI.read_text())
    references = set(re.findall(r'"\$ref": "([^"]+)"', json.dumps(document)))
    schemas = document["components"]["schemas"]
    assert references and all(r.startswith("#/components/schemas/")
                              and r.rsplit("/", 1)[1] in schemas for r in references)
    for path, operations in document["paths"].items():
        for method, operation in operations.items():
            ok = operation["responses"]["200"]
            assert any(c.get("schema") for c in ok.get("content", {}).values()), (method, path)
            if method == "post":
                assert {"401", "408", "413", "415", "422", "429", "503"} <= set(
                    operation["responses"]), path


ABSOLUTE_PATH = re.compile(r"(^|[\s'\"(])/(tmp|work|home|root|usr|var|data)\b")


def test_error_messages_name_no_local_paths_and_no_library_text(client, tmp_path):
    for name in ("nothing", "empty"):
        (tmp_path / "empty").mkdir(exist_ok=True)
        app = create_app(Settings(bundle=tmp_path / name, device="cpu"))
        with TestClient(app) as other:
            message = wait_loaded(other)["error"]["message"]
        assert "manifest.json: file missing" in message and str(tmp_path) not in message
    for filename, data in (("a.glb", b"glTF\x02\x00\x00\x00" + b"\x00" * 40),
                           ("a.ply", b"ply\nformat ascii 1.0\nelement vertex 3\nend_header\n1 2\n"),
                           ("a.obj", b"v 1 2\nf 1 2 3 4 5\n"), ("a.stl", b"solid\x00\xff"),
                           ("a.gltf", b'{"asset": {"version": "2.0"}, "meshes": [{}]}')):
        response = client.post("/v1/reconstruct", files={"file": (filename, data)})
        error = error_of(response, 422)
        assert "'" not in error["message"].replace(f"'{filename}'", ""), error
        assert "object" not in error["message"] and "index" not in error["message"], error


def test_models_reports_the_integrity_check_and_no_local_paths(client):
    models = client.get("/v1/models").json()
    assert models["integrity"]["passed"] is True
    assert models["integrity"]["format_version"] in (1, 2)  # 1: the committed one, until retrained
    text = json.dumps(models)
    assert "data/shapes" not in text and "runs/" not in text and not ABSOLUTE_PATH.search(text)


def test_responses_say_nosniff(client):
    for response in (client.get("/healthz"), client.post("/v1/sample", json={"bogus": 1}),
                     client.get("/nowhere")):
        assert response.headers["x-content-type-options"] == "nosniff"


# --- 2. bundles refused with one line, any loader failure reported ------------------------

def test_a_corrupted_bundle_is_refused_and_readyz_says_which_file(tmp_path):
    bundle = tmp_path / "bundle"
    shutil.copytree(DEFAULT_BUNDLE, bundle)
    data = bytearray((bundle / "weights.safetensors").read_bytes())
    data[len(data) // 2] ^= 0x80  # one sign bit
    (bundle / "weights.safetensors").write_bytes(bytes(data))
    with TestClient(create_app(Settings(bundle=bundle, device="cpu"))) as client:
        message = wait_loaded(client)["error"]["message"]
    assert message.startswith("The model is not ready: weights.safetensors:"), message
    assert str(tmp_path) not in message


def test_any_exception_while_loading_reaches_readyz(tmp_path, monkeypatch):
    import service.state as state_module

    def broken(*args, **kwargs):
        raise KeyError("faces")

    monkeypatch.setattr(state_module, "load_bundle", broken)
    with TestClient(create_app(Settings(bundle=DEFAULT_BUNDLE, device="cpu"))) as client:
        error = wait_loaded(client, 10)["error"]
    assert error["code"] == "not_ready" and "KeyError" in error["message"]


# --- 4. bodies that do not arrive, clients that leave --------------------------------------

def asgi_call(app, path: str, messages: list[dict], headers: list | None = None) -> list[dict]:
    """Call the ASGI app with a receive() that yields `messages` and then never returns; the
    messages the app sent."""
    sent = []

    async def main():
        queue = list(messages)

        async def receive():
            if queue:
                return queue.pop(0)
            await asyncio.Event().wait()  # the rest of the body never comes

        async def send(message):
            sent.append(message)

        scope = {"type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1",
                 "method": "POST", "scheme": "http", "path": path, "raw_path": path.encode(),
                 "query_string": b"", "root_path": "", "client": ("127.0.0.1", 5000),
                 "server": ("127.0.0.1", 8000),
                 "headers": headers or [(b"content-type", b"application/json"),
                                        (b"content-length", b"1000")]}
        await asyncio.wait_for(app(scope, receive, send), 10)

    asyncio.run(main())
    return sent


def status_count(route: str, status: str) -> float:
    return REGISTRY.get_sample_value("dspp_http_request_duration_seconds_count",
                                     {"route": route, "method": "POST", "status": status}) or 0.0


@pytest.fixture(scope="module")
def impatient_app():
    """A loaded app that waits 0.3 s for a request body."""
    app = create_app(Settings(bundle=DEFAULT_BUNDLE, device="cpu", body_timeout_s=0.3))
    with TestClient(app) as client:
        wait_ready(client)
        yield app


@pytest.mark.parametrize("path", JSON_ROUTES)
def test_a_body_that_does_not_arrive_in_time_is_408(impatient_app, path):
    started = time.perf_counter()
    sent = asgi_call(impatient_app, path, [{"type": "http.request", "body": b'{"wh',
                                            "more_body": True}])
    assert time.perf_counter() - started < 3
    start = sent[0]
    assert start["status"] == 408 and (b"connection", b"close") in start["headers"]
    assert b"request_timeout" in sent[1]["body"]


@pytest.mark.parametrize("path, content_type", [
    ("/v1/sample", b"application/json"), ("/v1/reconstruct", b"multipart/form-data; boundary=b"),
    ("/v1/reconstruct", b"application/json")])
def test_a_client_that_hangs_up_is_499_in_metrics_and_nothing_is_sent(impatient_app, path,
                                                                      content_type, caplog):
    before = status_count(path, "499"), status_count(path, "500")
    sent = asgi_call(impatient_app, path,
                     [{"type": "http.request", "body": b"--b\r\n", "more_body": True},
                      {"type": "http.disconnect"}],
                     [(b"content-type", content_type), (b"content-length", b"1000")])
    assert sent == []
    assert status_count(path, "499") == before[0] + 1 and status_count(path, "500") == before[1]
    assert "Traceback" not in caplog.text


def test_a_streamed_body_over_the_cap_is_413_on_json_routes_too():
    app = create_app(Settings(bundle=DEFAULT_BUNDLE, max_upload_mb=0.001), load=False)
    chunk = {"type": "http.request", "body": b" " * 800, "more_body": True}
    sent = asgi_call(app, "/v1/sample", [chunk, chunk],
                     [(b"content-type", b"application/json")])
    assert sent[0]["status"] == 413


# --- 7. API keys, rate limit, CORS ---------------------------------------------------------

def test_api_keys_are_needed_on_the_model_routes_only():
    app = create_app(Settings(bundle=DEFAULT_BUNDLE, api_keys="k1, k2"), load=False)
    with TestClient(app) as client:
        response = client.post("/v1/sample", json={})
        error_of(response, 401, "unauthorized")
        assert response.headers["www-authenticate"] == "Bearer"
        error_of(client.get("/v1/models", headers={"Authorization": "Bearer nope"}), 401)
        # a right key gets through to the model (not loaded here: 503)
        error_of(client.get("/v1/models", headers={"Authorization": "Bearer k1"}), 503)
        error_of(client.post("/v1/sample", json={}, headers={"X-API-Key": "k2"}), 503)
        assert client.get("/healthz").status_code == 200
        assert client.get("/metrics").status_code == 200


def test_a_key_over_its_rate_gets_429_with_retry_after():
    app = create_app(Settings(bundle=DEFAULT_BUNDLE, api_keys="a,b", rate_limit_per_minute=6,
                              rate_limit_burst=2), load=False)
    with TestClient(app) as client:
        statuses = [client.get("/v1/models", headers={"X-API-Key": "a"}).status_code
                    for _ in range(3)]
        assert statuses == [503, 503, 429]
        limited = client.get("/v1/models", headers={"X-API-Key": "a"})
        assert limited.json()["error"]["code"] == "rate_limited"
        assert 1 <= int(limited.headers["retry-after"]) <= 10
        assert client.get("/v1/models", headers={"X-API-Key": "b"}).status_code == 503


def test_cors_is_off_by_default_and_follows_the_setting():
    preflight = {"Origin": "https://game.example", "Access-Control-Request-Method": "POST"}
    with TestClient(create_app(Settings(bundle=DEFAULT_BUNDLE), load=False)) as client:
        response = client.options("/v1/sample", headers=preflight)
        assert "access-control-allow-origin" not in response.headers
    app = create_app(Settings(bundle=DEFAULT_BUNDLE, cors_origins="https://game.example"),
                     load=False)
    with TestClient(app) as client:
        response = client.options("/v1/sample", headers=preflight)
        assert response.headers["access-control-allow-origin"] == "https://game.example"
        response = client.get("/healthz", headers={"Origin": "https://other.example"})
        assert "access-control-allow-origin" not in response.headers


# --- 5. start-up failures ----------------------------------------------------------------------

def run_main(monkeypatch, capsys, **env) -> tuple[int, str]:
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    monkeypatch.setattr(service_main, "serve", lambda settings: pytest.fail("server started"))
    code = service_main.main()
    return code, capsys.readouterr().err


def test_a_port_in_use_is_exit_1_with_one_line(monkeypatch, capsys):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        code, err = run_main(monkeypatch, capsys, DSPP_PORT=str(port), DSPP_HOST="127.0.0.1")
    assert code == 1 and err == f"error: port {port} on 127.0.0.1 is already in use\n"


def test_an_unusable_bundle_with_require_bundle_is_exit_1(monkeypatch, capsys, tmp_path):
    bundle = tmp_path / "bundle"
    shutil.copytree(DEFAULT_BUNDLE, bundle)
    (bundle / "assets.safetensors").write_bytes(b"\x00" * 100)
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    code, err = run_main(monkeypatch, capsys, DSPP_PORT=str(port), DSPP_REQUIRE_BUNDLE="1",
                         DSPP_BUNDLE=str(bundle))
    assert code == 1 and err.count("\n") == 1 and "assets.safetensors" in err, err


# --- 8. a corpus of malformed inputs ---------------------------------------------------------

def malformed_corpus(vertices: list, faces: np.ndarray) -> list[tuple[str, str, dict]]:
    """(method, path, httpx request arguments), over a hundred of them."""
    corpus = []
    json_type = {"Content-Type": "application/json"}
    for path in ("/v1/sample", "/v1/interpolate", "/v1/reconstruct"):
        for raw in (b"", b"null", b"[]", b"1", b'"x"', b"{}", b"{", b"\xef\xbb\xbf{}",
                    b'{"what": null}', b"{" * 5000 + b"}" * 5000, b'{"a":' * 50 + b"1" + b"}" * 50,
                    b"NaN", b'{"what": "shape", "vertices": 1}', b"\x00\x01\x02"):
            corpus.append(("POST", path, {"content": raw, "headers": json_type}))
    numbers = [1e308, -1e308, 3.5e38, 1e38, -1e38, 1e-320, 0.0, -0.0, 2**64, -(2**64)]
    for value in numbers:
        corpus += [
            ("POST", "/v1/sample", {"json": {"truncation": value}}),
            ("POST", "/v1/sample", {"json": {"seed": value}}),
            ("POST", "/v1/interpolate", {"json": {"what": "shape",
                                                  "start": {"latent": [value] * 32},
                                                  "end": {"seed": 0}, "format": "glb"}}),
            ("POST", "/v1/interpolate", {"json": {"what": "pose", "method": "slerp",
                                                  "start": {"latent": [value] * 24},
                                                  "end": {"latent": [-value] * 24}}}),
            ("POST", "/v1/reconstruct", {"json": {"what": "pose",
                                                  "rotations": {"head": [value, value, 0, 0]}}}),
        ]
    for value in (3e38, 1e30, 1e10):
        scaled = (np.array(vertices) * value).tolist()
        corpus.append(("POST", "/v1/reconstruct", {"json": {"what": "shape",
                                                            "vertices": scaled}}))
        glb = trimesh.Trimesh(np.array(vertices) * value, faces, process=False).export(
            file_type="glb")
        corpus.append(("POST", "/v1/reconstruct?format=glb", {"files": {"file": ("a.glb", glb)}}))
    for filename, data in (("a.glb", b"glTF" + b"\xff" * 20), ("a.obj", b"v nan nan nan\n"),
                           ("a.obj", b"v inf 0 0\nf 1 1 1\n"), ("a.ply", b"ply\n"),
                           ("a.stl", b"\x00" * 84), ("a.gltf", b"{}"), ("a", b"data"),
                           ("a.gltf", b'{"buffers": [{"uri": "file:///etc/passwd"}]}')):
        corpus.append(("POST", "/v1/reconstruct", {"files": {"file": (filename, data)}}))
    corpus += [("POST", "/v1/reconstruct", {"data": {"file": "text, not a file"}}),
               ("POST", "/v1/reconstruct?up=x&unit=km", {"json": {}}),
               ("POST", "/v1/reconstruct?format=glb", {"json": {"what": "pose",
                                                                "rotations": {}}}),
               ("GET", "/v1/sample", {}), ("PUT", "/v1/models", {}), ("GET", "/v1/%00", {}),
               ("POST", "/v1/sample", {"json": {"what": "pose"},
                                       "headers": {"Accept": "image/png"}})]
    return corpus


def non_finite_content(response) -> bool:
    if response.headers.get("content-type", "").startswith("model/gltf-binary"):
        mesh = trimesh.load(io.BytesIO(response.content), file_type="glb", process=False)
        return not all(np.isfinite(g.vertices).all() for g in mesh.geometry.values())
    text = response.text
    return "null" in text or "NaN" in text or "Infinity" in text


def test_a_malformed_corpus_gets_no_5xx_and_no_non_finite_200(client, shape_vertices, faces):
    corpus = malformed_corpus(shape_vertices, faces)
    assert len(corpus) >= 100
    statuses = {}
    for method, path, kwargs in corpus:
        response = client.request(method, path, **kwargs)
        statuses[response.status_code] = statuses.get(response.status_code, 0) + 1
        assert response.status_code < 500, (method, path, response.text[:300])
        if response.status_code == 200:
            assert not non_finite_content(response), (method, path)
    assert statuses.get(200, 0) >= 5 and statuses.get(422, 0) >= 50, statuses


# --- slow: real servers --------------------------------------------------------------------

def start_service(tmp: Path, **env: str):
    from servers import service

    return service(tmp, 1, DEFAULT_BUNDLE, env)


@pytest.mark.slow
def test_a_port_in_use_ends_the_real_process_with_exit_1(tmp_path):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        result = subprocess.run([sys.executable, "-m", "service"], cwd=ROOT, capture_output=True,
                                text=True, timeout=60, check=False,
                                env={"PATH": "/usr/bin:/bin", "DSPP_PORT": str(port)})
    assert result.returncode == 1, (result.returncode, result.stderr)
    assert result.stderr.strip().count("\n") == 0 and "already in use" in result.stderr
    assert "startup complete" not in result.stdout + result.stderr


@pytest.mark.slow
def test_200_abandoned_uploads_count_no_server_error(tmp_path):
    from servers import wait_until

    with start_service(tmp_path, DSPP_BODY_TIMEOUT_S="2") as server:
        wait_until(lambda: httpx.get(f"{server.url}/readyz", timeout=2).status_code == 200, 120,
                   "ready", server.log)
        host, port = server.url.removeprefix("http://").split(":")
        multipart = (b'--b\r\nContent-Disposition: form-data; name="file"; filename="a.obj"'
                     b"\r\n\r\nv 0 0 0\n")
        for i in range(200):  # headers and a well-formed start of the body, then a hang-up
            with socket.create_connection((host, int(port))) as sock:
                path = ("/v1/sample", "/v1/interpolate", "/v1/reconstruct")[i % 3]
                kind, body = (("multipart/form-data; boundary=b", multipart) if i % 6 == 5
                              else ("application/json", b'{"what": '))
                sock.sendall(f"POST {path} HTTP/1.1\r\nHost: x\r\nContent-Type: {kind}\r\n"
                             "Content-Length: 5000\r\n\r\n".encode() + body)
        slow = []
        for _ in range(5):  # and a few that hold on without sending the rest
            sock = socket.create_connection((host, int(port)))
            sock.sendall(b"POST /v1/sample HTTP/1.1\r\nHost: x\r\nContent-Type: application/json"
                         b"\r\nContent-Length: 100\r\n\r\n{")
            slow.append(sock)
        answers = []
        for sock in slow:
            sock.settimeout(10)
            answers.append(sock.recv(200).split(b"\r\n")[0])
            sock.close()
        assert answers == [b"HTTP/1.1 408 Request Timeout"] * 5

        def counts():
            text = httpx.get(f"{server.url}/metrics", timeout=5).text
            found = {}
            for labels, value in re.findall(
                    r"dspp_http_request_duration_seconds_count\{([^}]*)\} (\S+)", text):
                if 'route="/v1/' in labels:  # not the 503s of waiting for /readyz
                    status = re.search(r'status="(\d+)"', labels).group(1)
                    found[status] = found.get(status, 0) + float(value)
            return found if found.get("499", 0) >= 200 else None

        found = wait_until(counts, 30, "200 disconnects counted", server.log)
        assert found["499"] == 200 and found["408"] == 5
        assert not any(s.startswith("5") for s in found), found
        assert "Traceback" not in server.log.read_text()


@pytest.mark.slow
def test_schemathesis_with_all_checks_finds_nothing(tmp_path):
    from servers import wait_until

    with start_service(tmp_path) as server:
        wait_until(lambda: httpx.get(f"{server.url}/readyz", timeout=2).status_code == 200, 120,
                   "ready", server.log)
        result = subprocess.run(
            [sys.executable, "-m", "schemathesis.cli", "--config-file",
             str(ROOT / "tests" / "schemathesis.toml"), "run", str(OPENAPI), "--url", server.url,
             "--checks", "all", "--max-examples", "2000", "--workers", "2", "--seed", "14",
             # Conformance, not speed: 59 Draco-compressed humans took over the default 10 s
             # (a read timeout), 34 of them 10.4 s (the response-time check), at a load of 6
             # on the shared 2 cores
             "--request-timeout", "120", "--max-response-time", "120",
             "--generation-database", "none", "--no-color"],
            capture_output=True, text=True, timeout=3000, check=False, cwd=tmp_path)
        output = result.stdout + result.stderr
        generated = re.search(r"(\d+) generated, (\d+) passed", output)
        print(generated.group(0) if generated else output[-2000:])
        assert result.returncode == 0 and generated, output[-3000:]
        # A real run, not a few cases: seed 14 generates 4,533 on the merged schema of issues 15
        # and 16 (6,527 before the named bodies and the batching changes)
        assert int(generated.group(1)) == int(generated.group(2)) >= 4000, generated.group(0)
        assert "Traceback" not in server.log.read_text()
