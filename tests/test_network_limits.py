"""The edges of the network (issue 28): failed authentication is rate limited per address,
forwarded headers are believed only from the proxies named, and connections that send no
request (or trickle their headers) are closed, so that probes answer under a flood."""

import json
import socket
import sys
import time
from pathlib import Path

import httpx
import pytest
from fastapi.testclient import TestClient
from prometheus_client import REGISTRY

import service.__main__ as service_main
from service.app import create_app
from service.settings import Settings

DEFAULT_BUNDLE = Path(__file__).resolve().parents[1] / "checkpoints" / "default"


def test_sixty_bad_keys_a_minute_get_429_and_a_valid_key_is_not_slowed():
    app = create_app(Settings(bundle=DEFAULT_BUNDLE, api_keys="right"), load=False)
    before = REGISTRY.get_sample_value("dspp_auth_failures_total", {"status": "429"}) or 0.0
    with TestClient(app) as client:
        answers = [client.get("/v1/models", headers={"X-API-Key": f"guess{i}"})
                   for i in range(60)]
        statuses = [a.status_code for a in answers]
        assert statuses[:10] == [401] * 10 and set(statuses[10:]) == {429}, statuses
        limited = answers[-1]
        assert limited.json()["error"]["code"] == "rate_limited"
        assert 1 <= int(limited.headers["retry-after"]) <= 6
        # the right key, from the same address, at once: through to the model (not loaded)
        assert client.get("/v1/models", headers={"X-API-Key": "right"}).status_code == 503
        assert client.get("/healthz").status_code == 200
    after = REGISTRY.get_sample_value("dspp_auth_failures_total", {"status": "429"})
    assert after - before == 50


def served_with(monkeypatch, **env) -> dict:
    """The keyword arguments `python -m service` hands uvicorn under these settings."""
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    seen = {}
    monkeypatch.setattr(service_main.uvicorn, "run", lambda app, **kwargs: seen.update(kwargs))
    service_main.serve(Settings())
    return seen


def test_forwarded_headers_are_off_unless_proxies_are_named(monkeypatch):
    plain = served_with(monkeypatch)
    assert plain["proxy_headers"] is False
    proxied = served_with(monkeypatch, DSPP_TRUSTED_PROXIES="10.0.0.0/8, 192.168.1.2")
    assert proxied["proxy_headers"] is True
    assert proxied["forwarded_allow_ips"] == "10.0.0.0/8,192.168.1.2"
    assert plain["http"] == proxied["http"] == "service.connections:GuardedHttpToolsProtocol"


def test_the_connection_cap_stays_below_the_file_limit():
    import resource

    soft = resource.getrlimit(resource.RLIMIT_NOFILE)[0]
    assert 64 <= Settings().max_connections <= max(64, soft - 256)


# --- slow: real servers ---------------------------------------------------------------------

def real_service(tmp: Path, file_limit: int | None = None, **env: str):
    """One worker of `python -m service`, under an open-file limit when given."""
    from servers import free_port, process

    port, log = free_port(), tmp / "service.log"
    command = [sys.executable, "-m", "service"]
    if file_limit:
        command = ["prlimit", f"--nofile={file_limit}:{file_limit}", "--", *command]
    env = {"DSPP_HOST": "127.0.0.1", "DSPP_PORT": str(port), "DSPP_WORKERS": "1",
           "DSPP_BUNDLE": str(DEFAULT_BUNDLE), "DSPP_DEVICE": "cpu", **env}
    return f"http://127.0.0.1:{port}", port, log, process(command, log, env)


def access_clients(log: Path) -> list[str]:
    clients = []
    for line in log.read_text(errors="replace").splitlines():
        try:
            fields = json.loads(line)
        except ValueError:
            continue
        if fields.get("path") == "/v1/models":
            clients.append(fields.get("client"))
    return clients


@pytest.mark.slow
@pytest.mark.parametrize("trusted", ["", "127.0.0.1"])
def test_forged_forwarded_headers_change_neither_the_limit_nor_the_log(tmp_path, trusted):
    from servers import wait_until

    url, _, log, server = real_service(tmp_path, DSPP_RATE_LIMIT_PER_MINUTE="6",
                                       DSPP_RATE_LIMIT_BURST="2",
                                       DSPP_TRUSTED_PROXIES=trusted)
    with server:
        wait_until(lambda: httpx.get(f"{url}/readyz", timeout=5).status_code == 200, 180,
                   "ready", log)
        statuses = [httpx.get(f"{url}/v1/models", timeout=30,
                              headers={"X-Forwarded-For": f"203.0.113.{i}"}).status_code
                    for i in range(10)]
        time.sleep(0.5)  # the last access lines
    clients = access_clients(log)
    if trusted:  # a named proxy speaks: each forwarded address is a caller of its own
        assert statuses == [200] * 10, statuses
        assert clients[-10:] == [f"203.0.113.{i}" for i in range(10)]
    else:
        assert statuses.count(200) <= 3 and statuses[-1] == 429, statuses
        assert clients[-10:] == ["127.0.0.1"] * 10, clients[-10:]


def open_idle(port: int, count: int, trickle: bytes = b"") -> list[socket.socket]:
    sockets = []
    for _ in range(count):
        sock = socket.create_connection(("127.0.0.1", port), timeout=10)
        if trickle:
            sock.sendall(trickle)
        sockets.append(sock)
    return sockets


def is_closed(sock: socket.socket) -> bool:
    sock.settimeout(0.01)
    try:
        return sock.recv(1) == b""
    except TimeoutError:
        return False
    except OSError:  # reset
        return True


@pytest.mark.slow
def test_a_flood_of_idle_and_trickling_sockets_is_closed_and_healthz_answers(tmp_path):
    """Under the issue's open-file limit of 1,024: 2,000 idle and 200 header-trickling sockets.
    Each new one past the cap closes the oldest waiting one, the header timeout closes the
    rest, and /healthz answers on a new connection throughout."""
    import resource

    from servers import wait_until

    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft < 3000:
        resource.setrlimit(resource.RLIMIT_NOFILE, (min(hard, 4096), hard))
    url, port, log, server = real_service(tmp_path, file_limit=1024,
                                          DSPP_HEADER_TIMEOUT_S="3", DSPP_LOG_LEVEL="warning")
    with server:
        wait_until(lambda: httpx.get(f"{url}/readyz", timeout=5).status_code == 200, 180,
                   "ready", log)
        probes = []
        flood = []
        for _ in range(10):
            flood += open_idle(port, 200)
            flood += open_idle(port, 20, trickle=b"GET /healthz HTTP/1.1\r\nHost: x\r\n")
            probes.append(httpx.get(f"{url}/healthz", timeout=5).status_code)
        opened = time.monotonic()
        for sock in flood[-20:]:  # trickling: a header byte a second does not keep them
            sock.sendall(b"X")
        wait_until(lambda: all(is_closed(s) for s in flood), 3 + 5, "every flood socket closed",
                   log)
        closed_after = time.monotonic() - opened
        probes.append(httpx.get(f"{url}/healthz", timeout=5).status_code)
        for sock in flood:
            sock.close()
    assert probes == [200] * 11, probes
    assert closed_after <= 3 + 5
