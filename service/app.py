"""The ASGI app, `service.app:app`: routers, the API docs, error handlers, middleware, and a
lifespan that loads the bundle in the background."""

from contextlib import asynccontextmanager

from fastapi import FastAPI
from fastapi.middleware.cors import CORSMiddleware

from service import docs, openapi
from service.errors import install_error_handlers
from service.logs import configure_logging
from service.middleware import AccessControl, RequestBody, RequestMetrics
from service.routes import health, interpolate, reconstruct, sample
from service.settings import Settings
from service.state import ServiceState

DESCRIPTION = """Random 3D humans, shapes and poses from DSPP deep priors (Hu, Shum, Mucherino,
MIG 2019), as engine-ready glTF (GLB) or JSON. Errors are `{"error": {"code", "message"}}`, with
`"errors": [...]` listing every problem when a request has several."""


def create_app(settings: Settings | None = None, load: bool = True) -> FastAPI:
    settings = settings or Settings()
    state = ServiceState(settings)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        if load:
            state.start_loading()
        yield

    # The docs pages and /openapi.json are routes of service/docs.py (assets served here).
    app = FastAPI(title="DSPP humans", version=openapi.project_version(),
                  description=DESCRIPTION, lifespan=lifespan, docs_url=None, redoc_url=None,
                  openapi_url=None, generate_unique_id_function=openapi.operation_id)
    app.state.service = state
    install_error_handlers(app)
    for module in (health, sample, reconstruct, interpolate, docs):
        openapi.add_summaries(module.router)
        app.include_router(module.router)
    openapi.install(app)
    # Outermost last: metrics and logs see every answer, CORS answers preflights before the
    # key check, and the body reader wraps the app's receive().
    app.add_middleware(RequestBody, max_mb=settings.max_upload_mb,
                       timeout_s=settings.body_timeout_s)
    if settings.api_key_list or settings.rate_limit_per_minute:
        app.add_middleware(AccessControl, keys=settings.api_key_list,
                           per_minute=settings.rate_limit_per_minute,
                           burst=settings.rate_limit_burst,
                           failures_per_minute=settings.auth_failures_per_minute)
    if settings.cors_origin_list:
        app.add_middleware(CORSMiddleware, allow_origins=settings.cors_origin_list,
                           allow_methods=["GET", "POST"],
                           allow_headers=["Authorization", "X-API-Key", "Content-Type", "Accept",
                                          "X-Request-ID"],
                           expose_headers=["X-Request-ID", "Retry-After", "Content-Disposition"])
    app.add_middleware(RequestMetrics)
    return app


configure_logging()
app = create_app()
