"""Real server processes for tests: the service (`python -m service`) and a Prometheus server.

Both listen on free loopback ports, write their output to a file (an unread pipe would fill up
and block them), are waited for with a deadline and always stopped, their whole process group
with them. Prometheus is the Debian package's binary (`./dev.sh test-tools` installs it);
without it tests are skipped, or fail when the `CI` environment variable is set, so that a CI run
never passes without a real scrape.
"""

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest
import yaml
from prometheus_client.multiprocess import MultiProcessCollector

ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def wait_until(condition: Callable[[], object], seconds: float, what: str, log: Path | None = None):
    """The first truthy value of condition() within the deadline, else an AssertionError that
    ends with the server's last output lines."""
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        try:
            value = condition()
        except httpx.TransportError:
            value = None
        if value:
            return value
        time.sleep(0.25)
    tail = "\n".join(log.read_text(errors="replace").splitlines()[-30:]) if log else ""
    raise AssertionError(f"{what}: not within {seconds:g} s\n{tail}")


@contextmanager
def process(command: list[str], log: Path, env: dict[str, str] | None = None) -> Iterator[
        subprocess.Popen]:
    with open(log, "ab") as output:
        child = subprocess.Popen(command, cwd=ROOT, env={**os.environ, **(env or {})},
                                 stdout=output, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        yield child
    finally:
        stop(child)


def stop(child: subprocess.Popen, seconds: float = 30.0) -> None:
    """SIGTERM (uvicorn stops its workers), then SIGKILL to the process group if it hangs."""
    if child.poll() is None:
        child.terminate()
        try:
            child.wait(timeout=seconds)
        except subprocess.TimeoutExpired:
            pass
    try:
        os.killpg(child.pid, signal.SIGKILL)  # workers left behind, if any
    except ProcessLookupError:
        pass
    child.wait(timeout=seconds)


@dataclass
class Service:
    url: str
    metrics_dir: Path
    log: Path
    process: subprocess.Popen


@contextmanager
def service(tmp: Path, workers: int, bundle: Path,
            extra_env: dict[str, str] | None = None) -> Iterator[Service]:
    """`python -m service` with DSPP_WORKERS=workers; its multiprocess metrics files in
    tmp/metrics, so that tests can read each worker's own counts."""
    port, metrics_dir, log = free_port(), tmp / "metrics", tmp / "service.log"
    env = {"DSPP_HOST": "127.0.0.1", "DSPP_PORT": str(port), "DSPP_WORKERS": str(workers),
           "DSPP_BUNDLE": str(bundle), "DSPP_DEVICE": "cpu", "DSPP_LOG_LEVEL": "warning",
           "PROMETHEUS_MULTIPROC_DIR": str(metrics_dir), **(extra_env or {})}
    with process([sys.executable, "-m", "service"], log, env) as child:
        yield Service(f"http://127.0.0.1:{port}", metrics_dir, log, child)


def worker_values(metrics_dir: Path, kind: str, name: str, **labels: str) -> dict[int, float]:
    """Per worker pid: the sum of the samples called name with these labels in its own
    multiprocess file (kind `histogram`, `gauge_max`, ...)."""
    values = {}
    for path in metrics_dir.glob(f"{kind}_*.db"):
        pid = int(path.stem.rsplit("_", 1)[1])
        for metric in MultiProcessCollector.merge([str(path)], accumulate=True):
            values[pid] = values.get(pid, 0.0) + sum(
                s.value for s in metric.samples
                if s.name == name and labels.items() <= s.labels.items())
    return values


def wait_until_every_worker_loaded(server: Service, workers: int, seconds: float = 240) -> None:
    """/readyz answers from whichever worker takes the connection, so one 200 says nothing of
    the others: wait until each worker's own metrics file shows the bundle loaded."""
    def loaded():
        assert server.process.poll() is None, server.log.read_text()[-2000:]
        ready = worker_values(server.metrics_dir, "gauge_max", "dspp_model_info")
        return len(ready) == workers and all(v == 1 for v in ready.values())

    wait_until(loaded, seconds, f"all {workers} workers loaded", server.log)


def prometheus_binary() -> str:
    binary = shutil.which("prometheus")
    if binary is None:
        reason = "the prometheus binary is not installed (Debian package `prometheus`)"
        if os.environ.get("CI"):
            pytest.fail(reason)
        pytest.skip(reason)
    return binary


@contextmanager
def prometheus(config_file: Path, job: str, target: str, tmp: Path) -> Iterator[str]:
    """A Prometheus server on the given config, with `job` pointed at target and scraped every
    second; yields its base URL once it is ready."""
    config = yaml.safe_load(config_file.read_text())
    config["global"]["scrape_interval"] = "1s"
    [scrape] = [s for s in config["scrape_configs"] if s["job_name"] == job]
    scrape["static_configs"] = [{"targets": [target]}]
    config_path, log, port = tmp / "prometheus.yml", tmp / "prometheus.log", free_port()
    config_path.write_text(yaml.safe_dump(config))
    command = [prometheus_binary(), f"--config.file={config_path}",
               f"--storage.tsdb.path={tmp / 'tsdb'}", f"--web.listen-address=127.0.0.1:{port}",
               "--log.level=warn"]
    url = f"http://127.0.0.1:{port}"
    with process(command, log):
        wait_until(lambda: httpx.get(f"{url}/-/ready", timeout=2).status_code == 200, 60,
                   "prometheus ready", log)
        yield url


def query(prometheus_url: str, expr: str) -> list[dict]:
    """The result vector of an instant query through Prometheus's HTTP API."""
    response = httpx.get(f"{prometheus_url}/api/v1/query", params={"query": expr}, timeout=10)
    body = response.json()
    assert response.status_code == 200 and body["status"] == "success", (expr, body)
    return body["data"]["result"]
