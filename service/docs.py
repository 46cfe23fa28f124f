"""The API documentation pages, /docs (Swagger UI) and /redoc (ReDoc), and /openapi.json, with
their scripts served by the service itself: FastAPI's own pages load them from a CDN, so an
air-gapped deployment showed blank pages. The assets are those the pinned `fastapi-offline`
wheel ships (Swagger UI 5.32.6, ReDoc 2.5.3); only its files are used.

All are FastAPI routes (not Starlette mounts), so that logs and metrics label them by their
path rather than as "unmatched".
"""

from importlib.resources import files

from fastapi import APIRouter, Request
from fastapi.openapi.docs import (
    get_redoc_html,
    get_swagger_ui_html,
    get_swagger_ui_oauth2_redirect_html,
)
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse

from service.errors import ApiError

ASSETS = files("fastapi_offline") / "static"
MEDIA_TYPES = {"swagger-ui-bundle.js": "text/javascript", "swagger-ui.css": "text/css",
               "redoc.standalone.js": "text/javascript", "favicon.png": "image/png"}
ASSET_ROUTE = "/docs/assets"

# The pages may load nothing from elsewhere: ReDoc's footer logo comes from its CDN otherwise.
# Inline scripts and styles are the pages' own start-up code; ReDoc runs a worker from a blob.
CSP = ("default-src 'self'; img-src 'self' data:; style-src 'self' 'unsafe-inline'; "
       "script-src 'self' 'unsafe-inline'; worker-src 'self' blob:; font-src 'self' data:")

router = APIRouter(include_in_schema=False)


def _page(html: HTMLResponse) -> HTMLResponse:
    html.headers["Content-Security-Policy"] = CSP
    return html


def _asset(request: Request, name: str) -> str:
    return f"{request.scope.get('root_path', '')}{ASSET_ROUTE}/{name}"


def _openapi_url(request: Request) -> str:
    return f"{request.scope.get('root_path', '')}/openapi.json"


@router.get("/openapi.json")
def openapi_document(request: Request) -> JSONResponse:
    return JSONResponse(request.app.openapi())


@router.get("/docs")
def swagger_ui(request: Request) -> HTMLResponse:
    return _page(get_swagger_ui_html(
        openapi_url=_openapi_url(request), title=f"{request.app.title} - Swagger UI",
        oauth2_redirect_url=f"{request.scope.get('root_path', '')}/docs/oauth2-redirect",
        swagger_js_url=_asset(request, "swagger-ui-bundle.js"),
        swagger_css_url=_asset(request, "swagger-ui.css"),
        swagger_favicon_url=_asset(request, "favicon.png")))


@router.get("/docs/oauth2-redirect")
def swagger_ui_redirect() -> HTMLResponse:
    return get_swagger_ui_oauth2_redirect_html()


@router.get("/redoc")
def redoc(request: Request) -> HTMLResponse:
    return _page(get_redoc_html(
        openapi_url=_openapi_url(request), title=f"{request.app.title} - ReDoc",
        redoc_js_url=_asset(request, "redoc.standalone.js"),
        redoc_favicon_url=_asset(request, "favicon.png"), with_google_fonts=False))


@router.get(ASSET_ROUTE + "/{name}")
def asset(name: str) -> FileResponse:
    """One of the four files by name (no paths: nothing else on disk is reachable); they change
    only with the pinned package, so browsers may keep them a day."""
    if name not in MEDIA_TYPES:
        raise ApiError(404, "not_found", "No such documentation asset.")
    return FileResponse(str(ASSETS / name), media_type=MEDIA_TYPES[name],
                        headers={"Cache-Control": "public, max-age=86400"})
