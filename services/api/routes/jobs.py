from __future__ import annotations

import mimetypes
from urllib.parse import quote

from fastapi import APIRouter, Depends, Query
from fastapi.responses import StreamingResponse

from services.api.deps import AppServices, PageLimit, PageOffset, get_services, get_tenant
from services.api.schemas import ArtifactOut, ErrorResponse, JobOut, Page
from services.api.services import episodes as episode_service
from shared.contracts.jobs import JobRecord
from shared.errors import ErrorCode, Sitcoms3dError
from shared.store.base import PrefixedStore, validate_key

router = APIRouter(prefix="/v1/jobs", tags=["jobs"])
_ERRORS = {code: {"model": ErrorResponse} for code in (401, 404, 422)}


def _job_out(job: JobRecord) -> JobOut:
    return JobOut.model_validate(job.model_dump(exclude={"tenant"}))


@router.get("", response_model=Page[JobOut], responses=_ERRORS)
def list_jobs(episode: str = Query(..., description="episode id"), offset: PageOffset = 0, limit: PageLimit = 50,
              tenant: str = Depends(get_tenant), svc: AppServices = Depends(get_services)) -> Page[JobOut]:
    svc.repo.get_episode(episode, tenant)
    items, total = svc.repo.list_jobs(episode, offset, limit)
    return Page[JobOut](items=[_job_out(j) for j in items], total=total, offset=offset, limit=limit)


@router.get("/{job_id}", response_model=JobOut, responses=_ERRORS)
def get_job(job_id: str, tenant: str = Depends(get_tenant), svc: AppServices = Depends(get_services)) -> JobOut:
    return _job_out(svc.repo.get_job(job_id, tenant))


@router.post("/{job_id}/cancel", response_model=JobOut, responses=_ERRORS)
def cancel_job(job_id: str, tenant: str = Depends(get_tenant), svc: AppServices = Depends(get_services)) -> JobOut:
    """Cancel a job; a pipeline cancels its stages. A running stage stops at its next check."""
    return _job_out(episode_service.cancel(svc, svc.repo.get_job(job_id, tenant)))


def _artifact_store(svc: AppServices, job: JobRecord) -> PrefixedStore:
    return PrefixedStore(svc.store, svc.repo.get_episode(job.episode_id).artifact_prefix())


@router.get("/{job_id}/artifacts", response_model=list[ArtifactOut], responses=_ERRORS)
def list_artifacts(job_id: str, tenant: str = Depends(get_tenant),
                   svc: AppServices = Depends(get_services)) -> list[ArtifactOut]:
    job = svc.repo.get_job(job_id, tenant)
    store = _artifact_store(svc, job)
    out = []
    for key in job.artifacts:
        if store.exists(key):
            out.append(ArtifactOut(key=key, size=store.size(key), url=f"/v1/jobs/{job_id}/artifacts/{quote(key)}"))
    return out


@router.get("/{job_id}/artifacts/{key:path}", responses={**_ERRORS, 200: {"content": {"application/octet-stream": {}}}})
def download_artifact(job_id: str, key: str, tenant: str = Depends(get_tenant),
                      svc: AppServices = Depends(get_services)) -> StreamingResponse:
    job = svc.repo.get_job(job_id, tenant)
    validate_key(key)
    if key not in job.artifacts:
        raise Sitcoms3dError(f"job {job_id} has no artifact {key!r}", ErrorCode.NOT_FOUND)
    store = _artifact_store(svc, job)
    media = mimetypes.guess_type(key)[0] or "application/octet-stream"
    return StreamingResponse(store.iter_chunks(key), media_type=media,
                             headers={"Content-Length": str(store.size(key))})
