"""python -m service: run the server with the DSPP_* settings."""

import uvicorn

from service.app import settings


def main() -> None:
    if not (settings.bundle / "manifest.json").exists():
        print(f"warning: no bundle at {settings.bundle}: /readyz answers 503 until one exists "
              "(`./dev.sh train` builds the data sets and trains it)")
    uvicorn.run("service.app:app", host=settings.host, port=settings.port)


if __name__ == "__main__":
    main()
