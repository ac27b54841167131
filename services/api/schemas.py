"""HTTP request and response bodies."""

from __future__ import annotations

from typing import Annotated, Generic, Literal, TypeVar

from pydantic import BaseModel, Field

from services.pipeline.options import PipelineOptions
from shared.contracts.cameras import CamerasFile
from shared.contracts.jobs import EpisodeView, JobView, Stage
from shared.errors import ErrorCode
from shared.stage_contract import StrictModel

T = TypeVar("T")


WebhookUrl = Annotated[str, Field(max_length=2048, pattern=r"^https?://[^\s/?#]+[^\s]*$")]


class FolderSource(StrictModel):
    kind: Literal["folder"]  # required: it picks the source type
    path: str = Field(description="server-side folder under one of the configured allowed roots")


class S3Source(StrictModel):
    kind: Literal["s3"]
    url: str = Field(description="s3://bucket/prefix holding the episode's files")


class EpisodeCreate(StrictModel):
    source: Annotated[FolderSource | S3Source, Field(discriminator="kind")]
    stages: list[Stage] = [Stage.SFM]
    options: PipelineOptions = Field(
        default_factory=PipelineOptions,
        description='a preset and per-stage overrides, e.g. {"preset": "quick", "sfm": {"max_image_size": 1200}}; '
                    'an unknown key or a wrong value is refused (422)')
    cameras: CamerasFile | None = Field(None, description="known cameras: the SfM stage skips reconstruction")
    webhook_url: WebhookUrl | None = Field(None, description="POSTed, HMAC-signed with the tenant's webhook secret, "
                                                             "when the pipeline ends (README: Webhooks)")


class EpisodeCreated(BaseModel):
    episode_id: str
    pipeline_job_id: str
    stage_job_ids: dict[Stage, str]
    created: bool = Field(description="false when an earlier request with the same Idempotency-Key made it")
    dispatch: Literal["sent", "pending"] = Field(
        "sent", description="sent: the first stage's task is in the queue. pending: the episode is stored (it will "
                            "run: do not submit it again) but the broker refused its task; the workers' reaper "
                            "sends it within about two lease TTLs (SITCOMS3D_LEASE_TTL_S, 30 s)")


class EpisodeOut(EpisodeView):
    source_kind: str


class JobOut(JobView):
    """A job as the API serves it: the record without its tenant."""


class Page(BaseModel, Generic[T]):
    items: list[T]
    total: int
    offset: int
    limit: int


class ArtifactOut(BaseModel):
    key: str
    size: int
    url: str


class ErrorBody(BaseModel):
    code: ErrorCode
    message: str


class ErrorResponse(BaseModel):
    error: ErrorBody


class Health(BaseModel):
    status: Literal["ok", "degraded"]
    redis: str
    store: str


__all__ = ["CamerasFile", "EpisodeCreate", "EpisodeCreated", "EpisodeOut", "JobOut", "Page", "ArtifactOut",
           "ErrorResponse", "Health", "FolderSource", "S3Source"]
