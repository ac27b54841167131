"""The store interface. Keys are relative posix paths; writes are atomic (a reader never sees half an object)."""

from __future__ import annotations

import io
import json
import os
import tempfile
from abc import ABC, abstractmethod
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO, TypeVar

from pydantic import BaseModel

from shared.errors import ErrorCode, InputError, Sitcoms3dError
from shared.paths import check_path_text

M = TypeVar("M", bound=BaseModel)


class ObjectNotFound(Sitcoms3dError):
    code = ErrorCode.NOT_FOUND


class ObjectInfo(BaseModel):
    key: str
    size: int
    modified: float = 0.0  # unix time of the last write (0 where the store does not say)


MAX_KEY_BYTES = 1024  # S3's limit; keeps a local store's paths far below PATH_MAX


def validate_key(key: str) -> str:
    parts = key.split("/")
    if not key or key.startswith("/") or "\\" in key or any(p in ("", ".", "..") for p in parts):
        raise InputError(f"invalid object key {key!r}")
    return check_path_text(key, "object key", MAX_KEY_BYTES)


def join_key(*parts: str) -> str:
    return "/".join(p.strip("/") for p in parts if p.strip("/"))


class ObjectStore(ABC):
    @abstractmethod
    def put_bytes(self, key: str, data: bytes) -> None: ...

    @abstractmethod
    def put_file(self, key: str, path: Path) -> None: ...

    def move_file(self, key: str, path: Path) -> None:
        """`put_file` that consumes `path`: afterwards it is gone (a local store renames it into place when it is
        on the store's file system, so the bytes are written once)."""
        self.put_file(key, path)
        path.unlink(missing_ok=True)

    @abstractmethod
    def get_bytes(self, key: str) -> bytes: ...

    @abstractmethod
    def get_file(self, key: str, dest: Path) -> Path: ...

    @abstractmethod
    def iter_chunks(self, key: str, chunk_size: int = 1 << 20) -> Iterator[bytes]: ...

    @abstractmethod
    def get_range(self, key: str, start: int, length: int) -> bytes:
        """Bytes [start, start + length) of the object (fewer at its end, none past it); raises ObjectNotFound,
        and ValueError for a negative start or length (see `check_range`)."""

    @abstractmethod
    def size(self, key: str) -> int:
        """Size in bytes; raises ObjectNotFound."""

    @abstractmethod
    def version(self, key: str) -> str:
        """A token that changes whenever the object is rewritten (ETag, or mtime and size); raises ObjectNotFound."""

    @abstractmethod
    def list(self, prefix: str = "") -> list[ObjectInfo]:
        """Objects whose key starts with `prefix` (a folder-like prefix ending in '/' or empty), sorted."""

    @abstractmethod
    def delete(self, key: str) -> None: ...

    @abstractmethod
    def ping(self) -> None:
        """Raise if the store cannot be reached."""

    def open(self, key: str, buffer_size: int = 1 << 16) -> BinaryIO:
        """A seekable read-only file over the object that fetches only the ranges read (e.g. a zip's
        directory and one member's first bytes); raises ObjectNotFound."""
        return io.BufferedReader(RangeReader(self, key), buffer_size)  # type: ignore[return-value]

    def exists(self, key: str) -> bool:
        try:
            self.size(key)
            return True
        except ObjectNotFound:
            return False

    def put_json(self, key: str, obj: BaseModel | dict | list) -> None:
        if isinstance(obj, BaseModel):
            text = obj.model_dump_json(by_alias=True, indent=1)
        else:
            text = json.dumps(obj, indent=1)
        self.put_bytes(key, text.encode())

    def get_json(self, key: str) -> dict | list:
        return json.loads(self.get_bytes(key))

    def get_model(self, key: str, model: type[M]) -> M:
        return model.model_validate_json(self.get_bytes(key))

    def put_tree(self, prefix: str, folder: Path) -> list[str]:
        """Upload every file under `folder` to `prefix/<relative path>`; returns the keys written."""
        keys = []
        for path in sorted(p for p in folder.rglob("*") if p.is_file()):
            key = join_key(prefix, path.relative_to(folder).as_posix())
            self.put_file(key, path)
            keys.append(key)
        return keys

    def get_tree(self, prefix: str, folder: Path) -> list[Path]:
        """Download every object under `prefix/` into `folder`, keeping relative paths."""
        prefix = prefix.rstrip("/") + "/" if prefix else ""
        out = []
        for info in self.list(prefix):
            out.append(self.get_file(info.key, folder / info.key[len(prefix):]))
        return out

    def delete_prefix(self, prefix: str) -> int:
        items = self.list(prefix)
        for info in items:
            self.delete(info.key)
        return len(items)


