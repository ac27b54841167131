from __future__ import annotations

from fastapi import APIRouter, Depends, Header, Request
from pydantic import ValidationError
from starlette.concurrency import run_in_threadpool

from services.api.deps import AppServices, PageLimit, PageOffset, get_services, get_tenant
from services.api.schemas import EpisodeCreate, EpisodeCreated, EpisodeOut, ErrorResponse, Page
from services.api.services import episodes as episode_service
from services.api.uploads import ReceivedUpload, UploadLimits, receive_multipart, staging_dir
from services.pipeline.options import describe_validation_error, parse_options
from shared.contracts import artifacts as keys
from shared.contracts.cameras import CamerasFile
from shared.contracts.jobs import EpisodeRecord, EpisodeView, Stage
from shared.errors import ErrorCode, InputError, Sitcoms3dError

router = APIRouter(prefix="/v1/episodes", tags=["episodes"])

_ERRORS = {code: {"model": ErrorResponse} for code in (401, 403, 404, 413, 422)}

_CREATE_BODY = {
    "requestBody": {
        "required": True,
        "content": {
            "application/json": {"schema": {"$ref": "#/components/schemas/EpisodeCreate"}},
            "multipart/form-data": {"schema": {
                "type": "object", "required": ["files"],
                "properties": {
                    "files": {"type": "array", "items": {"type": "string", "format": "binary"},
                              "description": "the episode's files; each part's filename is its relative path"},
                    "stages": {"type": "string", "description": "comma-separated stages, default 'sfm'"},
                    "options": {"$ref": "#/components/schemas/PipelineOptions"},
                    "webhook_url": {"type": "string", "maxLength": 2048,
                                    "description": "POSTed, signed, when the pipeline ends"},
                    "cameras": {"type": "string", "format": "binary", "description": "known cameras.json"},
                },
            }, "encoding": {"options": {"contentType": "application/json"}}},
        },
    }
}


def _cameras_part(upload: ReceivedUpload) -> CamerasFile | None:
    """The optional `cameras` part (a file or a field) as a validated cameras document."""
    part = next((f for f in upload.files if f.field == "cameras"), None)
    raw = part.path.read_bytes() if part is not None else upload.fields.get("cameras")
    if raw is None:
        return None
    try:
        return CamerasFile.model_validate_json(raw)
    except ValidationError as exc:
        raise InputError(f"cameras file is not a valid sitcoms3d.cameras/v1 document: {exc}") from exc


def _episode_out(ep: EpisodeRecord) -> EpisodeOut:
    return EpisodeOut(**ep.model_dump(include=set(EpisodeView.model_fields)), source_kind=ep.source.kind)


@router.post("", status_code=202, response_model=EpisodeCreated, openapi_extra=_CREATE_BODY, responses={
    **_ERRORS, 409: {"model": ErrorResponse, "description": "the Idempotency-Key was used for a different request, "
                                                        "or its first request is still being processed"}})
async def create_episode(request: Request, tenant: str = Depends(get_tenant),
                         svc: AppServices = Depends(get_services),
                         idempotency_key: str | None = Header(None, alias="Idempotency-Key")) -> EpisodeCreated:
    """Submit an episode: a server folder or S3 prefix (JSON body) or the files themselves (multipart)."""
    content_type = request.headers.get("content-type", "")
    episode_service.check_capacity(svc, tenant, idempotency_key)  # before reading any of the body
    if content_type.startswith("multipart/form-data"):
        max_total = svc.settings.upload_limit_for(tenant)
        declared = int(request.headers.get("content-length") or 0)
        if declared > max_total:
            raise Sitcoms3dError(f"the upload ({declared} bytes) exceeds {max_total} bytes", ErrorCode.FILE_TOO_LARGE)
        limits = UploadLimits(max_file_bytes=svc.settings.max_upload_file_bytes, max_total_bytes=max_total,
                              max_field_bytes=svc.settings.max_json_body_bytes)
        async with staging_dir(svc.settings.upload_staging_root()) as staging:
            upload = await receive_multipart(request, limits, staging)
            stages = [s.strip() for s in (upload.fields.get("stages") or b"sfm").decode().split(",") if s.strip()]
            options = parse_options(upload.fields.get("options"))
            cameras = _cameras_part(upload)
            files = [f for f in upload.files if f.field == "files"]
            webhook = upload.fields["webhook_url"].decode() if "webhook_url" in upload.fields else None
            return await run_in_threadpool(episode_service.create_from_upload, svc, tenant, files, stages, options,
                                           cameras, idempotency_key, webhook)
    if not content_type.startswith("application/json"):
        raise InputError("send application/json (folder or S3 source) or multipart/form-data (files)")
    try:
        body = EpisodeCreate.model_validate_json(await request.body())
    except ValidationError as exc:
        raise InputError(f"invalid request body: {describe_validation_error(exc)}") from exc
    return episode_service.create_from_source(svc, tenant, body, idempotency_key)


@router.get("", response_model=Page[EpisodeOut], responses=_ERRORS)
def list_episodes(offset: PageOffset = 0, limit: PageLimit = 50, tenant: str = Depends(get_tenant),
                  svc: AppServices = Depends(get_services)) -> Page[EpisodeOut]:
    items, total = svc.repo.list_episodes(tenant, offset, limit)
    return Page[EpisodeOut](items=[_episode_out(e) for e in items], total=total, offset=offset, limit=limit)


@router.get("/{episode_id}", response_model=EpisodeOut, responses=_ERRORS)
def get_episode(episode_id: str, tenant: str = Depends(get_tenant),
                svc: AppServices = Depends(get_services)) -> EpisodeOut:
    return _episode_out(svc.repo.get_episode(episode_id, tenant))


@router.get("/{episode_id}/cameras", response_model=CamerasFile, response_model_by_alias=True,
            responses={**_ERRORS, 409: {"model": ErrorResponse}})
def get_cameras(episode_id: str, tenant: str = Depends(get_tenant),
                svc: AppServices = Depends(get_services)) -> CamerasFile:
    """The calibrated cameras of every frame, once the SfM stage has succeeded."""
    episode, store = episode_service.episode_store(svc, episode_id, tenant)
    if not store.exists(keys.CAMERAS):
        state = episode_service.stage_state(svc, episode, Stage.SFM)
        raise Sitcoms3dError(f"cameras are not available yet (SfM job: {state})", ErrorCode.MISSING_ARTIFACT)
    return store.get_model(keys.CAMERAS, CamerasFile)
