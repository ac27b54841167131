"""The FastAPI application: `create_app(settings)`; `sitcoms3d serve` runs it under uvicorn."""

from __future__ import annotations

import logging
import signal
import threading
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager

import redis
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from kombu.exceptions import OperationalError as BrokerUnreachable
from starlette.exceptions import HTTPException
from starlette.routing import Match

from services.api.cache import LruCache
from services.api.deps import AppServices
from services.api.keys import ApiKeyTable
from services.api.limits import JsonBodyLimit
from services.api.openapi import add_body_schemas
from services.api import metrics
from services.api.routes import analytics, editing, episodes, health, humans, jobs, scene
from services.api.schemas import EpisodeCreate, ErrorResponse
from services.api.services.scene import RenderGate
from services.pipeline.options import describe_validation_error
from shared.config import Settings
from shared.errors import ErrorCode, Sitcoms3dError
from shared.jobs.queue import make_celery
from shared.jobs.repository import JobRepository
from shared.store import build_store

log = logging.getLogger(__name__)

STATUS_BY_CODE = {
    ErrorCode.NOT_FOUND: 404, ErrorCode.UNAUTHORIZED: 401, ErrorCode.PATH_NOT_ALLOWED: 403, ErrorCode.FILE_TOO_LARGE: 413,
    ErrorCode.MISSING_ARTIFACT: 409, ErrorCode.IDEMPOTENCY_CONFLICT: 409, ErrorCode.RATE_LIMITED: 429, ErrorCode.TRANSIENT: 503, ErrorCode.INTERNAL: 500,
}


CODE_BY_HTTP_STATUS = {401: ErrorCode.UNAUTHORIZED, 404: ErrorCode.NOT_FOUND, 413: ErrorCode.FILE_TOO_LARGE,
                       503: ErrorCode.TRANSIENT}
RETRY_AFTER_S = 5  # told to clients on a 503: Redis or the broker restarting takes seconds

# Answers every /v1 operation can give besides its own: bad parameters, a JSON body over the cap, and Redis or
# the broker unreachable.
COMMON_RESPONSES: dict[int | str, dict] = {
    413: {"model": ErrorResponse, "description": "a JSON body over max_json_body_bytes"},
    422: {"model": ErrorResponse, "description": "invalid parameters or body"},
    429: {"model": ErrorResponse, "description": "over the tenant's request rate or unfinished-pipeline limit",
          "headers": {"Retry-After": {"description": "seconds to wait", "schema": {"type": "integer"}}}},
    503: {"model": ErrorResponse, "description": "Redis, the broker or the store is unreachable: retry later",
          "headers": {"Retry-After": {"description": "seconds to wait", "schema": {"type": "integer"}}}},
}


def _error(status: int, code: ErrorCode, message: str, headers: dict[str, str] | None = None) -> JSONResponse:
    if status == 503:
        headers = {**(headers or {}), "Retry-After": str(RETRY_AFTER_S)}
    if status == 413:  # the rest of an oversized body is not read: closing the connection stops the sender
        headers = {**(headers or {}), "Connection": "close"}
    return JSONResponse(status_code=status, content={"error": {"code": code.value, "message": message}},
                        headers=headers)


def _methods_on_path(app: FastAPI, request: Request) -> list[str]:
    methods: set[str] = set()
    for route in app.router.routes:
        match, _ = route.matches({**request.scope, "method": "GET"})
        if match != Match.NONE and getattr(route, "methods", None):
            methods |= set(route.methods)
    return sorted(methods)


def _before_stop_signals(first: Callable[[], None]) -> Callable[[], None]:
    """Call `first` when the process is told to stop (SIGTERM, SIGINT), then the handler the server installed; returns
    what undoes this. In the main thread only (the server's; a test client runs the app in another)."""
    if threading.current_thread() is not threading.main_thread():
        return lambda: None
    previous = {sig: signal.getsignal(sig) for sig in (signal.SIGTERM, signal.SIGINT)}

    def handler(sig: int, frame) -> None:
        first()
        then = previous[sig]
        if callable(then):
            then(sig, frame)
        else:  # no server handler: what the signal would have done
            signal.signal(sig, then if then is not None else signal.SIG_DFL)
            signal.raise_signal(sig)

    def undo() -> None:
        for sig, then in previous.items():
            if then is not None:
                signal.signal(sig, then)

    for sig in previous:
        signal.signal(sig, handler)
    return undo


