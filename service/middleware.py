"""Pure ASGI middleware: request id, latency metrics and one structured log line per request;
the request body's size cap and read deadline; API keys and a per-key rate limit."""

import asyncio
import hmac
import json
import logging
import math
import random
import time
from collections import OrderedDict

from starlette.exceptions import HTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.errors import CLIENT_CLOSED, ClientDisconnected, error_response
from service.logs import REQUEST_ID
from service.metrics import AUTH_FAILURES, REQUEST_DURATION

access_log = logging.getLogger("dspp.access")


def new_request_id() -> str:
    """32 random hex digits. Not uuid4: its os.urandom is a system call, which lets go of the
    GIL, and the event loop then waits for a busy model thread to hand it back."""
    return f"{random.getrandbits(128):032x}"


def error_code(status: int, body: bytes) -> str | None:
    """The `error.code` of an error response's JSON body (service/errors.py writes them all)."""
    if status == CLIENT_CLOSED:
        return "client_closed"
    try:
        code = json.loads(body)["error"]["code"]
    except (ValueError, KeyError, TypeError):
        return "internal_error" if status >= 500 else None
    return code if isinstance(code, str) else None


class RequestMetrics:
    """Sets X-Request-ID and X-Content-Type-Options: nosniff, observes
    dspp_http_request_duration_seconds by route template, and logs one JSON line per request
    (docs/logs.md). A client that hung up before its body arrived is status 499."""

    ERROR_BODY_BYTES = 8192  # error bodies are short; the code is all a log line takes

    def __init__(self, app: ASGIApp):
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()
        headers = dict(scope.get("headers") or [])
        request_id = headers.get(b"x-request-id", b"").decode("latin-1")[:128] or new_request_id()
        REQUEST_ID.set(request_id)  # each request is a task of its own: no reset needed
        status, error_body = 500, b""

        async def send_with_id(message: Message) -> None:
            nonlocal status, error_body
            if message["type"] == "http.response.start":
                status = message["status"]
                message.setdefault("headers", [])
                message["headers"] = [*message["headers"],
                                      (b"x-request-id", request_id.encode("latin-1")),
                                      (b"x-content-type-options", b"nosniff")]
            elif (message["type"] == "http.response.body" and status >= 400
                  and len(error_body) < self.ERROR_BODY_BYTES):
                error_body += message.get("body", b"")
            if status != CLIENT_CLOSED:  # else nobody is there to send it to
                await send(message)

        try:
            await self.app(scope, receive, send_with_id)
        finally:
            duration = time.perf_counter() - start
            route = scope.get("route")
            template = getattr(route, "path", None) or "unmatched"
            method = scope["method"]
            REQUEST_DURATION.labels(template, method, str(status)).observe(duration)
            client = scope.get("client")
            fields = {"request_id": request_id, "method": method, "path": scope["path"][:1024],
                      "route": template, "status": status, "duration_ms": round(duration * 1e3, 2),
                      "client": client[0] if client else None,
                      "user_agent": headers.get(b"user-agent", b"").decode("latin-1")[:256]}
            if status >= 400:
                fields["error_code"] = error_code(status, error_body)
            access_log.log(logging.ERROR if status >= 500 else logging.INFO,
                           "%s %s %d", method, fields["path"], status, extra=fields)


class RequestBody:
    """The request body as the app reads it: a 413 before it is read when Content-Length is
    over the cap, and as soon as a streamed (chunked) body crosses it; a 408 when it has not
    all arrived `timeout_s` after the request began (a whole-body deadline, so a trickle of a
    byte a second cannot hold a connection); a 499 (ClientDisconnected) when the client hangs
    up first. Raised as HTTPExceptions, which FastAPI's body parsing passes on to the error
    handlers; once the body is complete, receive() is passed through untouched (the app then
    only listens for the disconnect)."""

    def __init__(self, app: ASGIApp, max_mb: float, timeout_s: float):
        self.app, self.max_mb, self.max_bytes = app, max_mb, int(max_mb * 2**20)
        self.timeout_s = timeout_s

    def too_large(self) -> HTTPException:
        return HTTPException(413, f"The request body is over the {self.max_mb:g} MB upload limit.")

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        length = dict(scope.get("headers") or []).get(b"content-length")
        if length is not None and length.isdigit() and int(length) > self.max_bytes:
            error = self.too_large()
            await error_response(413, "payload_too_large", error.detail)(scope, receive, send)
            return
        deadline = asyncio.get_running_loop().time() + self.timeout_s
        received, complete = 0, False

        async def guarded_receive() -> Message:
            nonlocal received, complete
            if complete:
                return await receive()
            try:
                async with asyncio.timeout_at(deadline):  # no task per call, as wait_for makes
                    message = await receive()
            except TimeoutError:
                raise HTTPException(408, f"The request body did not arrive within "
                                    f"{self.timeout_s:g} s.", {"Connection": "close"}) from None
            if message["type"] == "http.disconnect":
                raise ClientDisconnected
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > self.max_bytes:
                    raise self.too_large()
                complete = not message.get("more_body", False)
            return message

        await self.app(scope, guarded_receive, send)


