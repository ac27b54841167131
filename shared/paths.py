"""Checks on user-given paths and names before they reach the file system (or an object store)."""

from __future__ import annotations

import os
from pathlib import Path

from shared.errors import InputError

NAME_MAX = 255  # bytes in one path component (Linux and the common file systems)
PATH_MAX = 4096  # bytes in a whole path (Linux)


def check_path_text(path: str, what: str = "path", max_bytes: int = PATH_MAX) -> str:
    """`path` unchanged, or InputError when no file system could hold it: a NUL byte, a component over
    NAME_MAX bytes, more than `max_bytes` in all. Called before any os call, which would raise
    ValueError or OSError (ENAMETOOLONG) instead."""
    shown = path if len(path) <= 80 else f"{path[:60]}...({len(path)} characters)"
    if "\0" in path:
        raise InputError(f"{what} {shown!r} holds a NUL byte")
    encoded = path.encode("utf-8", "surrogateescape")
    if len(encoded) > max_bytes:
        raise InputError(f"{what} {shown!r} is too long: {len(encoded)} bytes, at most {max_bytes}")
    longest = max(encoded.replace(b"\\", b"/").split(b"/"), key=len)
    if len(longest) > NAME_MAX:
        raise InputError(f"{what} {shown!r} has a name too long: {len(longest)} bytes, at most {NAME_MAX} per name")
    return path


def resolves_inside(path: Path, root: Path) -> bool:
    """Whether `path`, every symlink in it followed, is `root` (itself resolved) or lies under it: a link
    inside an episode folder pointing at another tenant's folder does not."""
    return Path(os.path.realpath(path)).is_relative_to(os.path.realpath(root))
