"""Service configuration from environment variables (prefix SITCOMS3D_). One Settings object, passed explicitly."""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict


class TenantSources(BaseModel):
    """Where one tenant may point a source. The service's own store is refused whatever is listed here."""

    # shared.stage_contract.StrictModel's config; importing it here would be circular (it imports the store).
    model_config = ConfigDict(extra="forbid")

    s3: list[str] = []  # s3://bucket/prefix roots; a tenant with none may not submit S3 sources
    folder: list[Path] | None = None  # server folder roots; None: `<root>/<tenant>` under each of `allowed_roots`

    @field_validator("s3")
    @classmethod
    def _s3_urls(cls, urls: list[str]) -> list[str]:
        for url in urls:
            if not url.startswith("s3://") or not url[5:].partition("/")[0]:
                raise ValueError(f"{url!r} is not an s3://bucket/prefix URL")
        return urls


class TenantLimits(BaseModel):
    """What one tenant may use at once; None lifts a limit."""

    model_config = ConfigDict(extra="forbid")

    requests_per_minute: int | None = Field(1200, gt=0)
    max_active_pipelines: int | None = Field(20, gt=0)  # pipelines queued or running
    max_upload_bytes: int | None = Field(None, gt=0)  # one upload; None: the service's max_upload_bytes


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

    # A tenant without its own `folder` roots may read server-side episode folders only under `<root>/<tenant>` for
    # a root listed here (its tenant id as one folder name): never another tenant's folder.
    allowed_roots: list[Path] = Field(default_factory=lambda: [Path("./data/episodes")])
    # Per-tenant source roots, e.g. '{"ta": {"s3": ["s3://media-ta/"], "folder": ["/data/ta"]}}'. A tenant's own
    # `folder` list replaces its folders under `allowed_roots`; S3 sources are accepted only under its `s3` roots.
    tenant_sources: dict[str, TenantSources] = {}
    # Limits of a tenant without its own entry in `tenant_limits` (JSON, e.g. '{"ta": {"requests_per_minute": 60}}').
    default_tenant_limits: TenantLimits = TenantLimits()
    tenant_limits: dict[str, TenantLimits] = {}
    max_upload_bytes: int = 2 * 1024**3
    max_upload_file_bytes: int = 512 * 1024**2
    max_json_body_bytes: int = Field(1024**2, gt=0)  # JSON request bodies (an episode's options, a render)

    # How long an Idempotency-Key stays bound to the episode (and the request) that first used it.
    idempotency_ttl_s: int = Field(24 * 3600, ge=60)

    # Webhooks (services/worker/webhooks.py): per-tenant HMAC secrets (JSON {"tenant": "secret"}); a tenant without
    # one may not ask for a webhook. Failed deliveries are retried after 5 s, 10 s, 20 s … (at most an hour apart).
    webhook_secrets: dict[str, str] = {}
    webhook_timeout_s: float = Field(10.0, gt=0)
    webhook_max_attempts: int = Field(8, ge=1)
    webhook_backoff_s: float = Field(5.0, gt=0)
    webhook_max_backoff_s: float = Field(3600.0, gt=0)

    # Comma-separated "key:tenant" or "sha256:<hex digest>:tenant" entries, several per tenant allowed, e.g.
    # "k1:acme,sha256:9f…:globex" (services/api/keys.py; `sitcoms3d api-key KEY TENANT` prints the hashed form).
    api_keys: str = ""

    # A running job holds a lease that its worker renews every `heartbeat_interval_s()`; once a dead worker's lease
    # expires, a re-delivered task or the reaper takes the job over.
    lease_ttl_s: int = Field(30, ge=2)
    # Redis re-delivers a task whose worker stopped renewing its claim for this long (a running task renews it).
    visibility_timeout_s: int = Field(60, ge=2)
    # Seconds between the broker's sweeps for expired claims, and between reaper passes in each worker.
    unacked_restore_interval_s: int = Field(5, ge=1)
    reap_interval_s: float = Field(15.0, gt=0)
    # A job started this many times without reaching a terminal state is failed (error `attempts_exhausted`).
    max_job_attempts: int = Field(5, ge=1)
    # How long a worker's Redis calls keep retrying through a Redis outage before giving up.
    redis_retry_s: float = Field(60.0, ge=0)
    stage_time_limit_s: int = 10 * 3600
    log_format: Literal["text", "json"] = "text"  # json: one object per line with job_id, tenant, stage (shared/logs.py)
    # Scratch space for stages and upload staging; default: system temp. On the local store's file system, an
    # upload is renamed into the store (written once) rather than copied.
    work_dir: Path | None = None
    # Left-overs of killed processes (upload staging, store files of episodes never recorded, `.part` writes) are
    # swept once this old; a dead job's scratch folder once its lease has lapsed (services/worker/sweep.py).
    sweep_grace_s: int = Field(3600, ge=60)
    sweep_interval_s: float = Field(600.0, gt=0)

    # POST /v1/episodes/{id}/render: largest image, loaded NeRFs kept in memory, torch device.
    render_max_pixels: int = Field(1024 * 1024, gt=0)
    # Renders at once per API process (more answer 503 at once), the time one may take (checked between bands of
    # render_band_pixels: a bigger image is refused with 422, and memory stays bounded by a band).
    render_concurrency: int = Field(1, ge=1)
    render_time_limit_s: float = Field(60.0, gt=0)
    render_band_pixels: int = Field(32768, gt=0)
    render_model_cache_size: int = Field(2, ge=1)
    render_device: Literal["auto", "cpu", "cuda"] = "auto"

    def scratch_root(self) -> Path:
        return self.work_dir or Path(tempfile.gettempdir())

    def upload_staging_root(self) -> Path:
        """Where the API receives multipart uploads (services/api/uploads.py); swept by services/worker/sweep.py."""
        return self.scratch_root() / "sitcoms3d-uploads"

    def limits_for(self, tenant: str) -> TenantLimits:
        return self.tenant_limits.get(tenant, self.default_tenant_limits)

    def upload_limit_for(self, tenant: str) -> int:
        own = self.limits_for(tenant).max_upload_bytes
        return min(own, self.max_upload_bytes) if own else self.max_upload_bytes

    def celery_broker(self) -> str:
        return self.broker_url or self.redis_url

    def heartbeat_interval_s(self) -> float:
        """How often a running job renews its lease and its broker claim: four beats before either lapses."""
        return min(self.lease_ttl_s, self.visibility_timeout_s) / 4
