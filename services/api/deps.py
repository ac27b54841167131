"""Per-app dependencies: built once in create_app and reached through request.app.state, never globals."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Annotated

from celery import Celery
from fastapi import Depends, Query, Request
from fastapi.security import APIKeyHeader

from services.api.cache import LruCache
from services.api.keys import ApiKeyTable
from services.nerf.trainer import LoadedModel

if TYPE_CHECKING:
    from services.api.services.scene import RenderGate
    from services.humans.body.interface import BodyModel
from shared.config import Settings
from shared.errors import ErrorCode, RateLimited, Sitcoms3dError
from shared.jobs.repository import JobRepository
from shared.store.base import ObjectStore


MAX_PAGE_OFFSET = 10**9
MAX_PAGE_LIMIT = 500

# Bounded so that offset + limit stays a Redis 64-bit index: anything else is a 422, not a server error.
PageOffset = Annotated[int, Query(ge=0, le=MAX_PAGE_OFFSET, description="items to skip")]
PageLimit = Annotated[int, Query(ge=1, le=MAX_PAGE_LIMIT, description="items to return at most")]


class Unauthorized(Sitcoms3dError):
    code = ErrorCode.UNAUTHORIZED


@dataclass
class AppServices:
    settings: Settings
    repo: JobRepository
    store: ObjectStore
    celery: Celery
    api_keys: ApiKeyTable
    models: LruCache[tuple[str, str], LoadedModel]  # (episode prefix, checkpoint version) -> loaded NeRF
    render_gate: "RenderGate"
    bodies: "LruCache[str, BodyModel]" = field(default_factory=lambda: LruCache(1))  # body model name -> built model


def get_services(request: Request) -> AppServices:
    return request.app.state.services


# Declared as a security scheme so the spec (and generated clients) carry it; checked below, not by FastAPI.
api_key_header = APIKeyHeader(name="X-API-Key", auto_error=False, description="the tenant's API key")


def get_tenant(x_api_key: str | None = Depends(api_key_header),
               services: AppServices = Depends(get_services)) -> str:
    tenant = services.api_keys.tenant_for(x_api_key)
    if tenant is None:
        raise Unauthorized("missing or unknown API key (header X-API-Key)")
    rpm = services.settings.limits_for(tenant).requests_per_minute
    if rpm is not None:
        count, window_left_s = services.repo.count_request(tenant)
        if count > rpm:
            raise RateLimited(f"more than {rpm} requests in a minute", retry_after_s=window_left_s)
    return tenant
