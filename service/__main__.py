"""python -m service: run the server with the DSPP_* settings."""

import uvicorn

from service.settings import Settings


def main() -> None:
    settings = Settings()
    if not (settings.bundle / "manifest.json").exists():
        print(f"warning: no bundle at {settings.bundle}: /readyz answers 503 until one exists "
              "(`./dev.sh train` builds the data sets and trains it)")
    uvicorn.run("service.app:app", host=settings.host, port=settings.port,
                log_level=settings.log_level)


if __name__ == "__main__":
    main()
