"""Creating episodes and their jobs, cancelling jobs: the API's business logic, free of HTTP details."""

from __future__ import annotations

import hashlib
import json
import logging
from collections.abc import Iterator, Sequence
from contextlib import contextmanager, suppress
from pathlib import Path, PurePosixPath
from typing import Literal

import redis
from pydantic import TypeAdapter, ValidationError

from services.api.deps import AppServices
from services.api.uploads import ReceivedFile
from services.api.schemas import EpisodeCreate, EpisodeCreated, FolderSource, S3Source, WebhookUrl
from services.humans.config import OPERATOR_KEYS as HUMANS_OPERATOR_KEYS
from services.ingest.config import IngestConfig
from services.pipeline.options import PipelineOptions
from services.pipeline.registry import plan_stages, stage_spec
from services.worker.inputs import authorise_folder, authorise_s3, parse_s3_url
from shared.config import Settings
from shared.contracts import artifacts as keys
from shared.contracts.cameras import CamerasFile
from shared.contracts.jobs import (EpisodeRecord, EpisodeSource, IdempotencyClaim, JobRecord, JobState, Stage,
                                  episode_prefix)
from shared.errors import ErrorCode, InputError, RateLimited, Sitcoms3dError
from shared.jobs.queue import enqueue, revoke
from shared.jobs.repository import new_id
from shared.paths import check_path_text
from shared.store.base import PrefixedStore

log = logging.getLogger(__name__)


def resolve_allowed_folder(tenant: str, path: str, settings: Settings) -> Path:
    """The real path of a server-side folder the tenant may read (symlinks resolved), holding at least a file."""
    check_path_text(path, "folder path")
    real = authorise_folder(tenant, path, settings)
    if not real.is_dir():
        raise Sitcoms3dError(f"no folder {path!r}", ErrorCode.NOT_FOUND)
    if not any(p.is_file() for p in real.rglob("*")):
        raise Sitcoms3dError(f"folder {path!r} is empty", ErrorCode.EMPTY_EPISODE)
    return real


def check_s3_prefix(tenant: str, url: str, settings: Settings) -> str:
    """The normalised URL of an S3 prefix the tenant may read, refused if it holds nothing, before any job is queued."""
    from shared.store.s3 import S3Store

    url = authorise_s3(tenant, url, settings)
    bucket, prefix = parse_s3_url(url)
    try:
        found = S3Store(bucket, prefix, endpoint_url=settings.s3_endpoint_url).list("")
    except Exception as exc:  # noqa: BLE001 - any S3 failure here means the source cannot be read
        raise Sitcoms3dError(f"cannot list {url}: {exc}", ErrorCode.NOT_FOUND) from exc
    if not found:
        raise Sitcoms3dError(f"{url} holds no file", ErrorCode.EMPTY_EPISODE)
    return url


def refuse_operator_options(options: PipelineOptions) -> None:
    """InputError (422) for an option naming a server path, which only the server operator sets (the CLI may)."""
    written = options.overrides(Stage.HUMANS)
    for key in HUMANS_OPERATOR_KEYS:
        if key in written:
            raise InputError(f"options.humans.{key} is set by the server operator, not in a request")


def _supported_suffixes(options: PipelineOptions) -> set[str]:
    """The media suffixes the episode's own ingest options (preset and overrides) accept."""
    conf: IngestConfig = stage_spec(Stage.INGEST).make_config(options.overrides(Stage.INGEST), options.preset)
    return conf.image_suffixes() | conf.video_suffixes()


def safe_upload_name(name: str) -> str:
    """A client-sent relative path, normalised; refuses absolute paths and '..' segments."""
    check_path_text(name, "upload file name")
    parts = PurePosixPath(name.replace("\\", "/")).parts
    if not parts or name.startswith("/") or any(p in ("..", "") for p in parts):
        raise InputError(f"invalid upload file name {name!r}")
    return "/".join(p for p in parts if p != ".")


def new_episode_records(tenant: str, source: EpisodeSource, stages: list[Stage], options: PipelineOptions
                        ) -> tuple[EpisodeRecord, list[JobRecord]]:
    """The records of a new episode: one job per stage (run in this order) under a pipeline job. The episode
    keeps only the options the user set (`PipelineOptions.explicit`)."""
    episode_id, pipeline_id = new_id("ep"), new_id("job")
    stage_jobs = [JobRecord(id=new_id("job"), tenant=tenant, episode_id=episode_id, kind="stage", stage=s,
                            parent_id=pipeline_id) for s in stages]
    pipeline = JobRecord(id=pipeline_id, tenant=tenant, episode_id=episode_id, kind="pipeline",
                         children=[j.id for j in stage_jobs])
    episode = EpisodeRecord(id=episode_id, tenant=tenant, source=source, stages=stages, pipeline_job_id=pipeline_id,
                            stage_job_ids={j.stage: j.id for j in stage_jobs}, options=options.explicit())
    return episode, [pipeline, *stage_jobs]


