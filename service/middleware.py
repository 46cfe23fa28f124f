"""Request id, latency metrics and one structured log line per request; the upload size cap."""

import json
import logging
import random
import time

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.errors import error_response
from service.metrics import REQUEST_DURATION

access_log = logging.getLogger("dspp.access")


def new_request_id() -> str:
    """32 random hex digits. Not uuid4: its os.urandom is a system call, which lets go of the
    GIL, and the event loop then waits for a busy model thread to hand it back."""
    return f"{random.getrandbits(128):032x}"


class RequestMetrics:
    """Pure ASGI: sets X-Request-ID, observes dspp_http_request_duration_seconds by route
    template, and logs route, status and duration as one JSON line."""

    def __init__(self, app: ASGIApp):
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()
        headers = dict(scope.get("headers") or [])
        request_id = headers.get(b"x-request-id", b"").decode("latin-1")[:128] or new_request_id()
        status = 500

        async def send_with_id(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
                message.setdefault("headers", [])
                message["headers"] = [*message["headers"],
                                      (b"x-request-id", request_id.encode("latin-1"))]
            await send(message)

        try:
            await self.app(scope, receive, send_with_id)
        finally:
            duration = time.perf_counter() - start
            route = scope.get("route")
            template = getattr(route, "path", None) or "unmatched"
            REQUEST_DURATION.labels(template, scope["method"], str(status)).observe(duration)
            access_log.info(json.dumps({"route": template, "method": scope["method"],
                                        "status": status, "duration_ms": round(duration * 1e3, 2),
                                        "request_id": request_id}))


class BodyTooLarge(Exception):
    pass


class UploadLimit:
    """Pure ASGI: a 413 before the body is read when Content-Length is over the cap, and as soon
    as a streamed (chunked) body crosses it."""

    def __init__(self, app: ASGIApp, max_mb: float):
        self.app, self.max_mb, self.max_bytes = app, max_mb, int(max_mb * 2**20)

    def _too_large(self):
        return error_response(413, "payload_too_large",
                              f"The request body is over the {self.max_mb:g} MB upload limit.")

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        length = dict(scope.get("headers") or []).get(b"content-length")
        if length is not None and length.isdigit() and int(length) > self.max_bytes:
            await self._too_large()(scope, receive, send)
            return
        received = 0
        started = False

        async def counting_receive() -> Message:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > self.max_bytes:
                    raise BodyTooLarge
            return message

        async def tracking_send(message: Message) -> None:
            nonlocal started
            started = started or message["type"] == "http.response.start"
            await send(message)

        try:
            await self.app(scope, counting_receive, tracking_send)
        except BodyTooLarge:
            if not started:
                await self._too_large()(scope, receive, send)
