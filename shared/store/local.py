"""Local-folder backend (the default). Atomic writes: temp file in the same folder, then rename."""

from __future__ import annotations

import errno
import os
import shutil
from collections.abc import Iterator
from pathlib import Path

from shared.store.base import ObjectInfo, ObjectNotFound, ObjectStore, check_range, temp_beside, validate_key


class LocalStore(ObjectStore):
    def __init__(self, root: Path) -> None:
        self.root = Path(root).resolve()
        self.root.mkdir(parents=True, exist_ok=True)

    def _path(self, key: str) -> Path:
        return self.root / validate_key(key)

    def _atomic_write(self, key: str, write) -> None:
        dest = self._path(key)
        dest.parent.mkdir(parents=True, exist_ok=True)
        tmp = temp_beside(dest)
        try:
            with open(tmp, "wb") as fh:
                write(fh)
            os.replace(tmp, dest)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise

    def put_bytes(self, key: str, data: bytes) -> None:
        self._atomic_write(key, lambda fh: fh.write(data))

    def put_file(self, key: str, path: Path) -> None:
        def copy(fh) -> None:
            with open(path, "rb") as src:
                shutil.copyfileobj(src, fh, 1 << 20)

        self._atomic_write(key, copy)

    def move_file(self, key: str, path: Path) -> None:
        dest = self._path(key)
        dest.parent.mkdir(parents=True, exist_ok=True)
        try:
            os.replace(path, dest)  # atomic, and no byte rewritten
        except OSError as exc:
            if exc.errno != errno.EXDEV:
                raise
            super().move_file(key, path)  # another file system: copied (atomically), then removed

    def get_bytes(self, key: str) -> bytes:
        try:
            return self._path(key).read_bytes()
        except (FileNotFoundError, IsADirectoryError) as exc:
            raise ObjectNotFound(f"no object {key!r}") from exc

    def get_file(self, key: str, dest: Path) -> Path:
        src = self._path(key)
        if not src.is_file():
            raise ObjectNotFound(f"no object {key!r}")
        dest.parent.mkdir(parents=True, exist_ok=True)
        tmp = temp_beside(dest)
        try:
            shutil.copyfile(src, tmp)
            os.replace(tmp, dest)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
        return dest

    def iter_chunks(self, key: str, chunk_size: int = 1 << 20) -> Iterator[bytes]:
        path = self._path(key)
        if not path.is_file():
            raise ObjectNotFound(f"no object {key!r}")

        def gen() -> Iterator[bytes]:
            with open(path, "rb") as fh:
                while chunk := fh.read(chunk_size):
                    yield chunk

        return gen()

    def get_range(self, key: str, start: int, length: int) -> bytes:
        check_range(start, length)
        try:
            with open(self._path(key), "rb") as fh:
                fh.seek(start)
                return fh.read(length)
        except (FileNotFoundError, IsADirectoryError) as exc:
            raise ObjectNotFound(f"no object {key!r}") from exc

    def size(self, key: str) -> int:
        path = self._path(key)
        if not path.is_file():
            raise ObjectNotFound(f"no object {key!r}")
        return path.stat().st_size

    def version(self, key: str) -> str:
        path = self._path(key)
        if not path.is_file():
            raise ObjectNotFound(f"no object {key!r}")
        st = path.stat()
        return f"{st.st_ino}-{st.st_mtime_ns}-{st.st_size}"  # an atomic replace gives a new inode even within one mtime tick

    def list(self, prefix: str = "") -> list[ObjectInfo]:
        # Walk only the deepest folder the prefix names, then filter by the full prefix.
        folder_part = prefix.rsplit("/", 1)[0] if "/" in prefix else ""
        base = self.root / folder_part if folder_part else self.root
        if not base.is_dir():
            return []
        out = []
        for path in base.rglob("*"):
            if not path.is_file() or path.name.endswith(".part"):
                continue
            key = path.relative_to(self.root).as_posix()
            if key.startswith(prefix):
                stat = path.stat()
                out.append(ObjectInfo(key=key, size=stat.st_size, modified=stat.st_mtime))
        return sorted(out, key=lambda i: i.key)

    def delete(self, key: str) -> None:
        self._path(key).unlink(missing_ok=True)

    def remove_stale_partials(self, before: float) -> int:
        """Delete `.part` files (writes a killed process never finished) last touched before `before`; bytes freed."""
        freed = 0
        for path in self.root.rglob("*.part"):
            try:
                stat = path.stat()
                if path.is_file() and stat.st_mtime < before:
                    path.unlink()
                    freed += stat.st_size
            except FileNotFoundError:
                continue
        return freed

    def ping(self) -> None:
        if not os.access(self.root, os.W_OK):
            raise OSError(f"store root {self.root} is not writable")


def linked_copy(src: Path, dst: Path, leave_out: tuple[str, ...] = ()) -> None:
    """A copy of the local store folder `src` at `dst` (replaced), its files hard-linked where the file system
    allows: the store writes by rename, so a linked file is never changed in place. `leave_out`: top-level names
    not copied."""
    def link_or_copy(a: str, b: str) -> None:
        try:
            os.link(a, b)
        except OSError:  # another file system
            shutil.copy2(a, b)

    shutil.rmtree(dst, ignore_errors=True)
    shutil.copytree(src, dst, copy_function=link_or_copy,
                    ignore=lambda d, names: [n for n in names if Path(d) == Path(src) and n in leave_out])
