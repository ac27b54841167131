"""Multipart uploads read as a stream: every limit is checked while the bytes arrive, file parts go straight to a
staging folder in the work dir (written off the event loop, hashed on the way), and the folder is removed on every
exit path by the caller (`staging_dir`). A 1 GB body without Content-Length is refused after the first limit's
worth of bytes, not after it sits on disk."""

from __future__ import annotations

import hashlib
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

from anyio import to_thread
from fastapi import Request
from python_multipart.exceptions import MultipartParseError
from python_multipart.multipart import MultipartParser, parse_options_header

from shared.errors import ErrorCode, InputError, Sitcoms3dError

MAX_FIELDS = 100
MAX_FILES = 100_000


@dataclass(frozen=True)
class UploadLimits:
    max_file_bytes: int
    max_total_bytes: int
    max_field_bytes: int


@dataclass
class ReceivedFile:
    name: str  # the part's filename as sent (validated by the caller)
    field: str
    path: Path  # in the staging folder
    size: int = 0
    sha256: str = ""


@dataclass
class ReceivedUpload:
    files: list[ReceivedFile] = field(default_factory=list)
    fields: dict[str, bytes] = field(default_factory=dict)


@contextmanager
def staging_dir(root: Path) -> Iterator[Path]:
    """A private folder under `root` (Settings.upload_staging_root()), gone afterwards whatever happens."""
    root.mkdir(parents=True, exist_ok=True)
    path = Path(tempfile.mkdtemp(prefix="upload-", dir=root))
    try:
        yield path
    finally:
        shutil.rmtree(path, ignore_errors=True)


def _too_large(what: str, limit: int) -> Sitcoms3dError:
    return Sitcoms3dError(f"{what} exceeds {limit} bytes", ErrorCode.FILE_TOO_LARGE)


class _PartCollector:
    """python-multipart's callbacks, turned into a queue of events the async reader handles between chunks."""

    def __init__(self) -> None:
        self.events: list[tuple[str, object]] = []
        self._header_name = b""
        self._header_value = b""
        self._disposition = b""

    def callbacks(self) -> dict:
        return {"on_part_begin": self._begin, "on_part_data": self._data, "on_part_end": self._end,
                "on_header_field": self._header_field, "on_header_value": self._header_val,
                "on_header_end": self._header_end, "on_headers_finished": self._headers_done}

    def _begin(self) -> None:
        self._disposition = b""

    def _header_field(self, data: bytes, start: int, end: int) -> None:
        self._header_name += data[start:end]

    def _header_val(self, data: bytes, start: int, end: int) -> None:
        self._header_value += data[start:end]

    def _header_end(self) -> None:
        if self._header_name.lower() == b"content-disposition":
            self._disposition = self._header_value
        self._header_name, self._header_value = b"", b""

    def _headers_done(self) -> None:
        _, options = parse_options_header(self._disposition)
        if b"name" not in options:
            raise InputError('a multipart part has no Content-Disposition "name"')
        name = options[b"name"].decode("utf-8", "replace")
        filename = options[b"filename"].decode("utf-8", "replace") if b"filename" in options else None
        self.events.append(("start", (name, filename)))

    def _data(self, data: bytes, start: int, end: int) -> None:
        self.events.append(("data", data[start:end]))

    def _end(self) -> None:
        self.events.append(("end", None))


async def receive_multipart(request: Request, limits: UploadLimits, staging: Path) -> ReceivedUpload:
    """Read a multipart body into `staging` (files) and memory (small fields), enforcing `limits` as it streams."""
    _, params = parse_options_header(request.headers.get("content-type", ""))
    boundary = params.get(b"boundary")
    if not boundary:
        raise InputError("the multipart body has no boundary")
    collector = _PartCollector()
    parser = MultipartParser(boundary, collector.callbacks())
    out = ReceivedUpload()
    current: ReceivedFile | None = None
    handle: BinaryIO | None = None
    digest = hashlib.sha256()
    field_name: str | None = None
    field_bytes = bytearray()
    file_total = 0
    try:
        async for chunk in request.stream():
            try:
                parser.write(chunk)
            except MultipartParseError as exc:
                raise InputError(f"the multipart body is malformed: {exc}") from exc
            for kind, value in collector.events:
                if kind == "start":
                    name, filename = value  # type: ignore[misc]
                    if filename is None:
                        if len(out.fields) >= MAX_FIELDS:
                            raise InputError(f"more than {MAX_FIELDS} form fields")
                        field_name, field_bytes = name, bytearray()
                        continue
                    if len(out.files) >= MAX_FILES:
                        raise InputError(f"more than {MAX_FILES} files in one upload")
                    current = ReceivedFile(name=filename, field=name, path=staging / f"{len(out.files):06d}.part")
                    handle = await to_thread.run_sync(current.path.open, "wb")
                    digest = hashlib.sha256()
                elif kind == "data":
                    data: bytes = value  # type: ignore[assignment]
                    if current is None:
                        field_bytes += data
                        if len(field_bytes) > limits.max_field_bytes:
                            raise _too_large(f"form field {field_name!r}", limits.max_field_bytes)
                        continue
                    current.size += len(data)
                    file_total += len(data)
                    if current.size > limits.max_file_bytes:
                        raise _too_large(f"file {current.name!r}", limits.max_file_bytes)
                    if file_total > limits.max_total_bytes:
                        raise _too_large("the upload", limits.max_total_bytes)
                    digest.update(data)
                    await to_thread.run_sync(handle.write, data)  # type: ignore[union-attr]
                else:  # end of a part
                    if current is None:
                        out.fields[field_name or ""] = bytes(field_bytes)
                    else:
                        await to_thread.run_sync(handle.close)  # type: ignore[union-attr]
                        current.sha256 = digest.hexdigest()
                        out.files.append(current)
                        current, handle = None, None
            collector.events.clear()
        parser.finalize()
    finally:
        if handle is not None:
            handle.close()
    return out
