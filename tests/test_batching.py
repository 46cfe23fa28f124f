"""Cross-request batching, batch invariance, the bound of bodies in flight, gzip (issue 16).

The model runs in-process on the committed bundle (no HTTP) except where the HTTP answer itself
is the point (503 + Retry-After, /healthz under a full bound, gzip).
"""

import asyncio
import gc
import time
from pathlib import Path

import pytest
import torch
from fastapi.testclient import TestClient
from prometheus_client import REGISTRY

from model.bundle import load_bundle
from model.errors import OutOfRange
from model.humans import ROWS, HumanModel
from model.networks import aligned_rows
from service.app import create_app
from service.batching import Batcher
from service.generate import SampleJob, draw, encode, run_sample
from service.gltf import GlbTemplate
from service.limits import BodyLimiter, Overloaded
from service.settings import Settings

BUNDLE = Path(__file__).resolve().parent.parent / "checkpoints" / "default"
TRUNCATIONS = (1.0, 0.7, 1.3)
CATEGORIES = (None, ("walk",), ("walk", "run"), ("stand",))


@pytest.fixture(scope="module")
def model():
    torch.set_num_threads(1)
    bundle = load_bundle(BUNDLE, "cpu")
    return HumanModel(bundle, "cpu"), GlbTemplate.from_bundle(bundle)


def pool_job(i: int) -> SampleJob:
    """64 different requests: seeds, truncations and pose categories all vary."""
    return SampleJob(what="human", fmt="json", seed=1000 + 7 * i,
                     truncation=TRUNCATIONS[i % len(TRUNCATIONS)],
                     categories=CATEGORIES[i % len(CATEGORIES)])


def arrays(share) -> list[torch.Tensor]:
    shapes, poses = share.shapes, share.poses
    return [shapes.codes, shapes.rest_vertices, shapes.bone_heads,
            *shapes.measurements.values(), poses.codes, poses.quats]


def test_every_sample_is_the_same_alone_and_in_mixed_batches_of_every_size(model):
    """Issue 16 (f): a seed gives the same bits whatever else shares its forward pass. Each of
    64 mixed requests is drawn alone, then inside batches of every size 1-64 (at positions
    that shift with the size); every output array must be bit-identical."""
    humans, _ = model
    jobs = [pool_job(i) for i in range(64)]
    alone = [arrays(draw(humans, [job])[0]) for job in jobs]
    for size in range(1, 65):
        members = [(size * 5 + 11 * k) % 64 for k in range(size)]
        members = list(dict.fromkeys(members)) + [m for m in range(64) if m not in members]
        members = members[:size]
        shares = draw(humans, [jobs[m] for m in members])
        for m, share in zip(members, shares, strict=True):
            for expected, got in zip(alone[m], arrays(share), strict=True):
                assert torch.equal(expected, got), f"request {m} differs in a batch of {size}"


@pytest.mark.parametrize("width", [5, 37, 48])
def test_aligned_rows_keep_the_values_and_start_each_row_on_64_bytes(width):
    """The shape generator's 37-wide input: on an AMD EPYC, MKL gave a row that is not 16-byte
    aligned other bits than the same row at position 0 (model.networks.aligned_rows)."""
    x = torch.randn(ROWS * 3, width)
    rows = aligned_rows(x)
    assert torch.equal(rows, x)
    assert all(row.data_ptr() % 64 == 0 for row in rows)
    weight = torch.randn(256, width)
    swapped = aligned_rows(torch.stack([x[1], x[0]]))
    assert torch.equal((aligned_rows(x[:2]) @ weight.T)[1], (swapped @ weight.T)[0])


def test_a_sample_of_a_bulk_request_is_the_sample_alone(model):
    """count=20 (several blocks of ROWS) gives sample i the bits of seed + i alone."""
    humans, _ = model
    assert 20 > 2 * ROWS
    bulk = arrays(draw(humans, [SampleJob(what="human", seed=50, count=20)])[0])
    for i in (0, 9, 19):
        single = arrays(draw(humans, [SampleJob(what="human", seed=50 + i)])[0])
        for expected, got in zip(single, bulk, strict=True):
            assert torch.equal(expected[0], got[i])


