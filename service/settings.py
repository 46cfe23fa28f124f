"""Service settings from DSPP_* environment variables."""

import os
from pathlib import Path
from typing import Literal

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

PROJECT_ROOT = Path(__file__).resolve().parents[1]


def one_per_core() -> int:
    """The usable cores, at most 4: the default of the server processes and of each one's bulk
    threads. On this 2-core machine a second worker doubled GLB throughput (172 -> 460
    humans/s at c=16, issue 16), and each worker holds its own model (about 500 MB)."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        cores = os.cpu_count() or 1
    return max(1, min(cores, 4))


def below_the_file_limit() -> int:
    """Open connections a worker keeps at most: its open-file limit less 256 for the bundle,
    the metrics files and the logs (1,024 here: 768), within 64-16,384."""
    import resource

    soft, _ = resource.getrlimit(resource.RLIMIT_NOFILE)
    soft = 16_640 if soft == resource.RLIM_INFINITY else soft
    return max(64, min(soft - 256, 16_384))


def split_list(value: str) -> list[str]:
    return [part.strip() for part in value.split(",") if part.strip()]


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="DSPP_")

    bundle: Path = Field(Path("checkpoints/default"), validate_default=True,
                         description="the bundle directory; a relative path not found from the "
                         "working directory is taken from the project")
    device: Literal["auto", "cpu", "cuda"] = "auto"
    host: str = "127.0.0.1"
    port: int = Field(8000, ge=1, le=65535)
    max_upload_mb: float = Field(20.0, gt=0)
    torch_threads: int = Field(1, ge=1, description="intra-op threads; requests run in parallel")
    bulk_threads: int = Field(default_factory=one_per_core, ge=1, le=64,
                              description="threads per worker sharing the compiled per-body "
                              "work of one large request (16 bodies or more; default: one per "
                              "core, at most 4)")
    log_level: str = "info"
    workers: int = Field(default_factory=one_per_core, ge=1,
                         description="server processes (default: one per core, at most 4); "
                         "metrics are aggregated over them")
    max_bodies_in_flight: int = Field(256, ge=64, description="bodies (a count=64 request is "
                                      "64) being generated or encoded at once per worker; "
                                      "more wait")
    queue_timeout_s: float = Field(10.0, gt=0, description="how long a request waits for room "
                                   "in flight before a 503 with Retry-After")
    batch_window_ms: float = Field(0.0, ge=0, le=100, description="extra wait to collect "
                                   "concurrent sample requests of one kind into one batch (0: "
                                   "those that arrive while the previous batch runs)")
    batch_max_bodies: int = Field(64, ge=1, le=1024, description="bodies per batched forward "
                                  "pass")
    encode_threads: int = Field(2, ge=1, le=64, description="threads encoding GLB/JSON bytes "
                                "per worker")
    fit_seconds: float = Field(2.0, gt=0, le=60, description="CPU-time bound of one "
                               "/v1/reconstruct fit (meshes not in the template topology)")
    max_mesh_vertices: int = Field(2_000_000, ge=1, description="vertices an uploaded mesh "
                                   "may hold (all its primitives together), else 422")
    max_mesh_faces: int = Field(4_000_000, ge=1, description="triangles an uploaded mesh may "
                                "hold, else 422")
    body_timeout_s: float = Field(30.0, gt=0, description="a request body must arrive within "
                                  "this time, else 408")
    header_timeout_s: float = Field(10.0, gt=0, description="a connection must send a "
                                    "request's headers within this time of opening or of its "
                                    "last response, else it is closed")
    keep_alive_s: float = Field(5.0, gt=0, description="an idle keep-alive connection is "
                                "closed after this time")
    max_connections: int = Field(default_factory=below_the_file_limit, ge=8, description="open "
                                 "connections per worker; past it a new one closes the oldest "
                                 "that is still waiting for headers (default: the open-file "
                                 "limit less 256)")
    trusted_proxies: str = Field("", description="comma-separated addresses or networks whose "
                                 "X-Forwarded-For and X-Forwarded-Proto are believed (\"*\": "
                                 "any); empty: none, the peer address is the client's")
    require_bundle: bool = Field(False, description="refuse to start (exit 1) when the bundle "
                                 "cannot be read or fails its integrity check")
    api_keys: str = Field("", description="comma-separated keys; when set, the /v1 routes need "
                          "`Authorization: Bearer <key>` or `X-API-Key: <key>` (else 401)")
    rate_limit_per_minute: float = Field(0.0, ge=0, description="requests a minute per API key "
                                         "(per client address without keys); 0: no limit")
    rate_limit_burst: int = Field(10, ge=1, description="requests allowed at once above the rate")
    auth_failures_per_minute: float = Field(10.0, gt=0, description="requests with a missing or "
                                            "wrong API key a minute per client address, 10 at "
                                            "once; past it 429 (with API keys set)")
    cors_origins: str = Field("", description="comma-separated origins allowed by CORS; "
                              "empty: CORS off")

    @field_validator("bundle")
    @classmethod
    def _bundle_from_the_project(cls, path: Path) -> Path:
        """A relative bundle path is read from the working directory when it is there, else from
        the project's root, so that `python -m service` started elsewhere still finds
        `checkpoints/default` (it stayed at 503 for good)."""
        if path.is_absolute() or path.exists() or not (PROJECT_ROOT / path).exists():
            return path
        return PROJECT_ROOT / path

    def resolved_device(self) -> str:
        from model.device import pick_device

        return str(pick_device(self.device))

    @property
    def api_key_list(self) -> list[str]:
        return split_list(self.api_keys)

    @property
    def trusted_proxy_list(self) -> list[str]:
        return split_list(self.trusted_proxies)

    @property
    def cors_origin_list(self) -> list[str]:
        return split_list(self.cors_origins)
