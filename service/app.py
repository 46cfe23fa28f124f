"""The ASGI app, `service.app:app`.

Until the model routes land this serves liveness and readiness only: ready once a bundle exists.
"""

from fastapi import FastAPI
from fastapi.responses import JSONResponse

from service.settings import Settings

settings = Settings()
app = FastAPI(title="DSPP humans", version="0.1.0")


@app.get("/healthz")
def healthz() -> dict:
    return {"status": "ok"}


@app.get("/readyz")
def readyz():
    manifest = settings.bundle / "manifest.json"
    if not manifest.exists():
        return JSONResponse(status_code=503, content={"error": {
            "code": "bundle_missing",
            "message": f"No checkpoint bundle at {settings.bundle}; train one with "
                       "`./dev.sh train` or set DSPP_BUNDLE."}})
    return {"status": "ready"}