def checked_webhook(svc: AppServices, tenant: str, url: str | None) -> str | None:
    """A webhook URL the tenant may ask for: it needs a signing secret configured for it."""
    if url is None:
        return None
    try:
        TypeAdapter(WebhookUrl).validate_python(url)  # a multipart field is not typed by the JSON schema
    except ValidationError as exc:
        raise InputError(f"webhook_url is not an http(s) URL of at most 2048 characters: {url[:80]!r}") from exc
    if tenant not in svc.settings.webhook_secrets:
        raise InputError("webhooks need a signing secret for this tenant (SITCOMS3D_WEBHOOK_SECRETS): none is set")
    return url


def check_capacity(svc: AppServices, tenant: str, idempotency_key: str | None) -> None:
    """Refuse (429) a new episode while the tenant has its limit of unfinished pipelines; a repeat of an accepted
    request (its Idempotency-Key already claimed) is answered as before."""
    limit = svc.settings.limits_for(tenant).max_active_pipelines
    if limit is None or (idempotency_key and svc.repo.claim_of(tenant, idempotency_key) is not None):
        return
    if svc.repo.active_pipelines(tenant) >= limit:
        raise RateLimited(f"{limit} pipelines of this tenant are queued or running: submit when one finishes",
                          retry_after_s=30)


def request_fingerprint(stages: list[Stage], options: PipelineOptions, cameras: CamerasFile | None,
                        source: str, webhook_url: str | None, files: Sequence[ReceivedFile] = ()) -> str:
    """A digest of what a request asks for (uploaded bytes included): one Idempotency-Key, one request."""
    digest = hashlib.sha256()
    head = {"stages": [s.value for s in stages], "options": options.explicit(), "source": source, "webhook": webhook_url,
            "cameras": cameras.model_dump(mode="json") if cameras else None}
    digest.update(json.dumps(head, sort_keys=True).encode())
    for upload in files:
        digest.update(f"\0file\0{upload.name}\0{upload.sha256}".encode())
    return digest.hexdigest()


def _replay(svc: AppServices, tenant: str, key: str, held: IdempotencyClaim, fingerprint: str) -> EpisodeCreated:
    """The answer to a repeated Idempotency-Key: the first request's episode, if this is the same request."""
    if held.fingerprint and held.fingerprint != fingerprint:
        raise Sitcoms3dError(f"Idempotency-Key {key!r} was used for a different request", ErrorCode.IDEMPOTENCY_CONFLICT)
    stored = svc.repo.find_episode(held.episode_id)
    if stored is None or stored.tenant != tenant:
        raise Sitcoms3dError(f"the first request with Idempotency-Key {key!r} is still being processed: retry shortly",
                             ErrorCode.IDEMPOTENCY_CONFLICT)
    # The first request's send may have failed: send its first stage again while it has not started. A second task
    # with the same id (enqueue uses the job's id) stands down on the job's lease or state.
    first = svc.repo.get_job(stored.stage_job_ids[stored.stages[0]])
    dispatch = "sent"
    if first.state == JobState.QUEUED and first.started_at is None and first.progress == 0.0:
        dispatch = _send_first_stage(svc, first)
    return EpisodeCreated(episode_id=stored.id, pipeline_job_id=stored.pipeline_job_id,
                          stage_job_ids=stored.stage_job_ids, created=False, dispatch=dispatch)


@contextmanager
def _idempotent(svc: AppServices, tenant: str, key: str | None, episode_id: str, fingerprint: str
                ) -> Iterator[EpisodeCreated | None]:
    """Claim the key before any work (yields the replayed answer when it is taken); a failure releases the claim."""
    if not key:
        yield None
        return
    claim = IdempotencyClaim(episode_id=episode_id, fingerprint=fingerprint)
    held = svc.repo.claim_idempotency_key(tenant, key, claim, svc.settings.idempotency_ttl_s)
    if held is not None:
        yield _replay(svc, tenant, key, held, fingerprint)
        return
    try:
        yield None
    except BaseException:
        # Kept if the episode was stored after all (its reply was lost): a retry then gets that episode.
        with suppress(redis.RedisError):
            if svc.repo.find_episode(episode_id) is None:
                svc.repo.release_idempotency_key(tenant, key, claim)
        raise


def _send_first_stage(svc: AppServices, job: JobRecord) -> Literal["sent", "pending"]:
    """Send a stored episode's first stage. The records are durable and marked dispatched (create_episode), so a
    refused send is not the request's failure: the reaper (resend_lost) sends the task once it sees it in no queue.
    Answering an error here would be untrue, as the episode runs anyway, and a retry would make a second one."""
    try:
        enqueue(svc.celery, job)
    except Exception as exc:  # noqa: BLE001 - whatever the broker raised, the stored job is sent later
        log.warning("episode %s: its first task could not be sent (%s: %s); the reaper will send it",
                    job.episode_id, type(exc).__name__, exc)
        return "pending"
    return "sent"