def test_the_batcher_joins_concurrent_requests_and_keeps_their_bytes(model, monkeypatch):
    """Twenty concurrent requests (GLB and JSON humans, one count=5) are drawn in fewer passes
    than requests, and each answer has the bytes of the request served alone."""
    humans, glb = model
    jobs = [SampleJob(what="human", fmt="glb" if i % 2 else "json", seed=300 + i,
                      truncation=TRUNCATIONS[i % 3], count=5 if i == 7 else 1)
            for i in range(20)]
    passes = []

    def counting_draw(humans, batch):
        passes.append(len(batch))
        return draw(humans, batch)

    monkeypatch.setattr("service.batching.draw", counting_draw)
    batcher = Batcher(humans, glb, max_bodies=64)

    async def all_at_once():
        return await asyncio.gather(*(batcher.run(job) for job in jobs))

    try:
        outputs = asyncio.run(all_at_once())
    finally:
        batcher.close()
    assert sum(passes) == len(jobs) and len(passes) < len(jobs) and max(passes) > 1
    for job, output in zip(jobs, outputs, strict=True):
        assert output.body == run_sample(humans, glb, job).body


def test_a_failing_batch_fails_its_requests_and_the_batcher_goes_on(model, monkeypatch):
    humans, glb = model
    batcher = Batcher(humans, glb)

    def broken(humans, batch):
        raise OutOfRange("shape")

    async def scenario():
        monkeypatch.setattr("service.batching.draw", broken)
        with pytest.raises(OutOfRange):
            await batcher.run(SampleJob(what="shape", seed=1))
        monkeypatch.setattr("service.batching.draw", draw)
        return await batcher.run(SampleJob(what="shape", fmt="json", seed=1))

    try:
        output = asyncio.run(scenario())
    finally:
        batcher.close()
    assert output.body == encode(humans, glb, SampleJob(what="shape", fmt="json", seed=1),
                                 draw(humans, [SampleJob(what="shape", seed=1)])[0]).body


def test_the_limiter_counts_bodies_waits_in_order_and_times_out():
    async def scenario():
        limiter = BodyLimiter(max_bodies=64, timeout_s=0.2)
        await limiter.acquire(60)
        await limiter.acquire(4)  # 64 bodies: at the bound
        order = []

        async def waiter(name, bodies):
            await limiter.acquire(bodies)
            order.append(name)

        first = asyncio.create_task(waiter("first", 30))
        second = asyncio.create_task(waiter("second", 1))  # fits later, but queues behind
        await asyncio.sleep(0.01)
        assert order == [] and limiter.in_flight == 64
        limiter.release(60)
        await asyncio.gather(first, second)
        assert order == ["first", "second"] and limiter.in_flight == 35
        with pytest.raises(Overloaded) as overloaded:
            await limiter.acquire(64)  # 35 + 64 > 64: waits 0.2 s, then gives up
        assert overloaded.value.retry_after_s >= 1 and limiter.in_flight == 35
        assert not limiter.waiters
        limiter.release(35)
        await limiter.acquire(64)  # room again
        assert limiter.in_flight == 64

    asyncio.run(scenario())


def test_an_idle_worker_hands_its_heap_back_only_once_idle_a_while(monkeypatch):
    """After 64 bodies or more, the heap is trimmed TRIM_IDLE_S after the worker went idle,
    not at once: a request arriving before then keeps the heap (and its pages) it will use."""
    from service import limits

    trims = []
    monkeypatch.setattr(limits, "MALLOC_TRIM", trims.append)
    monkeypatch.setattr(limits, "TRIM_IDLE_S", 0.05)

    async def scenario():
        limiter = BodyLimiter(max_bodies=128, timeout_s=0.2)
        await limiter.acquire(64)
        limiter.release(64)
        assert trims == []  # idle, but only just
        await asyncio.sleep(0.02)
        await limiter.acquire(64)  # the next request came in time: no trim under it
        await asyncio.sleep(0.1)
        assert trims == []
        limiter.release(64)
        await asyncio.sleep(0.1)
        assert trims == [0] and limiter.since_trim == 0
        await limiter.acquire(8)
        limiter.release(8)  # fewer than 64 bodies since: nothing to hand back
        await asyncio.sleep(0.1)
        assert trims == [0]

    asyncio.run(scenario())


@pytest.fixture(scope="module")
def busy_client():
    """The app with a bound of 64 bodies and a 0.3 s queue timeout."""
    app = create_app(Settings(bundle=BUNDLE, device="cpu", max_bodies_in_flight=64,
                              queue_timeout_s=0.3, workers=1))
    with TestClient(app) as client:
        state = app.state.service
        assert state.ready.wait(300), state.error
        yield client, state


