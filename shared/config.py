"""Service configuration from environment variables (prefix SITCOMS3D_). One Settings object, passed explicitly."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="SITCOMS3D_", env_nested_delimiter="__")

    redis_url: str = "redis://127.0.0.1:6379/0"
    # Celery broker; defaults to redis_url.
    broker_url: str | None = None

    store_backend: Literal["local", "s3"] = "local"
    store_root: Path = Path("./data/store")
    s3_bucket: str = "sitcoms3d"
    s3_prefix: str = ""
    s3_endpoint_url: str | None = None
    s3_region: str = "us-east-1"

    # Server-side episode folders must lie under one of these.
    allowed_roots: list[Path] = Field(default_factory=lambda: [Path("./data/episodes")])
    max_upload_bytes: int = 2 * 1024**3
    max_upload_file_bytes: int = 512 * 1024**2
    max_json_body_bytes: int = Field(1024**2, gt=0)  # JSON request bodies (an episode's options, a render)

    # "key:tenant" pairs, comma separated, e.g. "k1:acme,k2:globex".
    api_keys: str = ""

    # Longest stage run (NeRF training on CPU) plus margin: Redis re-delivers unacknowledged tasks after this.
    visibility_timeout_s: int = 12 * 3600
    stage_time_limit_s: int = 10 * 3600
    work_dir: Path | None = None  # scratch space for stages; default: system temp

    # POST /v1/episodes/{id}/render: largest image, loaded NeRFs kept in memory, torch device.
    render_max_pixels: int = Field(1024 * 1024, gt=0)
    render_model_cache_size: int = Field(2, ge=1)
    render_device: Literal["auto", "cpu", "cuda"] = "auto"

    def tenants_by_key(self) -> dict[str, str]:
        pairs = [p.strip() for p in self.api_keys.split(",") if p.strip()]
        out: dict[str, str] = {}
        for pair in pairs:
            key, sep, tenant = pair.partition(":")
            if not sep or not key or not tenant:
                raise ValueError(f"SITCOMS3D_API_KEYS entry {pair!r} is not 'key:tenant'")
            out[key] = tenant
        return out

    def celery_broker(self) -> str:
        return self.broker_url or self.redis_url
