from __future__ import annotations

from fastapi import APIRouter, Depends
from fastapi.responses import JSONResponse

from services.api.deps import AppServices, get_services
from services.api.schemas import Health

router = APIRouter(tags=["health"])


def _check(fn) -> str:
    try:
        fn()
        return "ok"
    except Exception as exc:  # noqa: BLE001 - reported, not raised
        return f"error: {type(exc).__name__}: {exc}"


@router.get("/healthz", response_model=Health, responses={503: {"model": Health}})
def healthz(svc: AppServices = Depends(get_services)):
    """Checks that Redis answers and the object store is reachable."""
    health = Health(status="ok", redis=_check(svc.repo.ping), store=_check(svc.store.ping))
    if health.redis != "ok" or health.store != "ok":
        health.status = "degraded"
        return JSONResponse(status_code=503, content=health.model_dump())
    return health
