"""Bounded work in flight, counted in bodies (a count=64 request weighs 64 single ones).

Past the bound a request waits, first come first served, up to a timeout, then gets 503 with
`Retry-After`. Waiting happens on the event loop (no thread is held), so /healthz and /metrics,
which never pass through here, answer at once however long the queue.
"""

import asyncio
import collections
import ctypes
import ctypes.util
import math
from contextlib import asynccontextmanager

from service.metrics import BODIES_IN_FLIGHT, BODIES_LIMIT, BODIES_WAITING, OVERLOADED

TRIM_AFTER_BODIES = 64
# Idle this long after bulk work, a worker hands its freed heap back. Not at once: a client
# sending count=64 files back to back would pay the page faults of fresh memory on every file
# (bench/lod.py: a lod=0 crowd took 43-51 ms from a trimmed heap against 25-31 ms from a kept
# one), and 0.25 s keeps that from a client's next request while freeing memory as soon.
TRIM_IDLE_S = 0.25


def _glibc():
    """glibc (its malloc_trim and mallopt), or None elsewhere."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    except OSError:
        return None
    return libc if hasattr(libc, "malloc_trim") and hasattr(libc, "mallopt") else None


GLIBC = _glibc()
MALLOC_TRIM = None if GLIBC is None else GLIBC.malloc_trim


class Overloaded(Exception):
    """No room for the request's bodies within the timeout (503 with Retry-After)."""

    def __init__(self, retry_after_s: int):
        super().__init__(f"The service is at its bound of bodies in flight; retry in "
                         f"{retry_after_s} s.")
        self.retry_after_s = retry_after_s


class BodyLimiter:
    """At most `max_bodies` bodies in flight; a request for more waits up to `timeout_s`.

    One per worker process and event loop. A request larger than the bound alone is let
    through when nothing else is in flight (the bound is never below one request's 64).
    """

    def __init__(self, max_bodies: int, timeout_s: float):
        self.max_bodies, self.timeout_s = max_bodies, timeout_s
        self.in_flight = 0
        self.since_trim = 0
        self._trim: asyncio.TimerHandle | None = None
        self.waiters: collections.deque[tuple[int, asyncio.Future]] = collections.deque()
        BODIES_LIMIT.set(max_bodies)

    def _fits(self, bodies: int) -> bool:
        return self.in_flight + bodies <= self.max_bodies or self.in_flight == 0

    def _wake(self) -> None:
        while self.waiters and self._fits(self.waiters[0][0]):
            bodies, future = self.waiters.popleft()
            if not future.done():
                self.in_flight += bodies
                BODIES_WAITING.dec(bodies)
                future.set_result(None)

    async def acquire(self, bodies: int) -> None:
        if self._trim is not None:  # work came in: the heap is wanted again
            self._trim.cancel()
            self._trim = None
        if not self.waiters and self._fits(bodies):
            self.in_flight += bodies
        else:
            future = asyncio.get_running_loop().create_future()
            self.waiters.append((bodies, future))
            BODIES_WAITING.inc(bodies)
            try:
                await asyncio.wait_for(asyncio.shield(future), self.timeout_s)
            except BaseException as error:  # the timeout, or the client went away
                if future.done() and not future.cancelled():  # granted as the wait ended
                    self.in_flight -= bodies
                else:
                    future.cancel()
                    self.waiters = collections.deque(w for w in self.waiters if w[1] is not future)
                    BODIES_WAITING.dec(bodies)
                self._wake()
                if isinstance(error, TimeoutError):
                    OVERLOADED.inc()
                    raise Overloaded(max(1, math.ceil(self.timeout_s / 2))) from None
                raise
        BODIES_IN_FLIGHT.inc(bodies)

    def release(self, bodies: int) -> None:
        self.in_flight -= bodies
        BODIES_IN_FLIGHT.dec(bodies)
        self.since_trim += bodies
        if (self.in_flight == 0 and not self.waiters and self.since_trim >= TRIM_AFTER_BODIES
                and self._trim is None):
            self._trim = asyncio.get_running_loop().call_later(TRIM_IDLE_S, self._trim_heap)
        self._wake()

    def _trim_heap(self) -> None:
        """Idle after bulk work: hand the freed heap back to the system. glibc keeps it (its
        mmap threshold grows after large frees, and each thread has an arena)."""
        self._trim = None
        if self.in_flight == 0 and not self.waiters:
            self.since_trim = 0
            if MALLOC_TRIM is not None:
                MALLOC_TRIM(0)

    @asynccontextmanager
    async def hold(self, bodies: int):
        await self.acquire(bodies)
        try:
            yield
        finally:
            self.release(bodies)
