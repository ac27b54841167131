"""Multipart uploads read as a stream: every limit is checked while the bytes arrive, file parts go straight to a
staging folder in the work dir (written and hashed off the event loop), and the folder is removed on every exit path
by the caller (`staging_dir`, off the event loop too). A 1 GB body without Content-Length is refused after the first
limit's worth of bytes, not after it sits on disk. The store then takes each staged file by rename where it shares
the work dir's file system (`ObjectStore.move_file`): its bytes are written once. (Copying them a second time
right before the episode's record made Redis' append-only fsync wait 0.2-0.5 s, and /healthz's PING with it.)"""

from __future__ import annotations

import hashlib
import os
import shutil
import tempfile
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

from anyio import CancelScope, to_thread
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


@asynccontextmanager
async def staging_dir(root: Path) -> AsyncIterator[Path]:
    """A private folder under `root` (Settings.upload_staging_root()), gone afterwards whatever happens. Removed on a
    thread: unlinking a few hundred MiB on ext4 took 50-110 ms, a stall of every other request on the loop."""
    root.mkdir(parents=True, exist_ok=True)
    path = Path(tempfile.mkdtemp(prefix="upload-", dir=root))
    try:
        yield path
    finally:
        with CancelScope(shield=True):  # a cancelled request still cleans up
            await to_thread.run_sync(shutil.rmtree, path, True)


class _StagedFile:
    """One file part being written to staging, hashed on the way; each call runs on a thread."""

    def __init__(self, path: Path) -> None:
        # owner-only, as the store's own writes (mkstemp): the file becomes the stored object by rename
        self.handle: BinaryIO = os.fdopen(os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600), "wb")
        self.digest = hashlib.sha256()

    def write(self, data: bytes) -> None:
        self.digest.update(data)
        self.handle.write(data)

    def close(self) -> str:
        """Close; the file's sha256."""
        self.handle.close()
        return self.digest.hexdigest()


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
    staged: _StagedFile | None = None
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
                    staged = await to_thread.run_sync(_StagedFile, current.path)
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
                    await to_thread.run_sync(staged.write, data)  # type: ignore[union-attr]
                else:  # end of a part
                    if current is None:
                        out.fields[field_name or ""] = bytes(field_bytes)
                    else:
                        current.sha256 = await to_thread.run_sync(staged.close)  # type: ignore[union-attr]
                        out.files.append(current)
                        current, staged = None, None
            collector.events.clear()
        parser.finalize()
    finally:
        if staged is not None:
            staged.handle.close()
    return out
