"""What stage code may ask of whoever runs it (a Celery worker or the command line)."""

from __future__ import annotations

from typing import Protocol

from shared.errors import Cancelled


class StageContext(Protocol):
    def progress(self, fraction: float, message: str) -> None:
        """Report progress of this stage, 0..1, with a short human-readable message."""

    def warn(self, message: str) -> None:
        """Record a non-fatal problem on the job (a skipped file, an unregistered frame)."""

    def cancelled(self) -> bool:
        """True once the user has cancelled the job: stop at the next safe point."""


def raise_if_cancelled(ctx: StageContext) -> None:
    if ctx.cancelled():
        raise Cancelled("job cancelled by the user")


class SilentContext:
    """A context for library use and tests: no reporting, never cancelled; warnings are kept."""

    def __init__(self) -> None:
        self.warnings: list[str] = []
        self.events: list[tuple[float, str]] = []

    def progress(self, fraction: float, message: str) -> None:
        self.events.append((fraction, message))

    def warn(self, message: str) -> None:
        self.warnings.append(message)

    def cancelled(self) -> bool:
        return False


class ScaledContext:
    """Maps a sub-step's progress 0..1 onto [start, end] of the enclosing stage's progress."""

    def __init__(self, inner: StageContext, start: float, end: float) -> None:
        self.inner, self.start, self.end = inner, start, end

    def progress(self, fraction: float, message: str) -> None:
        self.inner.progress(self.start + (self.end - self.start) * min(max(fraction, 0.0), 1.0), message)

    def warn(self, message: str) -> None:
        self.inner.warn(message)

    def cancelled(self) -> bool:
        return self.inner.cancelled()