@asynccontextmanager
async def _lifespan(app: FastAPI) -> AsyncIterator[None]:
    # Renders in progress are abandoned (503, Retry-After) as soon as the server is told to stop, within its
    # graceful wait; their threads are not daemons, and a render the server cancelled would answer 500 and still
    # hold up the exit until its time limit.
    gate = app.state.services.render_gate
    undo = _before_stop_signals(gate.close)
    try:
        yield
    finally:
        gate.close()
        undo()


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or Settings()
    app = FastAPI(title="sitcoms3d", version="0.1.0", lifespan=_lifespan,
                  description="3D cameras, set structure and actor bodies from TV-show footage.")
    api_keys = ApiKeyTable.parse(settings.api_keys)
    if not len(api_keys):
        log.warning("SITCOMS3D_API_KEYS is empty: every request will be refused")
    app.state.services = AppServices(settings=settings, repo=JobRepository.from_url(settings.redis_url),
                                     store=build_store(settings), celery=make_celery(settings),
                                     api_keys=api_keys, models=LruCache(settings.render_model_cache_size),
                                     render_gate=RenderGate(settings.render_concurrency))

    @app.exception_handler(Sitcoms3dError)
    async def _product_error(request: Request, exc: Sitcoms3dError) -> JSONResponse:
        retry_after = getattr(exc, "retry_after_s", None)
        return _error(STATUS_BY_CODE.get(exc.code, 422), exc.code, exc.message,
                      {"Retry-After": str(retry_after)} if retry_after else None)

    @app.exception_handler(RequestValidationError)
    async def _validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
        # Each problem names its key (`body.options.sfm.x: Extra inputs are not permitted`), never echoes the whole input.
        return _error(422, ErrorCode.INVALID_INPUT, describe_validation_error(exc))  # type: ignore[arg-type]

    @app.exception_handler(HTTPException)
    async def _http_error(request: Request, exc: HTTPException) -> JSONResponse:
        """Starlette's own answers (unknown route, wrong method, unparsable multipart) in the error shape."""
        if isinstance(exc.__cause__, Sitcoms3dError):  # FastAPI's body reader wraps what the body limit raised
            return await _product_error(request, exc.__cause__)
        if exc.status_code == 400:  # a body that cannot be parsed (not UTF-8, broken multipart): like bad JSON
            return _error(422, ErrorCode.INVALID_INPUT, str(exc.detail))
        default = ErrorCode.INVALID_INPUT if exc.status_code < 500 else ErrorCode.INTERNAL
        headers = exc.headers
        if exc.status_code == 405:  # Starlette names only the first route on the path: name every method served
            headers = {**(headers or {}), "Allow": ", ".join(_methods_on_path(app, request))}
        return _error(exc.status_code, CODE_BY_HTTP_STATUS.get(exc.status_code, default), str(exc.detail), headers)

    @app.exception_handler(redis.ConnectionError)
    @app.exception_handler(redis.TimeoutError)
    @app.exception_handler(BrokerUnreachable)
    async def _unreachable(request: Request, exc: Exception) -> JSONResponse:
        log.warning("%s %s: %s: %s", request.method, request.url.path, type(exc).__name__, exc)
        return _error(503, ErrorCode.TRANSIENT, f"the job database or broker is unreachable ({type(exc).__name__})")

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
        log.exception("%s %s failed", request.method, request.url.path)
        return _error(500, ErrorCode.INTERNAL, "internal error")

    app.add_middleware(JsonBodyLimit, max_bytes=settings.max_json_body_bytes)
    app.include_router(health.router)
    app.include_router(metrics.router)
    for router in (episodes.router, jobs.router, humans.router, scene.router, analytics.router,
                   editing.router):
        app.include_router(router, responses=COMMON_RESPONSES)
    add_body_schemas(app, EpisodeCreate)  # POST /v1/episodes reads its JSON body itself
    return app