class AccessControl:
    """API keys (`Authorization: Bearer <key>` or `X-API-Key`) and a token-bucket rate limit per
    key, or per client address without keys, on the /v1 routes; the ops routes (health,
    readiness, metrics) stay open for probes and scrapers. A missing or wrong key takes a token
    from its address's bucket of failures (`failures_per_minute`, 10 at once), so guessing keys
    gets 429 while valid keys are never slowed by it. The client address is the peer's, or what
    a trusted proxy forwarded (service/__main__.py). Buckets live in this process: with several
    workers each one allows the rate."""

    FAILURE_BURST = 10

    def __init__(self, app: ASGIApp, keys: list[str], per_minute: float, burst: int,
                 failures_per_minute: float = 10.0):
        self.app, self.keys = app, [key.encode() for key in keys]
        self.requests = TokenBuckets(per_minute, burst)
        self.failures = TokenBuckets(failures_per_minute, self.FAILURE_BURST)

    def _key(self, headers: dict[bytes, bytes]) -> bytes | None:
        auth = headers.get(b"authorization", b"")
        given = auth[7:].strip() if auth[:7].lower() == b"bearer " else headers.get(b"x-api-key")
        if given is None:
            return None
        match = None
        for key in self.keys:  # compare with every key, in constant time
            if hmac.compare_digest(key, given):
                match = key
        return match

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or not scope["path"].startswith("/v1/"):
            await self.app(scope, receive, send)
            return
        headers = dict(scope.get("headers") or [])
        address = (scope.get("client") or ("unknown",))[0].encode()
        caller = None
        if self.keys:
            caller = self._key(headers)
            if caller is None:
                wait = self.failures.retry_after(address)
                AUTH_FAILURES.labels("429" if wait else "401").inc()
                if wait:
                    response = error_response(429, "rate_limited", "Too many requests without "
                                              f"a valid API key; retry in {wait} s.",
                                              {"Retry-After": str(wait)})
                else:
                    response = error_response(401, "unauthorized", "This service needs an API "
                                              "key: send `Authorization: Bearer <key>` or "
                                              "`X-API-Key`.", {"WWW-Authenticate": "Bearer"})
                await response(scope, receive, send)
                return
        if self.requests.rate > 0:
            wait = self.requests.retry_after(caller or address)
            if wait:
                response = error_response(429, "rate_limited", "Too many requests: the limit is "
                                          f"{self.requests.rate * 60:g} a minute; retry in "
                                          f"{wait} s.", {"Retry-After": str(wait)})
                await response(scope, receive, send)
                return
        await self.app(scope, receive, send)


class TokenBuckets:
    """A token bucket per caller: `per_minute` tokens a minute, `burst` at most."""

    MAX_BUCKETS = 10_000  # least recently seen callers are forgotten beyond this

    def __init__(self, per_minute: float, burst: int):
        self.rate, self.burst = per_minute / 60.0, burst
        self.buckets: OrderedDict[bytes, tuple[float, float]] = OrderedDict()

    def retry_after(self, caller: bytes) -> int:
        """0 when the caller may go on (a token is taken), else seconds until a token."""
        now = time.monotonic()
        tokens, then = self.buckets.pop(caller, (float(self.burst), now))
        tokens = min(self.burst, tokens + (now - then) * self.rate)
        wait = 0 if tokens >= 1.0 else math.ceil((1.0 - tokens) / self.rate)
        self.buckets[caller] = (tokens - 1.0 if wait == 0 else tokens, now)
        while len(self.buckets) > self.MAX_BUCKETS:
            self.buckets.popitem(last=False)
        return wait
