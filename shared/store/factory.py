from __future__ import annotations

from shared.config import Settings
from shared.store.base import ObjectStore
from shared.store.local import LocalStore


def build_store(settings: Settings) -> ObjectStore:
    if settings.store_backend == "s3":
        from shared.store.s3 import S3Store

        return S3Store(settings.s3_bucket, settings.s3_prefix, settings.s3_endpoint_url, settings.s3_region)
    return LocalStore(settings.store_root)
