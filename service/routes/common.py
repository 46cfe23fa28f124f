"""What the routes share: turning `service.generate` outputs into HTTP responses, and
cancelling work whose client hung up (errors: service/errors.py's handlers)."""

import asyncio
import gzip
from collections.abc import Coroutine
from typing import Any, TypeVar

from fastapi import Request, Response

from service.encode import JSON_TYPE
from service.errors import ClientDisconnected
from service.formats import FORMATS, Output
from service.schemas import error_responses

GZIP_MIN_BYTES = 1024  # below, the header costs more than it saves
# Level 1: a human as JSON (495 kB) to 211 kB in 10 ms of CPU on this loaded 2-core machine;
# level 6: 192 kB for 49 ms.
GZIP_LEVEL = 1
T = TypeVar("T")


def responses(model, description: str, *errors: int) -> dict:
    """OpenAPI `responses` of a route that answers in any format: 200 as `model` (JSON) or any
    download format's media type (the registry's), and the error statuses."""
    binary = {"schema": {"type": "string", "format": "binary"}}
    downloads = {fmt.media_type: binary for fmt in FORMATS.values() if fmt.extension is not None}
    return {200: {"model": model, "content": downloads, "description": description},
            **error_responses(*errors)}


def accepts_gzip(request: Request) -> bool:
    """Whether Accept-Encoding admits gzip (`gzip;q=0` refuses it)."""
    for part in request.headers.get("accept-encoding", "").lower().split(","):
        name, _, params = part.strip().partition(";")
        if name.strip() in ("gzip", "*"):
            return params.replace(" ", "") not in ("q=0", "q=0.0", "q=0.00", "q=0.000")
    return False


def json_response(body: bytes, request: Request | None = None, headers: dict | None = None,
                  compressed: bytes | None = None) -> Response:
    """JSON bytes, gzipped when the client accepts it (`compressed`: gzipped already)."""
    headers = dict(headers or {})
    if request is not None and len(body) >= GZIP_MIN_BYTES:
        headers["Vary"] = "Accept-Encoding"
        if accepts_gzip(request):
            body = compressed or gzip.compress(body, GZIP_LEVEL, mtime=0)
            headers["Content-Encoding"] = "gzip"
    return Response(body, media_type=JSON_TYPE, headers=headers)


def output_response(output: Output, request: Request | None = None) -> Response:
    """The work's bytes: a download (Content-Disposition) or inline JSON, gzipped when
    `request` accepts it."""
    if output.filename is None:
        return json_response(output.body, request)
    return Response(output.body, media_type=output.media_type, headers={
        "Content-Disposition": f'attachment; filename="{output.filename}"'})


async def _disconnected(request: Request) -> None:
    """Returns when the client hangs up (the request body has been read: every message left
    is the disconnect)."""
    while (await request.receive())["type"] != "http.disconnect":
        pass


async def unless_disconnected(request: Request, work: Coroutine[Any, Any, T]) -> T:
    """The work's result; if the client hangs up first, the work is cancelled, so that its
    bodies leave the queue for room in flight and the next batch, and ClientDisconnected
    (499: logged, never sent) is raised. A client that times out and retries under load would
    otherwise have its abandoned requests computed all the same."""
    task = asyncio.ensure_future(work)
    watcher = asyncio.ensure_future(_disconnected(request))
    try:
        await asyncio.wait((task, watcher), return_when=asyncio.FIRST_COMPLETED)
    except asyncio.CancelledError:
        task.cancel()
        raise
    finally:
        watcher.cancel()
    if task.done():
        return task.result()
    task.cancel()
    await asyncio.wait((task,))  # let it unwind: its bodies leave the bound
    for ended in (task, watcher):  # retrieved: nobody is left to tell
        if ended.done() and not ended.cancelled():
            ended.exception()
    raise ClientDisconnected
