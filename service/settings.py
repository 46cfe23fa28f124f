"""Service settings from DSPP_* environment variables."""

from pathlib import Path
from typing import Literal

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="DSPP_")

    bundle: Path = Path("checkpoints/default")
    device: Literal["auto", "cpu", "cuda"] = "auto"
    host: str = "127.0.0.1"
    port: int = Field(8000, ge=1, le=65535)
    max_upload_mb: float = Field(20.0, gt=0)
    torch_threads: int = Field(1, ge=1, description="intra-op threads; requests run in parallel")
    log_level: str = "info"
    workers: int = Field(1, ge=1, description="server processes; metrics are aggregated over them")
    fit_seconds: float = Field(2.0, gt=0, le=60, description="CPU-time bound of one "
                               "/v1/reconstruct fit (meshes not in the template topology)")

    def resolved_device(self) -> str:
        if self.device == "auto":
            import torch

            return "cuda" if torch.cuda.is_available() else "cpu"
        return self.device
