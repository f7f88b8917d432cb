"""Settings in one place (pydantic-settings): read from ``DISK_*`` environment variables.

Transports (the Triton adapters, the gateway) and the CLI take their defaults from here.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Literal, Optional

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="DISK_", extra="ignore")

    model: Literal["tiny", "analytic", "epona"] = Field("tiny", description="world model by name")
    checkpoint: Optional[str] = Field(None, description="a safetensors checkpoint (default: packaged weights)")
    device: str = Field("cpu", description="torch device: cpu, cuda, cuda:1, ...")
    threads: Optional[int] = Field(None, ge=1, le=256, description="torch intra-op threads (default: torch's)")
    max_rollout_steps: int = Field(200, ge=1, le=10_000, description="bound on rollout steps per request")
    max_batch: int = Field(16, ge=1, le=1024, description="bound on samples per request")
    weight_seed: int = Field(0, description="seed of random weights when no checkpoint exists")


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    return Settings()
