"""Connections that cannot be held open for nothing: uvicorn's httptools protocol with a deadline
for a request's headers and a cap on a worker's open connections.

uvicorn closes a keep-alive connection that stays idle after a response (DSPP_KEEP_ALIVE_S), but
not one that never sends a request, nor one that trickles its headers a byte at a time (each
byte restarts its keep-alive timer): 2,000 such sockets stayed open for good and, with the
open-file limit at 1,024, new connections and health probes were refused. Here every connection
must complete its request's headers within DSPP_HEADER_TIMEOUT_S of opening or of its last
response, and past DSPP_MAX_CONNECTIONS a new connection closes the oldest one that is waiting
for headers, so that a probe still gets in. A request whose headers have arrived is never
closed by either rule: its body has its own deadline (service/middleware.py, RequestBody).

`python -m service` runs it (service/__main__.py); uvicorn imports it by name in each worker,
which reads its settings from the environment as the app does.
"""

import asyncio
import time
from functools import cache

from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

PROTOCOL = "service.connections:GuardedHttpToolsProtocol"


@cache
def limits() -> tuple[float, int]:
    """(header timeout in seconds, open connections at most) of this worker."""
    from service.settings import Settings

    settings = Settings()
    return settings.header_timeout_s, settings.max_connections


def closed(reason: str) -> None:
    from service.metrics import CONNECTIONS_CLOSED

    CONNECTIONS_CLOSED.labels(reason).inc()


class GuardedHttpToolsProtocol(HttpToolsProtocol):
    header_deadline: asyncio.TimerHandle | None = None
    opened_at = 0.0

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self.opened_at = time.monotonic()
        self._arm_header_deadline()
        if len(self.connections) > limits()[1]:
            self._close_oldest_waiting()

    def connection_lost(self, exc: Exception | None) -> None:
        self._disarm_header_deadline()
        super().connection_lost(exc)

    def on_headers_complete(self) -> None:
        self._disarm_header_deadline()
        super().on_headers_complete()

    def on_response_complete(self) -> None:
        super().on_response_complete()
        if not self.transport.is_closing():
            self._arm_header_deadline()  # the next request's headers, if it comes

    def waiting_for_headers(self) -> bool:
        return self.cycle is None or self.cycle.response_complete

    def _arm_header_deadline(self) -> None:
        self._disarm_header_deadline()
        self.header_deadline = self.loop.call_later(limits()[0], self._header_timeout)

    def _disarm_header_deadline(self) -> None:
        if self.header_deadline is not None:
            self.header_deadline.cancel()
            self.header_deadline = None

    def _header_timeout(self) -> None:
        self.header_deadline = None
        if self.waiting_for_headers() and not self.transport.is_closing():
            closed("header_timeout")
            self.transport.close()

    def _close_oldest_waiting(self) -> None:
        """Over the cap: the connection waiting longest for its headers goes (this one, when
        every other has a request in flight)."""
        waiting = [c for c in self.connections if isinstance(c, GuardedHttpToolsProtocol)
                   and c.waiting_for_headers() and not c.transport.is_closing()]
        oldest = min(waiting, key=lambda c: c.opened_at, default=self)
        closed("over_limit")
        oldest.transport.close()
