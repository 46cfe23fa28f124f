"""Cross-request batching: concurrent sample jobs of one kind share one forward pass.

Jobs queue per kind (human, shape, pose). A collector per kind takes up to `max_bodies` bodies
of waiting jobs, after `window_s` (0: one turn of the event loop, so that requests parsed in the
same turn join), runs `generate.draw` on them, and starts the next batch as soon as that one is
drawn: while a batch is in the networks the next one fills up, so batches grow with the load and
a lone request waits for nobody. Each job is then encoded on its own (GLB/JSON bytes), in a small
pool of encoding threads, or on the event loop for a pose as JSON (about 0.1 ms: less than a
thread hop). Poses are drawn on the event loop too (a 64-pose batch is about a millisecond);
shapes and humans in one model thread.

The model is batch-invariant (model/humans.py), so a job's bytes do not depend on its batch.
"""

import asyncio
import collections
from concurrent.futures import ThreadPoolExecutor

from model.humans import HumanModel
from service.formats import Output
from service.generate import Drawn, SampleJob, draw, encode
from service.gltf import GlbTemplate
from service.metrics import BATCH_REQUESTS


class Batcher:
    def __init__(self, humans: HumanModel, glb: GlbTemplate, max_bodies: int = 64,
                 window_s: float = 0.0, encode_threads: int = 2):
        self.humans, self.glb = humans, glb
        self.max_bodies, self.window_s = max_bodies, window_s
        self.pending: dict[str, collections.deque] = collections.defaultdict(collections.deque)
        self.collecting: set[str] = set()
        self.model_thread = ThreadPoolExecutor(1, thread_name_prefix="dspp-model")
        self.encoders = ThreadPoolExecutor(encode_threads, thread_name_prefix="dspp-encode")
        self._tasks: set[asyncio.Task] = set()

    async def run(self, job: SampleJob) -> Output:
        """The job's bytes, drawn in a batch with whatever jobs of its kind are waiting."""
        loop = asyncio.get_running_loop()
        drawn = loop.create_future()
        self.pending[job.kind].append((job, drawn))
        self._start_collecting(job.kind)
        share: Drawn = await drawn
        if job.inline:
            return encode(self.humans, self.glb, job, share)
        return await loop.run_in_executor(self.encoders, encode, self.humans, self.glb, job,
                                          share)

    def _take(self, kind: str) -> list[tuple[SampleJob, asyncio.Future]]:
        """The next batch: waiting jobs in arrival order up to max_bodies (at least one job);
        jobs whose client has gone are dropped."""
        queue, batch, bodies = self.pending[kind], [], 0
        while queue and (not batch or bodies + queue[0][0].count <= self.max_bodies):
            job, future = queue.popleft()
            if future.done():  # cancelled: the request was abandoned
                continue
            batch.append((job, future))
            bodies += job.count
        return batch

    async def _collect(self, kind: str) -> None:
        loop = asyncio.get_running_loop()
        try:
            while self.pending[kind]:
                await asyncio.sleep(self.window_s)
                batch = self._take(kind)
                if not batch:
                    continue
                jobs = [job for job, _ in batch]
                BATCH_REQUESTS.observe(len(jobs))
                try:
                    if kind == "pose":
                        shares = draw(self.humans, jobs)
                    else:
                        shares = await loop.run_in_executor(self.model_thread, draw,
                                                            self.humans, jobs)
                except Exception as error:  # noqa: BLE001 -- every job of the batch gets it
                    for _, future in batch:
                        if not future.done():
                            future.set_exception(error)
                    continue
                for (_, future), share in zip(batch, shares, strict=True):
                    if not future.done():
                        future.set_result(share)
        finally:
            self.collecting.discard(kind)
            if self.pending[kind]:  # arrived as this collector stopped: start another
                self._start_collecting(kind)

    def _start_collecting(self, kind: str) -> None:
        """A collector task for `kind`, unless one runs (a reference is kept until it ends)."""
        if kind in self.collecting:
            return
        self.collecting.add(kind)
        task = asyncio.get_running_loop().create_task(self._collect(kind))
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    def close(self) -> None:
        self.model_thread.shutdown(wait=False, cancel_futures=True)
        self.encoders.shutdown(wait=False, cancel_futures=True)
