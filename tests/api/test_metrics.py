"""GET /metrics: queue depth, finished and failed jobs, durations and delivery events, as Prometheus text."""

from __future__ import annotations

from prometheus_client.parser import text_string_to_metric_families

from shared.contracts.jobs import JobError, JobState
from shared.errors import ErrorCode
from shared.jobs.repository import JobRepository
from tests.api.test_api import ACME, API_REDIS, client, make_folder, post_folder, settings  # noqa: F401 - fixtures


def samples(text: str) -> dict[tuple[str, tuple], float]:
    return {(s.name, tuple(sorted(s.labels.items()))): s.value
            for family in text_string_to_metric_families(text) for s in family.samples}


def test_metrics_count_what_the_jobs_did(client, tmp_path):
    body = post_folder(client, make_folder(tmp_path)).json()
    repo = JobRepository.from_url(API_REDIS)
    ingest, sfm = body["stage_job_ids"]["ingest"], body["stage_job_ids"]["sfm"]
    repo.mark_running(ingest)
    repo.finish(ingest, JobState.SUCCEEDED)
    repo.mark_running(sfm)
    repo.finish(sfm, JobState.FAILED, error=JobError(code=ErrorCode.RECONSTRUCTION_FAILED, message="no model"))
    repo.count_event("lease_takeover")
    r = client.get("/metrics")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain")
    got = samples(r.text)
    assert got[("sitcoms3d_queue_depth", (("stage", "ingest"),))] == 1.0  # the submit's task, no worker here
    assert got[("sitcoms3d_jobs_finished_total", (("stage", "ingest"), ("state", "succeeded")))] == 1.0
    assert got[("sitcoms3d_jobs_finished_total", (("stage", "sfm"), ("state", "failed")))] == 1.0
    assert got[("sitcoms3d_job_failures_total", (("code", "reconstruction_failed"), ("stage", "sfm")))] == 1.0
    assert got[("sitcoms3d_delivery_events_total", (("event", "lease_takeover"),))] == 1.0
    assert got[("sitcoms3d_job_seconds_total", (("stage", "ingest"),))] >= 0.0
    assert got[("sitcoms3d_jobs_running", ())] == 0.0
    repo.finish(ingest, JobState.FAILED)  # a terminal job is not changed again, so not counted twice
    assert samples(client.get("/metrics").text)[
        ("sitcoms3d_jobs_finished_total", (("stage", "ingest"), ("state", "succeeded")))] == 1.0