def test_past_the_bound_a_request_gets_503_with_retry_after_and_healthz_answers(busy_client):
    client, state = busy_client

    async def fill():  # occupy the whole bound on the app's event loop
        await state.limiter.acquire(64)

    client.portal.call(fill)
    try:
        response = client.post("/v1/sample", json={"what": "pose", "seed": 1})
        assert response.status_code == 503
        assert response.json()["error"]["code"] == "overloaded"
        assert int(response.headers["Retry-After"]) >= 1
        assert client.get("/healthz").json() == {"status": "ok"}
        metrics = client.get("/metrics").text
        assert "dspp_overloaded_total" in metrics and "dspp_bodies_in_flight" in metrics
    finally:
        client.portal.call(_release, state, 64)
    assert client.post("/v1/sample", json={"what": "pose", "seed": 1}).status_code == 200


async def _release(state, bodies):
    state.limiter.release(bodies)


def test_json_is_gzipped_when_the_client_accepts_it(busy_client):
    client, _ = busy_client
    body = {"what": "shape", "seed": 3, "format": "json"}
    plain = client.post("/v1/sample", json=body, headers={"Accept-Encoding": "identity"})
    zipped = client.post("/v1/sample", json=body, headers={"Accept-Encoding": "gzip"})
    assert "content-encoding" not in plain.headers
    assert zipped.headers["content-encoding"] == "gzip"
    assert zipped.headers["vary"] == "Accept-Encoding"
    assert int(zipped.headers["content-length"]) < len(plain.content) / 2
    assert zipped.content == plain.content  # httpx decompresses
    glb = client.post("/v1/sample", json={"seed": 3}, headers={"Accept-Encoding": "gzip"})
    assert "content-encoding" not in glb.headers  # GLB is binary: not worth the CPU
    topology = client.get("/v1/topology", headers={"Accept-Encoding": "gzip"})
    assert topology.headers["content-encoding"] == "gzip"
    assert topology.json()["vertex_count"] == 13718


def test_a_request_whose_client_hangs_up_leaves_the_queue_at_once():
    """Waiting for room in flight (the bound is full), a request whose client hangs up is
    cancelled then and there: no answer is sent, its bodies leave the queue, it is counted as
    499; without that it would wait out the 10 s queue timeout and then be computed for
    nobody."""
    app = create_app(Settings(bundle=BUNDLE, device="cpu", max_bodies_in_flight=64,
                              queue_timeout_s=10.0, workers=1))
    with TestClient(app):
        state = app.state.service
        assert state.ready.wait(300), state.error
    body = b'{"what": "human", "seed": 3, "count": 8}'
    scope = {"type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": "POST",
             "scheme": "http", "path": "/v1/sample", "raw_path": b"/v1/sample",
             "query_string": b"", "root_path": "", "client": ("127.0.0.1", 5000),
             "server": ("127.0.0.1", 8000),
             "headers": [(b"content-type", b"application/json"),
                         (b"content-length", str(len(body)).encode())]}
    before = REGISTRY.get_sample_value("dspp_http_request_duration_seconds_count", {
        "route": "/v1/sample", "method": "POST", "status": "499"}) or 0.0

    async def scenario():
        await state.limiter.acquire(64)  # the bound is full
        messages = [{"type": "http.request", "body": body, "more_body": False}]

        async def receive():
            if messages:
                return messages.pop(0)
            await asyncio.sleep(0.3)
            return {"type": "http.disconnect"}

        sent = []

        async def send(message):
            sent.append(message)

        started = time.perf_counter()
        await asyncio.wait_for(app(scope, receive, send), 5)
        elapsed = time.perf_counter() - started
        assert sent == [] and elapsed < 2.0
        assert not state.limiter.waiters and state.limiter.in_flight == 64
        state.limiter.release(64)

    asyncio.run(scenario())
    assert REGISTRY.get_sample_value("dspp_http_request_duration_seconds_count", {
        "route": "/v1/sample", "method": "POST", "status": "499"}) == before + 1


def test_a_full_collection_after_the_load_walks_only_what_requests_left(busy_client):
    """The load's objects are frozen out of the garbage collector (`gc.freeze`): a full
    collection of the ~330,000 objects a loaded worker holds took 144 ms, once in 4,000 pose
    requests, and every request in flight waited it out."""
    client, _ = busy_client
    for seed in range(20):
        assert client.post("/v1/sample", json={"what": "pose", "seed": seed}).status_code == 200
    frozen = gc.get_freeze_count()
    assert frozen > 100_000
    gc.collect()
    # What a full collection walks, counted rather than timed (its milliseconds are the
    # shared host's): the objects still tracked, a small part of the frozen ones.
    walked = len(gc.get_objects())
    assert walked < frozen / 4, (walked, frozen)
