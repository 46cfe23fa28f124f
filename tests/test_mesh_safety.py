"""The mesh reader never trusts a file (issue 28): the named cases of the report are 422
`invalid_mesh` naming the field, within a bounded memory, and generated malformed files of every
reader end in a MeshError or a mesh, never another exception or a crash. The default tier runs a
few hundred generated files; the slow tier runs over 5,000 of them with a fixed seed, and posts
the named cases and generated files to a real two-worker service."""

import random
import time
import tracemalloc

import httpx
import pytest
from hypothesis import HealthCheck, given, seed, settings
from hypothesis import strategies as st
from malformed_meshes import NAMED_CASES, base_files, mutate, ply_declaring, stl_declaring

from service.meshes import MeshError, MeshFile, MeshLimits, read_mesh

BASES = base_files()
LIMITS = MeshLimits()


def peak_bytes(function, *args) -> int:
    tracemalloc.start()
    try:
        function(*args)
    except MeshError:
        pass
    finally:
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    return peak


@pytest.mark.parametrize("name", list(NAMED_CASES))
def test_each_named_case_is_422_naming_the_field_in_bounded_memory(name):
    data, fmt, fragment = NAMED_CASES[name]
    start = time.perf_counter()
    with pytest.raises(MeshError) as error:
        read_mesh(data, fmt, LIMITS)
    assert time.perf_counter() - start < 2.0
    assert error.value.code == "invalid_mesh" and fragment in error.value.message, \
        error.value.message
    # the bound for a rejected upload: twice its size and 200 MB
    assert peak_bytes(read_mesh, data, fmt, LIMITS) <= 2 * len(data) + 200 * 2**20


def test_the_base_files_read_and_every_format_is_covered():
    for fmt, data in BASES:
        mesh = read_mesh(data, fmt, LIMITS)
        assert isinstance(mesh, MeshFile) and len(mesh.faces) > 0, fmt
    assert {fmt for fmt, _ in BASES} == {"glb", "gltf", "obj", "ply", "stl"}


@pytest.mark.parametrize("fmt, data, fragment", [
    ("ply", ply_declaring(10**9), "1000000000 vertex"),
    ("stl", stl_declaring(400_000_000), "400000000 triangles"),
])
def test_declared_counts_over_the_limits_are_refused_before_reading(fmt, data, fragment):
    with pytest.raises(MeshError, match=fragment):
        read_mesh(data, fmt, LIMITS)


def test_the_limits_bound_what_is_read():
    fmt, data = BASES[0]
    vertices = len(read_mesh(data, fmt).vertices)
    with pytest.raises(MeshError, match="vertices read here"):
        read_mesh(data, fmt, MeshLimits(max_vertices=vertices - 1))
    with pytest.raises(MeshError, match="triangles read here"):
        read_mesh(data, fmt, MeshLimits(max_faces=10))
    for fmt, data in BASES[6:]:  # through trimesh
        with pytest.raises(MeshError, match="at most 10 |at most 10 and 10"):
            read_mesh(data, fmt, MeshLimits(max_vertices=10, max_faces=10))


def read_or_refuse(fmt: str, data: bytes) -> str:
    """'read' or the MeshError's code; any other exception fails the test."""
    try:
        mesh = read_mesh(data, fmt, LIMITS)
    except MeshError as error:
        assert error.code in ("invalid_mesh", "unsupported_extension"), error.code
        assert error.message and len(error.message) < 600
        return error.code
    assert mesh.faces.min() >= 0 and mesh.faces.max() < len(mesh.vertices)
    return "read"


CASES: dict[str, int] = {}


def check_generated(data, rng) -> None:
    fmt, valid = data.draw(st.sampled_from(BASES), label="base")
    outcome = read_or_refuse(fmt, mutate(fmt, valid, rng))
    CASES[outcome] = CASES.get(outcome, 0) + 1


GENERATED = dict(deadline=None, database=None, derandomize=False,
                 suppress_health_check=list(HealthCheck))


@seed(28)
@settings(max_examples=300, **GENERATED)
@given(data=st.data(), rng=st.randoms(use_true_random=False))
def test_generated_malformed_files_are_read_or_refused(data, rng):
    check_generated(data, rng)


@pytest.mark.slow
def test_over_5000_generated_malformed_files_are_read_or_refused():
    CASES.clear()

    @seed(2828)
    @settings(max_examples=5200, **GENERATED)
    @given(data=st.data(), rng=st.randoms(use_true_random=False))
    def run(data, rng):
        check_generated(data, rng)

    run()
    assert sum(CASES.values()) >= 5000, CASES
    assert CASES.get("invalid_mesh", 0) >= 2000 and CASES.get("read", 0) >= 200, CASES


@pytest.mark.slow
def test_a_real_service_answers_every_malformed_upload_without_a_5xx_or_a_crash(tmp_path):
    from servers import ROOT, service, wait_until_every_worker_loaded

    rng = random.Random(28)
    uploads = [(name, fmt, data) for name, (data, fmt, _) in NAMED_CASES.items()]
    uploads += [(f"generated {i}", fmt, mutate(fmt, data, rng))
                for i, (fmt, data) in enumerate(rng.choices(BASES, k=400))]
    with service(tmp_path, 2, ROOT / "checkpoints" / "default") as server:
        wait_until_every_worker_loaded(server, 2)
        statuses: dict[int, int] = {}
        with httpx.Client(base_url=server.url, timeout=60) as client:
            for name, fmt, data in uploads:
                response = client.post("/v1/reconstruct", params={"fit": "never"},
                                       files={"file": (f"upload.{fmt}", data)})
                assert response.status_code < 500, (name, response.text)
                statuses[response.status_code] = statuses.get(response.status_code, 0) + 1
        assert "died" not in server.log.read_text().lower(), server.log.read_text()[-2000:]
    assert statuses.get(422, 0) >= len(NAMED_CASES), statuses
