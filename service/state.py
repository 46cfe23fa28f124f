"""The loaded model, shared by the routes; loaded in the background so /healthz answers at once
and /readyz says 503 until the bundle is loaded and warmed up."""

import gc
import logging
import threading
from dataclasses import dataclass, field
from typing import Annotated

import torch
from fastapi import Depends, Request

from model import bulk
from model.bundle import Bundle, BundleError, load_bundle
from model.humans import HumanModel
from service.batching import Batcher
from service.errors import ApiError
from service.generate import warm_up
from service.gltf import GlbTemplate, build_lods
from service.limits import MALLOC_TRIM, BodyLimiter
from service.metrics import MODEL_INFO, inference_timer
from service.settings import Settings

log = logging.getLogger("dspp.service")


@dataclass
class ServiceState:
    settings: Settings
    humans: HumanModel | None = None
    glb: GlbTemplate | None = None
    error: str | None = None
    topology: tuple[bytes, str] | None = None  # the /v1/topology body and ETag, built once
    topology_gzip: bytes | None = None
    batcher: Batcher | None = None
    limiter: BodyLimiter | None = None
    ready: threading.Event = field(default_factory=threading.Event)

    @property
    def bundle(self) -> Bundle:
        return self.humans.bundle

    def load(self) -> None:
        """Load the bundle, pre-encode the template and warm the networks up."""
        try:
            torch.set_num_threads(self.settings.torch_threads)
            bulk.configure(self.settings.bulk_threads)
            device = self.settings.resolved_device()
            bundle = load_bundle(self.settings.bundle, device)
            self.humans = HumanModel(bundle, device, timer=inference_timer(device))
            self.glb = GlbTemplate.from_bundle(bundle)
            build_lods(self.glb, self.humans.mean_shape.rest_vertices[0].cpu().numpy())
            warm_up(self.humans, self.glb)
            # The loaded objects (about 330,000) out of the collector's sight: else a full
            # collection walks them all (144 ms, once in 4,000 pose requests), a stall every
            # request then in flight waits out.
            gc.collect()
            gc.freeze()
            if MALLOC_TRIM is not None:  # what the load and warm-up freed: 21 MB resident
                MALLOC_TRIM(0)
            settings = self.settings
            self.batcher = Batcher(self.humans, self.glb, settings.batch_max_bodies,
                                   settings.batch_window_ms / 1000.0, settings.encode_threads)
            self.limiter = BodyLimiter(settings.max_bodies_in_flight, settings.queue_timeout_s)
            MODEL_INFO.labels(bundle.bundle_id, device).set(1)
            self.ready.set()
            log.info("ready: bundle %s on %s", bundle.bundle_id, device)
        except BundleError as error:
            self.error = error.public  # the full path only in the log
            log.error("cannot load the bundle: %s", error)
        except Exception as error:  # any failure must reach /readyz: before, a KeyError
            # ended the thread and /readyz said "loading" forever
            self.error = f"the bundle could not be loaded ({type(error).__name__}; see the log)"
            log.exception("cannot load the bundle %s", self.settings.bundle)

    def start_loading(self) -> threading.Thread:
        thread = threading.Thread(target=self.load, name="load-bundle", daemon=True)
        thread.start()
        return thread


def get_state(request: Request) -> ServiceState:
    return request.app.state.service


async def ready_state(request: Request) -> ServiceState:
    """Dependency of the model routes: 503 until the bundle is loaded. Async (it never blocks),
    so FastAPI calls it on the event loop instead of sending it to a worker thread."""
    state = get_state(request)
    if not state.ready.is_set():
        reason = state.error or "the bundle is still loading"
        raise ApiError(503, "not_ready", f"The model is not ready: {reason}.")
    return state


ReadyState = Annotated[ServiceState, Depends(ready_state)]
