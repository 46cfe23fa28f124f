"""Prometheus metrics, names fixed in docs/design.md.

With several worker processes each one writes its samples to files in PROMETHEUS_MULTIPROC_DIR
(prometheus-client's multiprocess mode, chosen when the variable is set before the client is
imported) and `/metrics` adds them up, so a scrape counts every request once whichever worker
answered it. `python -m service` sets the directory up when DSPP_WORKERS > 1 (service/__main__.py).
"""

import os
import time
from contextlib import contextmanager

from prometheus_client import (
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    generate_latest,
    multiprocess,
)

MULTIPROC_DIR = "PROMETHEUS_MULTIPROC_DIR"
LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.0075, 0.01, 0.025, 0.05, 0.075, 0.1, 0.25, 0.5, 1.0,
                   2.5, 5.0, 10.0)

REQUEST_DURATION = Histogram("dspp_http_request_duration_seconds", "HTTP request latency",
                             ["route", "method", "status"], buckets=LATENCY_BUCKETS)
INFERENCE = Histogram("dspp_inference_seconds", "Time in the networks and skinning",
                      ["network", "op", "device"], buckets=LATENCY_BUCKETS)
ENCODE = Histogram("dspp_encode_seconds", "GLB/JSON encoding time", ["format"],
                   buckets=LATENCY_BUCKETS)
FIT_SECONDS = Histogram("dspp_fit_seconds", "Time fitting the model to a mesh of another "
                        "topology (POST /v1/reconstruct)", ["outcome"],
                        buckets=(0.1, 0.25, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 5.0, 10.0, 30.0))
BATCH_SIZE = Histogram("dspp_batch_size", "Humans, shapes or poses per request",
                       buckets=(1, 2, 4, 8, 16, 32, 64))
BATCH_REQUESTS = Histogram("dspp_batch_requests", "Requests sharing one batched forward pass "
                           "(cross-request batching)", buckets=(1, 2, 4, 8, 16, 32, 64))
# Work in flight, in bodies (service/limits.py); "livesum": the total over live workers.
BODIES_IN_FLIGHT = Gauge("dspp_bodies_in_flight", "Bodies being generated or encoded",
                         multiprocess_mode="livesum")
BODIES_WAITING = Gauge("dspp_bodies_waiting", "Bodies of requests waiting for room in flight",
                       multiprocess_mode="livesum")
BODIES_LIMIT = Gauge("dspp_bodies_in_flight_limit", "The bound of bodies in flight "
                     "(DSPP_MAX_BODIES_IN_FLIGHT, summed over workers)",
                     multiprocess_mode="livesum")
OVERLOADED = Counter("dspp_overloaded_total", "Requests answered 503 after waiting "
                     "DSPP_QUEUE_TIMEOUT_S for room in flight")
AUTH_FAILURES = Counter("dspp_auth_failures_total", "Requests to the /v1 routes with a missing or "
                        "wrong API key, by answer (401, or 429 past "
                        "DSPP_AUTH_FAILURES_PER_MINUTE)", ["status"])
CONNECTIONS_CLOSED = Counter("dspp_connections_closed_total", "Connections the server closed "
                             "before a request: no headers within DSPP_HEADER_TIMEOUT_S, or "
                             "the oldest waiting one past DSPP_MAX_CONNECTIONS", ["reason"])
# Every worker loads the same bundle and sets 1: "max" shows one series per (bundle, device)
# across workers, labelled as in a single process (no pid label).
MODEL_INFO = Gauge("dspp_model_info", "The loaded bundle", ["bundle_id", "device"],
                   multiprocess_mode="max")


def exposition() -> bytes:
    """The Prometheus text of this process, or of all workers in multiprocess mode."""
    if os.environ.get(MULTIPROC_DIR):
        registry = CollectorRegistry()
        multiprocess.MultiProcessCollector(registry)
        return generate_latest(registry)
    return generate_latest()


def inference_timer(device: str):
    """A timer for model.humans.HumanModel that observes dspp_inference_seconds."""

    @contextmanager
    def timer(network: str, op: str):
        start = time.perf_counter()
        try:
            yield
        finally:
            INFERENCE.labels(network, op, device).observe(time.perf_counter() - start)

    return timer


@contextmanager
def encode_timer(fmt: str):
    start = time.perf_counter()
    try:
        yield
    finally:
        ENCODE.labels(fmt).observe(time.perf_counter() - start)
