"""The FastAPI application: `create_app(settings)`; `sitcoms3d serve` runs it under uvicorn."""

from __future__ import annotations

import logging

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse

from services.api.cache import LruCache
from services.api.deps import AppServices
from services.api.openapi import add_body_schemas
from services.api.routes import episodes, health, humans, jobs, scene
from services.api.schemas import EpisodeCreate
from shared.config import Settings
from shared.errors import ErrorCode, Sitcoms3dError
from shared.jobs.queue import make_celery
from shared.jobs.repository import JobRepository
from shared.store import build_store

log = logging.getLogger(__name__)

STATUS_BY_CODE = {
    ErrorCode.NOT_FOUND: 404, ErrorCode.UNAUTHORIZED: 401, ErrorCode.PATH_NOT_ALLOWED: 403, ErrorCode.FILE_TOO_LARGE: 413,
    ErrorCode.MISSING_ARTIFACT: 409, ErrorCode.TRANSIENT: 503, ErrorCode.INTERNAL: 500,
}


def _error(status: int, code: ErrorCode, message: str) -> JSONResponse:
    return JSONResponse(status_code=status, content={"error": {"code": code.value, "message": message}})


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or Settings()
    app = FastAPI(title="sitcoms3d", version="0.1.0",
                  description="3D cameras, set structure and actor bodies from TV-show footage.")
    tenants = settings.tenants_by_key()
    if not tenants:
        log.warning("SITCOMS3D_API_KEYS is empty: every request will be refused")
    app.state.services = AppServices(settings=settings, repo=JobRepository.from_url(settings.redis_url),
                                     store=build_store(settings), celery=make_celery(settings),
                                     tenants_by_key=tenants, models=LruCache(settings.render_model_cache_size))

    @app.exception_handler(Sitcoms3dError)
    async def _product_error(request: Request, exc: Sitcoms3dError) -> JSONResponse:
        return _error(STATUS_BY_CODE.get(exc.code, 422), exc.code, exc.message)

    @app.exception_handler(RequestValidationError)
    async def _validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
        return _error(422, ErrorCode.INVALID_INPUT, str(exc.errors()))

    app.include_router(health.router)
    app.include_router(episodes.router)
    app.include_router(jobs.router)
    app.include_router(humans.router)
    app.include_router(scene.router)
    add_body_schemas(app, EpisodeCreate)
    return app
