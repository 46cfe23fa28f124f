"""python -m service: run the server with the DSPP_* settings."""

import uvicorn

from service.metrics import multiprocess_dir
from service.settings import Settings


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
    # The workers are spawned after this and inherit the variable, so their metrics go to
    # files that /metrics in any of them adds up.
    with multiprocess_dir():
        serve(settings)


if __name__ == "__main__":
    main()
