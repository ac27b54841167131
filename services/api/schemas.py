"""HTTP request and response bodies."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Generic, Literal, TypeVar

from pydantic import BaseModel, Field

from shared.contracts.cameras import CamerasFile
from shared.contracts.jobs import JobError, JobState, Stage
from shared.errors import ErrorCode

T = TypeVar("T")


class FolderSource(BaseModel):
    kind: Literal["folder"] = "folder"
    path: str = Field(description="server-side folder under one of the configured allowed roots")


class S3Source(BaseModel):
    kind: Literal["s3"] = "s3"
    url: str = Field(description="s3://bucket/prefix holding the episode's files")


class EpisodeCreate(BaseModel):
    source: Annotated[FolderSource | S3Source, Field(discriminator="kind")]
    stages: list[Stage] = [Stage.SFM]
    options: dict = Field(default_factory=dict, description='per-stage overrides, e.g. {"sfm": {"sfm": {...}}}')
    cameras: CamerasFile | None = Field(None, description="known cameras: the SfM stage skips reconstruction")


class EpisodeCreated(BaseModel):
    episode_id: str
    pipeline_job_id: str
    stage_job_ids: dict[Stage, str]
    created: bool = Field(description="false when an earlier request with the same Idempotency-Key made it")


class EpisodeOut(BaseModel):
    id: str
    source_kind: str
    stages: list[Stage]
    pipeline_job_id: str
    stage_job_ids: dict[Stage, str]
    created_at: datetime


class JobOut(BaseModel):
    id: str
    episode_id: str
    kind: Literal["pipeline", "stage"]
    stage: Stage | None
    parent_id: str | None
    children: list[str]
    state: JobState
    progress: float
    message: str
    warnings: list[str]
    error: JobError | None
    artifacts: list[str]
    attempts: int
    created_at: datetime
    updated_at: datetime
    started_at: datetime | None
    finished_at: datetime | None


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
