"""Job and episode records, as kept in Redis and served by the API."""

from __future__ import annotations

from datetime import datetime, timezone
from enum import Enum
from typing import Literal

from pydantic import BaseModel, Field

from shared.errors import ErrorCode


def utcnow() -> datetime:
    return datetime.now(timezone.utc)


class Stage(str, Enum):
    INGEST = "ingest"
    SFM = "sfm"
    NERF = "nerf"
    HUMANS = "humans"
    ANALYTICS = "analytics"


STAGE_ORDER: tuple[Stage, ...] = (Stage.INGEST, Stage.SFM, Stage.NERF, Stage.HUMANS, Stage.ANALYTICS)


class JobState(str, Enum):
    QUEUED = "queued"
    RUNNING = "running"
    SUCCEEDED = "succeeded"
    FAILED = "failed"
    CANCELLED = "cancelled"

    @property
    def terminal(self) -> bool:
        return self in (JobState.SUCCEEDED, JobState.FAILED, JobState.CANCELLED)


class IdempotencyClaim(BaseModel):
    """What an Idempotency-Key is bound to: the episode its first request made and a digest of that request."""

    episode_id: str
    fingerprint: str

    @classmethod
    def parse_stored(cls, raw: bytes) -> "IdempotencyClaim":
        if not raw.startswith(b"{"):  # written before claims carried a fingerprint: the bare episode id
            return cls(episode_id=raw.decode(), fingerprint="")
        return cls.model_validate_json(raw)


class JobError(BaseModel):
    code: ErrorCode
    message: str


class JobView(BaseModel):
    """A job as its tenant sees it (the API's JobOut); the stored record adds what only the service needs."""

    id: str
    episode_id: str
    kind: Literal["pipeline", "stage"]
    stage: Stage | None = None
    parent_id: str | None = None
    children: list[str] = []
    state: JobState = JobState.QUEUED
    progress: float = Field(0.0, ge=0.0, le=1.0)
    message: str = ""
    warnings: list[str] = []
    error: JobError | None = None
    artifacts: list[str] = []  # keys relative to the episode's prefix in the store
    attempts: int = 0
    created_at: datetime = Field(default_factory=utcnow)
    updated_at: datetime = Field(default_factory=utcnow)
    started_at: datetime | None = None
    finished_at: datetime | None = None


class JobRecord(JobView):
    """A job as kept in Redis."""

    tenant: str


class EpisodeSource(BaseModel):
    kind: Literal["folder", "s3", "upload"]
    location: str  # server path, s3://bucket/prefix, or the store prefix holding the upload


class EpisodeView(BaseModel):
    """An episode as its tenant sees it (the API's EpisodeOut adds the source's kind)."""

    id: str
    stages: list[Stage]
    pipeline_job_id: str
    stage_job_ids: dict[Stage, str]
    created_at: datetime = Field(default_factory=utcnow)


class EpisodeRecord(EpisodeView):
    """An episode as kept in Redis."""

    tenant: str
    source: EpisodeSource
    # The user's explicit options (services.pipeline.options.PipelineOptions dumped with exclude_unset, so the
    # preset still supplies everything the user left out); validated again by the worker.
    options: dict = {}
    webhook_url: str | None = None  # POSTed (HMAC-signed) when the pipeline ends: services/worker/webhooks.py

    def artifact_prefix(self) -> str:
        return episode_prefix(self.tenant, self.id)


def episode_prefix(tenant: str, episode_id: str) -> str:
    return f"tenants/{tenant}/episodes/{episode_id}"


class WebhookDelivery(BaseModel):
    """One pending notification in the outbox (Redis): sent, and retried with back-off, by the workers' reapers."""

    id: str
    tenant: str
    url: str
    body: dict
    attempts: int = 0
    last_error: str = ""
