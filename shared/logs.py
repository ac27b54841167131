"""Process logging: plain text, or one JSON object per line (`SITCOMS3D_LOG_FORMAT=json`) carrying the job, tenant
and stage a line was written for (set by the worker around each job with `job_log_context`)."""

from __future__ import annotations

import contextvars
import json
import logging
from collections.abc import Iterator
from contextlib import contextmanager
from datetime import datetime, timezone
from typing import Literal

LogFormat = Literal["text", "json"]
_JOB_FIELDS: contextvars.ContextVar[dict[str, str]] = contextvars.ContextVar("sitcoms3d_job_fields", default={})


@contextmanager
def job_log_context(**fields: str | None) -> Iterator[None]:
    token = _JOB_FIELDS.set({**_JOB_FIELDS.get(), **{k: v for k, v in fields.items() if v is not None}})
    try:
        yield
    finally:
        _JOB_FIELDS.reset(token)


class JobFields(logging.Filter):
    """Puts the current job's fields on every record (so text formats may use them too)."""

    def filter(self, record: logging.LogRecord) -> bool:
        for key, value in _JOB_FIELDS.get().items():
            setattr(record, key, value)
        return True


class JsonFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        line = {"time": datetime.fromtimestamp(record.created, timezone.utc).isoformat(), "level": record.levelname,
                "logger": record.name, "message": record.getMessage()}
        line.update({k: v for k, v in _JOB_FIELDS.get().items()})
        if record.exc_info:
            line["exception"] = self.formatException(record.exc_info)
        return json.dumps(line, default=str)


def apply_format(handler: logging.Handler, fmt: LogFormat) -> None:
    handler.addFilter(JobFields())
    if fmt == "json":
        handler.setFormatter(JsonFormatter())


def configure_logging(fmt: LogFormat, level: int = logging.INFO) -> None:
    """Give the root logger one stream handler in `fmt` (the process entry points call this once)."""
    root = logging.getLogger()
    handler = logging.StreamHandler()
    apply_format(handler, fmt)
    root.handlers = [handler]
    root.setLevel(level)
