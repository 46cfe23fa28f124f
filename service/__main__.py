"""python -m service (or dspp-serve): run the DSPP humans service with the DSPP_* settings."""

import argparse
import errno
import os
import socket
import sys
import tempfile
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

import uvicorn

from service.connections import PROTOCOL
from service.logs import uvicorn_log_config
from service.settings import Settings

# Not imported from service.metrics: this process must not load the metrics itself, since
# prometheus-client would open its files before the directory is ready.
MULTIPROC_DIR = "PROMETHEUS_MULTIPROC_DIR"


@contextmanager
def multiprocess_dir() -> Iterator[Path]:
    """PROMETHEUS_MULTIPROC_DIR for the workers started inside the block: the one given, emptied
    of an earlier run's files (they would add old counts), or else a temporary one that is
    removed afterwards."""
    given = os.environ.get(MULTIPROC_DIR)
    if given:
        path = Path(given)
        path.mkdir(parents=True, exist_ok=True)
        for old in path.glob("*.db"):
            old.unlink()
        yield path
        return
    with tempfile.TemporaryDirectory(prefix="dspp-metrics-") as tmp:
        os.environ[MULTIPROC_DIR] = tmp
        try:
            yield Path(tmp)
        finally:
            del os.environ[MULTIPROC_DIR]


def serve(settings: Settings) -> None:
    # JSON lines from uvicorn's own loggers too, in the supervisor of several workers as well;
    # the access line is the middleware's (service/logs.py).
    # Forwarded headers only from the proxies named: uvicorn's default trusts 127.0.0.1, so a
    # loopback client could set its own address for the rate limit and the log.
    proxies = settings.trusted_proxy_list
    uvicorn.run("service.app:app", host=settings.host, port=settings.port,
                log_level=settings.log_level, workers=settings.workers,
                log_config=uvicorn_log_config(settings.log_level), access_log=False,
                http=PROTOCOL, timeout_keep_alive=settings.keep_alive_s,
                proxy_headers=bool(proxies), forwarded_allow_ips=",".join(proxies) or None)


def port_problem(host: str, port: int) -> str | None:
    """Why the server could not listen on host:port, found before it starts: uvicorn finds out
    only after the lifespan has begun loading the bundle in a thread, and its exit then ended
    in SIGABRT ("terminate called without an active exception", rc 134)."""
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except socket.gaierror:
        return f"cannot resolve the host {host!r}"
    family, kind, proto, _, address = infos[0]
    with socket.socket(family, kind, proto) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as uvicorn binds
        try:
            sock.bind(address)
        except OSError as error:
            if error.errno == errno.EADDRINUSE:
                return f"port {port} on {host} is already in use"
            return f"cannot listen on {host}:{port} ({error.strerror})"
    return None


def startup_problem(settings: Settings) -> str | None:
    problem = port_problem(settings.host, settings.port)
    if problem is None and settings.require_bundle:
        from model.bundle import BundleError, load_bundle

        try:  # the full check (hashes, tensors, assets), on the CPU, a few seconds
            load_bundle(settings.bundle, "cpu")
        except BundleError as error:
            problem = f"DSPP_REQUIRE_BUNDLE is set and the bundle is unusable: {error}"
    return problem


def settings_help() -> str:
    """The environment variables, their defaults and descriptions, from the Settings model."""
    lines = ["settings (environment variables):"]
    for name, field in Settings.model_fields.items():
        default = field.get_default(call_default_factory=True)  # a factory's: this machine's
        default = default if default not in ("", None) else "empty"
        lines.append(f"  DSPP_{name.upper():<26} default {default}")
        if field.description:
            lines.append(f"      {field.description}")
    return "\n".join(lines)


def main(argv: Sequence[str] = ()) -> int:
    """Run the server (`argv`: the command line's arguments; only --help is known)."""
    parser = argparse.ArgumentParser(
        prog="python -m service", description=__doc__.splitlines()[0] + " It loads the bundle "
        "in the background; /readyz answers 200 once it is warm. The ASGI app is "
        "service.app:app for any other server.", epilog=settings_help(),
        formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.parse_args(list(argv))
    settings = Settings()
    problem = startup_problem(settings)
    if problem:
        print(f"error: {problem}", file=sys.stderr)
        return 1
    if not (settings.bundle / "manifest.json").exists():
        print(f"warning: no bundle at {settings.bundle}: /readyz answers 503 until one exists "
              "(`./dev.sh train` builds the data sets and trains it)")
    if settings.workers == 1 and not os.environ.get(MULTIPROC_DIR):
        serve(settings)
        return 0
    # The workers are spawned inside the block and inherit the variable: each writes its samples
    # to its own files there and /metrics in any of them adds all of them up. A directory given
    # for one worker is prepared too (prometheus-client cannot create it).
    with multiprocess_dir():
        serve(settings)
    return 0


def cli() -> int:
    """The dspp-serve console script."""
    return main(sys.argv[1:])


if __name__ == "__main__":
    sys.exit(cli())