def _register_and_start(svc: AppServices, episode: EpisodeRecord, jobs: list[JobRecord],
                        cameras: CamerasFile | None) -> EpisodeCreated:
    """Store the episode (all or nothing: a failure here is a 503 and nothing was created), then send its first
    stage (each stage enqueues the next when it succeeds)."""
    if cameras is not None:
        PrefixedStore(svc.store, episode.artifact_prefix()).put_json(keys.KNOWN_CAMERAS, cameras)
    svc.repo.create_episode(episode, jobs)
    return EpisodeCreated(episode_id=episode.id, pipeline_job_id=episode.pipeline_job_id,
                          stage_job_ids=episode.stage_job_ids, created=True,
                          dispatch=_send_first_stage(svc, jobs[1]))


def create_from_source(svc: AppServices, tenant: str, body: EpisodeCreate, idempotency_key: str | None
                       ) -> EpisodeCreated:
    refuse_operator_options(body.options)
    stages = plan_stages(body.stages)  # a new episode runs every stage the requested ones need
    if isinstance(body.source, FolderSource):
        folder = resolve_allowed_folder(tenant, body.source.path, svc.settings)
        suffixes = _supported_suffixes(body.options)
        if not any(p.suffix.lower() in suffixes for p in folder.rglob("*") if p.is_file()):
            raise Sitcoms3dError(f"folder {body.source.path!r} holds no image or video file", ErrorCode.UNSUPPORTED_TYPE)
        source = EpisodeSource(kind="folder", location=str(folder))
    else:
        assert isinstance(body.source, S3Source)
        source = EpisodeSource(kind="s3", location=check_s3_prefix(tenant, body.source.url, svc.settings))
    episode, jobs = new_episode_records(tenant, source, stages, body.options)
    episode.webhook_url = checked_webhook(svc, tenant, body.webhook_url)
    fingerprint = request_fingerprint(stages, body.options, body.cameras, f"{source.kind}:{source.location}",
                                      episode.webhook_url)
    with _idempotent(svc, tenant, idempotency_key, episode.id, fingerprint) as replayed:
        return replayed or _register_and_start(svc, episode, jobs, body.cameras)


def create_from_upload(svc: AppServices, tenant: str, files: list[ReceivedFile], stages: list[str],
                       options: PipelineOptions, cameras: CamerasFile | None, idempotency_key: str | None,
                       webhook_url: str | None = None) -> EpisodeCreated:
    """An episode from files received into a staging folder (services/api/uploads.py, limits already enforced)."""
    refuse_operator_options(options)
    stages = plan_stages(stages)
    if not files:
        raise Sitcoms3dError("the upload holds no file", ErrorCode.EMPTY_EPISODE)
    names = [safe_upload_name(f.name) for f in files]
    if len(set(names)) != len(names):
        raise InputError("the upload names the same file twice")
    episode, jobs = new_episode_records(tenant, EpisodeSource(kind="upload", location=""), stages, options)
    prefix = episode_prefix(tenant, episode.id)
    episode.source.location = f"{prefix}/{keys.INPUT_PREFIX}"
    episode.webhook_url = checked_webhook(svc, tenant, webhook_url)
    fingerprint = request_fingerprint(stages, options, cameras, "upload", episode.webhook_url, files)
    # Claimed before the files are stored: a duplicate of an upload stores nothing.
    with _idempotent(svc, tenant, idempotency_key, episode.id, fingerprint) as replayed:
        if replayed is not None:
            return replayed
        store = PrefixedStore(svc.store, prefix)
        try:
            for name, upload in zip(names, files):
                store.move_file(keys.INPUT_PREFIX + name, upload.path)
        except Exception:
            store.delete_prefix(keys.INPUT_PREFIX)
            raise
        return _register_and_start(svc, episode, jobs, cameras)


def cancel(svc: AppServices, job: JobRecord) -> JobRecord:
    """Cancel a job (a pipeline cancels its stages). Running stages stop at their next check (within a second)."""
    targets = [svc.repo.get_job(c) for c in job.children] if job.kind == "pipeline" else []
    for target in [*targets, job]:
        if target.state.terminal:
            continue
        svc.repo.request_cancel(target.id)
        if target.state == JobState.QUEUED and target.kind == "stage":
            revoke(svc.celery, target.id)
        svc.repo.finish(target.id, JobState.CANCELLED, "cancelled by the user")
    if job.parent_id:
        parent = svc.repo.get_job(job.parent_id)
        if not parent.state.terminal:
            cancel(svc, parent)
    return svc.repo.get_job(job.id)


def episode_store(svc: AppServices, episode_id: str, tenant: str) -> tuple[EpisodeRecord, PrefixedStore]:
    """The tenant's episode (another tenant's is not found) and the store view of its artifacts."""
    episode = svc.repo.get_episode(episode_id, tenant)
    return episode, PrefixedStore(svc.store, episode.artifact_prefix())


def stage_state(svc: AppServices, episode: EpisodeRecord, stage: Stage) -> str:
    """The state of the episode's job for `stage`, or "not requested" (for "not available yet" errors)."""
    job_id = episode.stage_job_ids.get(stage)
    return svc.repo.get_job(job_id).state.value if job_id else "not requested"

