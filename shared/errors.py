"""Typed errors. Every failure a user can cause or meet carries a stable code the API and job records expose."""

from __future__ import annotations

from enum import Enum


class ErrorCode(str, Enum):
    EMPTY_EPISODE = "empty_episode"  # the folder holds nothing at all
    NO_READABLE_MEDIA = "no_readable_media"  # files, but no image or video that could be decoded
    UNSUPPORTED_TYPE = "unsupported_type"
    FILE_TOO_LARGE = "file_too_large"
    PATH_NOT_ALLOWED = "path_not_allowed"  # outside the configured allowed roots
    NOT_FOUND = "not_found"
    RATE_LIMITED = "rate_limited"  # the tenant's request rate or number of unfinished pipelines is at its limit
    IDEMPOTENCY_CONFLICT = "idempotency_conflict"  # the key was used for another request, or that one is unfinished
    UNAUTHORIZED = "unauthorized"  # missing or unknown API key
    INVALID_INPUT = "invalid_input"  # malformed manifest, cameras file, keypoints, request body
    STAGE_NOT_AVAILABLE = "stage_not_available"  # a stage that is not built yet
    MISSING_ARTIFACT = "missing_artifact"  # a stage's input from an earlier stage is absent
    RECONSTRUCTION_FAILED = "reconstruction_failed"  # SfM found no model
    CANCELLED = "cancelled"
    TRANSIENT = "transient"  # infrastructure hiccup (broker, store): retried
    ATTEMPTS_EXHAUSTED = "attempts_exhausted"  # started too many times without finishing (its workers died)
    INTERNAL = "internal"


class Sitcoms3dError(Exception):
    """Base of every error the product raises on purpose."""

    code: ErrorCode = ErrorCode.INTERNAL
    retryable: bool = False

    def __init__(self, message: str, code: ErrorCode | None = None) -> None:
        super().__init__(message)
        self.message = message
        if code is not None:
            self.code = code


class InputError(Sitcoms3dError):
    """The user's input is wrong: fix it and resubmit. Never retried."""

    code = ErrorCode.INVALID_INPUT


class StageNotAvailable(Sitcoms3dError):
    code = ErrorCode.STAGE_NOT_AVAILABLE


class MissingArtifact(Sitcoms3dError):
    code = ErrorCode.MISSING_ARTIFACT


class ReconstructionFailed(Sitcoms3dError):
    code = ErrorCode.RECONSTRUCTION_FAILED


class Cancelled(Sitcoms3dError):
    code = ErrorCode.CANCELLED


class TransientError(Sitcoms3dError):
    """A failure worth retrying with back-off (store or broker unreachable)."""

    code = ErrorCode.TRANSIENT
    retryable = True


class RateLimited(Sitcoms3dError):
    """Over a per-tenant limit: answered 429 with Retry-After."""

    code = ErrorCode.RATE_LIMITED
    retryable = True

    def __init__(self, message: str, retry_after_s: int) -> None:
        super().__init__(message)
        self.retry_after_s = max(1, retry_after_s)