class PrefixedStore(ObjectStore):
    """A view of another store under a key prefix, so stage code writes relative keys (`cameras.json`)."""

    def __init__(self, inner: ObjectStore, prefix: str) -> None:
        self.inner = inner
        self.prefix = prefix.strip("/")

    def _k(self, key: str) -> str:
        return join_key(self.prefix, validate_key(key)) if self.prefix else validate_key(key)

    def put_bytes(self, key: str, data: bytes) -> None:
        self.inner.put_bytes(self._k(key), data)

    def put_file(self, key: str, path: Path) -> None:
        self.inner.put_file(self._k(key), path)

    def move_file(self, key: str, path: Path) -> None:
        self.inner.move_file(self._k(key), path)

    def get_bytes(self, key: str) -> bytes:
        return self.inner.get_bytes(self._k(key))

    def get_file(self, key: str, dest: Path) -> Path:
        return self.inner.get_file(self._k(key), dest)

    def iter_chunks(self, key: str, chunk_size: int = 1 << 20) -> Iterator[bytes]:
        return self.inner.iter_chunks(self._k(key), chunk_size)

    def get_range(self, key: str, start: int, length: int) -> bytes:
        return self.inner.get_range(self._k(key), start, length)

    def size(self, key: str) -> int:
        return self.inner.size(self._k(key))

    def version(self, key: str) -> str:
        return self.inner.version(self._k(key))

    def list(self, prefix: str = "") -> list[ObjectInfo]:
        base = self.prefix + "/" if self.prefix else ""
        full = base + prefix
        return [ObjectInfo(key=i.key[len(base):], size=i.size) for i in self.inner.list(full)]

    def delete(self, key: str) -> None:
        self.inner.delete(self._k(key))

    def ping(self) -> None:
        self.inner.ping()


class RangeReader(io.RawIOBase):
    """Raw seekable reads of one stored object through `get_range` (wrap in a BufferedReader)."""

    def __init__(self, store: ObjectStore, key: str) -> None:
        self._store, self._key = store, key
        self._size = store.size(key)
        self._pos = 0

    def readable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return True

    def tell(self) -> int:
        return self._pos

    def seek(self, offset: int, whence: int = io.SEEK_SET) -> int:
        base = {io.SEEK_SET: 0, io.SEEK_CUR: self._pos, io.SEEK_END: self._size}[whence]
        if base + offset < 0:
            raise ValueError("negative seek position")
        self._pos = base + offset
        return self._pos

    def _read(self, n: int) -> bytes:
        n = max(min(n, self._size - self._pos), 0)  # nothing past the end
        if n == 0:
            return b""
        data = self._store.get_range(self._key, self._pos, n)
        if len(data) > n:
            raise OSError(f"asked for {n} bytes of {self._key!r}, got {len(data)}")
        self._pos += len(data)
        return data

    def readinto(self, buffer) -> int:
        view = memoryview(buffer).cast("B")
        data = self._read(len(view))
        view[: len(data)] = data
        return len(data)

    def readall(self) -> bytes:
        return self._read(self._size - self._pos)  # one request, not one per default-sized chunk


def check_range(start: int, length: int) -> None:
    if start < 0 or length < 0:
        raise ValueError(f"byte range needs start >= 0 and length >= 0, got start={start}, length={length}")


def temp_beside(dest: Path) -> Path:
    """A new empty temp file in `dest`'s folder, named short enough for a `dest` name of NAME_MAX bytes."""
    short = dest.name.encode("utf-8", "surrogateescape")[:64].decode("utf-8", "ignore")  # bytes count, not characters
    fd, tmp = tempfile.mkstemp(prefix=f".{short}.", suffix=".part", dir=dest.parent)
    os.close(fd)
    return Path(tmp)


def copy_stream_to_file(chunks: Iterator[bytes], dest: Path) -> Path:
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_beside(dest)
    try:
        with open(tmp, "wb") as fh:
            for chunk in chunks:
                fh.write(chunk)
        tmp.replace(dest)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return dest


__all__ = ["ObjectStore", "PrefixedStore", "ObjectInfo", "ObjectNotFound", "validate_key", "join_key"]
