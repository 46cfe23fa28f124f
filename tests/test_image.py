"""The image for real: built from the Dockerfile with podman (`deploy/build-image.sh`, a Debian
bookworm base made by mmdebstrap), run, and probed: readiness, the same bytes as this checkout for
a seed, the user it runs as, the health check and the size.

Slow tier. Skipped where podman (or, to make the base, mmdebstrap) is missing, unless the `CI`
environment variable is set: then a missing tool fails the test, so that CI never passes without
building the image. `DSPP_TEST_IMAGE=TAG` probes an image built before instead of building.
The build reuses podman's layer cache: unchanged sources rebuild in seconds.
"""

import json
import os
import re
import shutil
import subprocess
import uuid
from pathlib import Path

import httpx
import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.settings import Settings

from servers import free_port, wait_until

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
PODMAN = [str(ROOT / "deploy" / "podman.sh")]
TAG = "localhost/dspp-humans:test"
MAX_IMAGE_BYTES = 1.8e9  # measured 1.66 GB: torch's CPU wheel is most of it, numba's LLVM 0.18


def podman(*args: str, check: bool = True, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([*PODMAN, *args], capture_output=True, text=True, check=check,
                          timeout=timeout)


def need(tool: str) -> None:
    if shutil.which(tool) is None:
        message = f"{tool} is not installed (apt-get install podman runc mmdebstrap)"
        if os.environ.get("CI"):
            pytest.fail(message)
        pytest.skip(message)


@pytest.fixture(scope="module")
def image() -> str:
    need("podman")
    given = os.environ.get("DSPP_TEST_IMAGE")
    if given:
        return given
    if podman("image", "exists", "localhost/bookworm-python:3.11", check=False).returncode:
        need("mmdebstrap")
    build = subprocess.run([str(ROOT / "deploy" / "build-image.sh"), TAG], capture_output=True,
                           text=True, timeout=1800, check=False)
    assert build.returncode == 0, build.stdout[-3000:] + build.stderr[-3000:]
    print("\n".join(build.stdout.splitlines()[-2:]))  # the build time and the size
    return TAG


@pytest.fixture(scope="module")
def container(image, tmp_path_factory):
    """The image running on the host's network on a free port: (name, base URL)."""
    name, port = f"dspp-test-{uuid.uuid4().hex[:8]}", free_port()
    podman("run", "-d", "--name", name, "--network=host", "-e", f"DSPP_PORT={port}", image)
    base = f"http://127.0.0.1:{port}"
    try:
        def ready():
            state = podman("inspect", "--format", "{{.State.Status}}", name).stdout.strip()
            assert state == "running", f"container {state}:\n{podman('logs', name).stderr}"
            return httpx.get(f"{base}/readyz", timeout=5).status_code == 200

        wait_until(ready, 180, "the container's /readyz")
        yield name, base
    finally:
        podman("rm", "-f", "-t", "5", name, check=False)


def test_the_container_is_ready_and_samples_the_same_bytes_as_this_checkout(container):
    _, base = container
    body = {"seed": 7}
    remote = httpx.post(f"{base}/v1/sample", json=body, timeout=60)
    assert remote.status_code == 200, remote.text
    assert remote.headers["content-type"] == "model/gltf-binary"
    app = create_app(Settings(bundle=ROOT / "checkpoints" / "default", device="cpu"))
    with TestClient(app) as client:
        wait_until(lambda: client.get("/readyz").status_code == 200, 120, "the local app")
        local = client.post("/v1/sample", json=body)
    assert len(remote.content) > 100_000
    assert remote.content == local.content


def test_the_service_runs_as_user_10001(container, image):
    name, _ = container
    assert podman("exec", name, "id", "-u").stdout.strip() == "10001"
    assert podman("exec", name, "id", "-g").stdout.strip() == "10001"
    config = json.loads(podman("image", "inspect", image).stdout)[0]["Config"]
    assert config["User"] == "10001:10001"


def test_the_health_check_is_kept_and_passes(container, image):
    name, _ = container
    info = json.loads(podman("image", "inspect", image).stdout)[0]
    assert info["ManifestType"] == "application/vnd.docker.distribution.manifest.v2+json"
    check = info.get("Healthcheck") or info["Config"].get("Healthcheck") or {}  # podman, docker
    assert any("/healthz" in part for part in check.get("Test", [])), info["Config"]
    assert podman("healthcheck", "run", name, check=False).returncode == 0


def test_the_image_size(image):
    size = int(podman("image", "inspect", "--format", "{{.Size}}", image).stdout)
    print(f"image size: {size / 1e9:.2f} GB")
    assert size < MAX_IMAGE_BYTES
    history = podman("history", "--format", "{{.CreatedBy}}", image).stdout
    assert not re.search(r"COPY (data|runs|tests)\b", history)
