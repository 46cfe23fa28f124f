"""Bulk work over the cores: one large batch (a count=64 request) split into contiguous chunks
that run on a few threads at once.

Only for work that lets go of the GIL and is bound by arithmetic: the compiled body-by-body
kernels (model/kernels.py). Each body is computed as it would be alone, so the bits do not
depend on the split. Small batches stay on the calling thread: a thread hop costs more than a
few bodies' kernels. (The shape basis product is bound by reading its 21 MB matrix from memory:
two threads gave the same 0.45-0.48 ms a body at batch 64 as one, the volume kernel went from
0.23-0.27 to 0.15 ms.)

One pool per process, `configure`d once (the service: DSPP_BULK_THREADS); unconfigured, work
runs on the calling thread as before.
"""

import itertools
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

MIN_CHUNK = 8  # bodies (or blocks) below which a chunk is not worth a thread

_pool: ThreadPoolExecutor | None = None
_threads = 1


def configure(threads: int) -> None:
    """Use up to `threads` threads (this one included) for bulk work; 1: none but the caller's."""
    global _pool, _threads
    if threads < 1:
        raise ValueError(f"bulk threads must be at least 1, got {threads}")
    if _pool is not None:
        _pool.shutdown(wait=False)
    _threads = threads
    _pool = ThreadPoolExecutor(threads - 1, thread_name_prefix="dspp-bulk") if threads > 1 else None


def chunks(count: int, min_chunk: int = MIN_CHUNK) -> list[tuple[int, int]]:
    """Contiguous (start, stop) ranges covering range(count): one per thread, none under
    `min_chunk` long (so a small count is one range)."""
    parts = max(1, min(_threads, count // min_chunk))
    bounds = [count * i // parts for i in range(parts + 1)]
    return list(itertools.pairwise(bounds))


def run(function: Callable[[int, int], object], count: int, min_chunk: int = MIN_CHUNK) -> list:
    """function(start, stop) over `chunks(count, min_chunk)`, the first chunk on this thread;
    the results in order. The first error raised is raised here, once every chunk has ended."""
    ranges = chunks(count, min_chunk)
    if len(ranges) == 1 or _pool is None:
        return [function(start, stop) for start, stop in ranges]
    futures = [_pool.submit(function, start, stop) for start, stop in ranges[1:]]
    try:
        first = function(*ranges[0])
    finally:
        others = [future.exception() for future in futures]  # waits for them all
    for error in others:
        if error is not None:
            raise error
    return [first] + [future.result() for future in futures]
