"""python -m service: run the server with the DSPP_* settings."""

import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import uvicorn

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
    uvicorn.run("service.app:app", host=settings.host, port=settings.port,
                log_level=settings.log_level, workers=settings.workers)


def main() -> None:
    settings = Settings()
    if not (settings.bundle / "manifest.json").exists():
        print(f"warning: no bundle at {settings.bundle}: /readyz answers 503 until one exists "
              "(`./dev.sh train` builds the data sets and trains it)")
    if settings.workers == 1:
        serve(settings)
        return
    # The workers are spawned inside the block and inherit the variable: each writes its samples
    # to its own files there and /metrics in any of them adds all of them up.
    with multiprocess_dir():
        serve(settings)


if __name__ == "__main__":
    main()
