"""A small typed client of the sitcoms3d HTTP API: submit an episode folder, poll its jobs, fetch results.

Responses are parsed into the API's own schemas (services/api/schemas.py). Connection errors and 502/503/504
answers are retried with back-off (honouring Retry-After); a submission carries an Idempotency-Key, so a retried
upload cannot make a second episode. Any other error answer raises `ApiError` with the server's code and message.
"""

from __future__ import annotations

import json
import time
import uuid
from collections.abc import Callable, Iterator, Sequence
from contextlib import ExitStack
from pathlib import Path
from typing import TypeVar

import httpx
from pydantic import BaseModel, TypeAdapter

from services.api.schemas import ArtifactOut, EpisodeCreated, EpisodeOut, ErrorResponse, JobOut
from services.pipeline.options import PipelineOptions
from shared.contracts.cameras import CamerasFile
from shared.stage_contract import StrictModel

RETRIED_STATUS = frozenset({502, 503, 504})
M = TypeVar("M", bound=BaseModel)


class ApiError(Exception):
    """An error answer of the API, in its documented shape (or the raw text where the shape is missing)."""

    def __init__(self, status: int, code: str, message: str) -> None:
        super().__init__(f"HTTP {status} [{code}]: {message}")
        self.status, self.code, self.message = status, code, message


class ClientConfig(StrictModel):
    base_url: str
    api_key: str
    timeout_s: float = 60.0
    retries: int = 5  # extra tries after a connection error or a 502/503/504
    backoff_s: float = 0.5  # first wait; doubles each try, capped by max_backoff_s (Retry-After wins when longer)
    max_backoff_s: float = 10.0


def episode_files(folder: Path) -> list[Path]:
    """Every non-hidden file under `folder`, sorted: what an upload of the folder sends."""
    if not folder.is_dir():
        raise FileNotFoundError(f"episode folder {folder} does not exist")
    files = [p for p in sorted(folder.rglob("*"))
             if p.is_file() and not any(part.startswith(".") for part in p.relative_to(folder).parts)]
    if not files:
        raise FileNotFoundError(f"episode folder {folder} holds no files")
    return files


class Sitcoms3dClient:
    def __init__(self, config: ClientConfig, transport: httpx.BaseTransport | None = None,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        self.config = config
        self._sleep = sleep
        self._http = httpx.Client(base_url=config.base_url.rstrip("/"), timeout=config.timeout_s,
                                  headers={"X-API-Key": config.api_key}, transport=transport)

    def __enter__(self) -> "Sitcoms3dClient":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    # --- transport ---------------------------------------------------------------------------------------------
    def _wait_before_retry(self, attempt: int, response: httpx.Response | None) -> None:
        wait = min(self.config.backoff_s * 2**attempt, self.config.max_backoff_s)
        if response is not None:
            try:
                wait = max(wait, float(response.headers.get("Retry-After", 0)))
            except ValueError:
                pass
        self._sleep(wait)

    def _request(self, method: str, path: str, make_kwargs: Callable[[ExitStack], dict] | None = None) -> httpx.Response:
        """One API call with retries; `make_kwargs` builds the request body afresh for each try (files reopened)."""
        for attempt in range(self.config.retries + 1):
            with ExitStack() as stack:
                kwargs = make_kwargs(stack) if make_kwargs else {}
                try:
                    response = self._http.request(method, path, **kwargs)
                except httpx.TransportError:
                    if attempt == self.config.retries:
                        raise
                    self._wait_before_retry(attempt, None)
                    continue
            if response.status_code in RETRIED_STATUS and attempt < self.config.retries:
                self._wait_before_retry(attempt, response)
                continue
            if response.status_code >= 400:
                raise _api_error(response)
            return response
        raise AssertionError("unreachable")  # the loop returns or raises

    def _get_model(self, path: str, model: type[M]) -> M:
        return model.model_validate_json(self._request("GET", path).content)

    # --- operations ----------------------------------------------------------------------------------------------
    def submit_folder(self, folder: Path, stages: Sequence[str] = ("sfm",), options: PipelineOptions | None = None,
                      cameras: CamerasFile | None = None, idempotency_key: str | None = None) -> EpisodeCreated:
        """Upload every file of `folder` (multipart; each part named by its path inside the folder)."""
        files = episode_files(folder)
        key = idempotency_key or uuid.uuid4().hex
        data = {"stages": ",".join(stages)}
        if options is not None:
            data["options"] = json.dumps(options.explicit())  # only what the caller set: presets still apply

        def body(stack: ExitStack) -> dict:
            parts = [("files", (p.relative_to(folder).as_posix(), stack.enter_context(p.open("rb")))) for p in files]
            if cameras is not None:
                parts.append(("cameras", ("cameras.json", cameras.model_dump_json(by_alias=True).encode())))
            return {"files": parts, "data": data, "headers": {"Idempotency-Key": key}}

        return EpisodeCreated.model_validate_json(self._request("POST", "/v1/episodes", body).content)

    def episode(self, episode_id: str) -> EpisodeOut:
        return self._get_model(f"/v1/episodes/{episode_id}", EpisodeOut)

    def job(self, job_id: str) -> JobOut:
        return self._get_model(f"/v1/jobs/{job_id}", JobOut)

    def wait(self, job_id: str, poll_s: float = 2.0, timeout_s: float | None = None,
             on_update: Callable[[JobOut], None] | None = None) -> JobOut:
        """Poll until the job is terminal; `on_update` sees every poll's record. Raises TimeoutError after timeout_s."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while True:
            job = self.job(job_id)
            if on_update is not None:
                on_update(job)
            if job.state.terminal:
                return job
            if deadline is not None and time.monotonic() > deadline:
                raise TimeoutError(f"job {job_id} still {job.state.value} after {timeout_s:.0f} s")
            self._sleep(poll_s)

    def artifacts(self, job_id: str) -> list[ArtifactOut]:
        raw = self._request("GET", f"/v1/jobs/{job_id}/artifacts").content
        return TypeAdapter(list[ArtifactOut]).validate_json(raw)

    def download(self, artifact: ArtifactOut, dest: Path) -> Path:
        dest.parent.mkdir(parents=True, exist_ok=True)
        tmp = dest.with_name(dest.name + ".part")
        tmp.write_bytes(self._request("GET", artifact.url).content)
        tmp.replace(dest)
        return dest

    def cameras(self, episode_id: str) -> CamerasFile:
        return self._get_model(f"/v1/episodes/{episode_id}/cameras", CamerasFile)


def stage_jobs(client: Sitcoms3dClient, pipeline: JobOut) -> Iterator[JobOut]:
    for child in pipeline.children:
        yield client.job(child)


def _api_error(response: httpx.Response) -> ApiError:
    try:
        body = ErrorResponse.model_validate_json(response.content).error
        return ApiError(response.status_code, body.code.value, body.message)
    except ValueError:
        return ApiError(response.status_code, "unknown", response.text[:500])
