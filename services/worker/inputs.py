"""Puts an episode's media where the stages reading it (ingest; humans' precomputed detections) can: a server
folder as is, else a local copy.

Sources are authorised per tenant (shared.config.TenantSources) at submit time and again here before any read, so
a record edited in Redis or queued under an older configuration cannot read outside the tenant's roots.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

from shared.config import Settings
from shared.contracts import artifacts as keys
from shared.contracts.jobs import EpisodeRecord, EpisodeSource
from shared.errors import ErrorCode, InputError, Sitcoms3dError
from shared.store.base import ObjectStore

_BUCKET = re.compile(r"^[a-z0-9][a-z0-9.-]{1,61}[a-z0-9]$")
_TENANT_FOLDER = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")  # one path component, never '.' or '..'


class SourceNotAllowed(Sitcoms3dError):
    code = ErrorCode.PATH_NOT_ALLOWED


def parse_s3_url(url: str) -> tuple[str, str]:
    """(bucket, prefix) of an s3:// URL, normalised: bucket lower-cased, empty and '.' segments dropped, '..'
    resolved (refused when it climbs above the bucket), no leading or trailing slash."""
    if not url.startswith("s3://"):
        raise InputError(f"not an s3:// URL: {url!r}")
    bucket, _, key = url[5:].partition("/")
    bucket = bucket.lower()
    if not _BUCKET.match(bucket):
        raise InputError(f"no valid bucket name in {url!r}")
    if "\0" in key:
        raise InputError(f"a NUL byte in {url!r}")
    parts: list[str] = []
    for segment in key.split("/"):
        if segment in ("", "."):
            continue
        if segment == "..":
            if not parts:
                raise SourceNotAllowed(f"{url!r} climbs above its bucket")
            parts.pop()
            continue
        parts.append(segment)
    return bucket, "/".join(parts)


def s3_url(bucket: str, prefix: str) -> str:
    return f"s3://{bucket}/{prefix}"


def _key_within(key: str, root: str) -> bool:
    """Whether `key` is `root` or lies under it, comparing whole segments (`a/b` is not under `a/bc`)."""
    return not root or key == root or key.startswith(root + "/")


def _path_within(path: Path, root: Path) -> bool:
    return path == root or root in path.parents


def _service_store_s3(settings: Settings) -> tuple[str, str] | None:
    if settings.store_backend != "s3":
        return None
    return parse_s3_url(s3_url(settings.s3_bucket, settings.s3_prefix))


def authorise_s3(tenant: str, url: str, settings: Settings) -> str:
    """The normalised URL of an S3 source the tenant may read, or SourceNotAllowed."""
    bucket, prefix = parse_s3_url(url)
    store = _service_store_s3(settings)
    # Overlap either way: a source inside the store reads its records, one above it (the bucket) reads them all.
    if store is not None and bucket == store[0] and (_key_within(prefix, store[1]) or _key_within(store[1], prefix)):
        raise SourceNotAllowed(f"{url!r} overlaps the service's own store")
    roots = settings.tenant_sources.get(tenant)
    for root in roots.s3 if roots else []:
        root_bucket, root_prefix = parse_s3_url(root)
        if bucket == root_bucket and _key_within(prefix, root_prefix):
            return s3_url(bucket, prefix)
    raise SourceNotAllowed(f"{url!r} is outside the S3 roots allowed for this tenant")


def authorise_folder(tenant: str, path: str, settings: Settings) -> Path:
    """The real path (symlinks resolved) of a server folder the tenant may read, or SourceNotAllowed."""
    if "\0" in path:
        raise InputError("a NUL byte in the folder path")
    real = Path(os.path.realpath(path))
    # Overlap either way: the store holds every tenant's records and uploads, the work dir their materialised
    # episodes; a folder above either reads them all.
    own_dirs = {"store": settings.store_root, "work dir": settings.work_dir}
    for what, own_dir in own_dirs.items():
        if own_dir is None:
            continue
        own_real = Path(os.path.realpath(own_dir))
        if _path_within(real, own_real) or _path_within(own_real, real):
            raise SourceNotAllowed(f"path {path!r} overlaps the service's own {what}")
    roots = folder_roots(tenant, settings)
    if not any(_path_within(real, Path(os.path.realpath(r))) for r in roots):
        # the tenant's own roots only: naming them tells it nothing about anyone else's
        where = ", ".join(str(r) for r in roots) or "none: this tenant may not read server folders"
        raise SourceNotAllowed(f"path {path!r} is outside the folder roots allowed for this tenant ({where})")
    return real


def folder_roots(tenant: str, settings: Settings) -> list[Path]:
    """The server folder roots a tenant may read: its own `folder` list, else its own folder `<root>/<tenant>` under
    each of `allowed_roots`, which no other tenant can name (none for a tenant id that is not a plain folder name)."""
    own = settings.tenant_sources.get(tenant)
    if own is not None and own.folder is not None:
        return own.folder
    if not _TENANT_FOLDER.match(tenant):
        return []
    return [root / tenant for root in settings.allowed_roots]


def authorise_upload(episode: EpisodeRecord) -> str:
    """An upload is read only from its own episode's input prefix in the store."""
    expected = f"{episode.artifact_prefix()}/{keys.INPUT_PREFIX}"
    if episode.source.location != expected:
        raise SourceNotAllowed(f"upload location {episode.source.location!r} is not this episode's input")
    return expected


def authorise_source(episode: EpisodeRecord, settings: Settings) -> EpisodeSource:
    """The episode's source, normalised, if its tenant may read it under the current configuration."""
    source = episode.source
    if source.kind == "folder":
        location = str(authorise_folder(episode.tenant, source.location, settings))
    elif source.kind == "s3":
        location = authorise_s3(episode.tenant, source.location, settings)
    else:
        location = authorise_upload(episode)
    return EpisodeSource(kind=source.kind, location=location)


def materialize_episode(episode: EpisodeRecord, episode_store: ObjectStore, scratch: Path,
                        settings: Settings) -> Path:
    source = authorise_source(episode, settings)
    if source.kind == "folder":
        return Path(source.location)
    target = scratch / "episode"
    if source.kind == "upload":
        episode_store.get_tree(keys.INPUT_PREFIX.rstrip("/"), target)
        return target
    from shared.store.s3 import S3Store

    bucket, prefix = parse_s3_url(source.location)
    S3Store(bucket, prefix, endpoint_url=settings.s3_endpoint_url).get_tree("", target)
    return target
