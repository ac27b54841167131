"""Puts an episode's media where the stages reading it (ingest; humans' precomputed detections) can: a server
folder as is, else a local copy."""

from __future__ import annotations

from pathlib import Path

from shared.contracts import artifacts as keys
from shared.contracts.jobs import EpisodeRecord
from shared.errors import InputError
from shared.store.base import ObjectStore


def parse_s3_url(url: str) -> tuple[str, str]:
    if not url.startswith("s3://"):
        raise InputError(f"not an s3:// URL: {url!r}")
    bucket, _, prefix = url[5:].partition("/")
    if not bucket:
        raise InputError(f"no bucket in {url!r}")
    return bucket, prefix.strip("/")


def materialize_episode(episode: EpisodeRecord, episode_store: ObjectStore, scratch: Path,
                        s3_endpoint_url: str | None = None) -> Path:
    source = episode.source
    if source.kind == "folder":
        return Path(source.location)
    target = scratch / "episode"
    if source.kind == "upload":
        episode_store.get_tree(keys.INPUT_PREFIX.rstrip("/"), target)
        return target
    from shared.store.s3 import S3Store

    bucket, prefix = parse_s3_url(source.location)
    S3Store(bucket, prefix, endpoint_url=s3_endpoint_url).get_tree("", target)
    return target
