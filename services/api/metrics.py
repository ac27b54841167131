"""GET /metrics: Prometheus text exposition of the service's state, read from Redis at scrape time, so every API
process reports the same numbers whichever worker did the work. Aggregates only: no tenant, episode or job ids."""

from __future__ import annotations

from collections.abc import Iterator

from fastapi import APIRouter, Depends
from fastapi.responses import Response
from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, generate_latest
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, Metric

from services.api.deps import AppServices, get_services
from shared.contracts.jobs import STAGE_ORDER

router = APIRouter(tags=["health"])


class StoredCounters:
    """A prometheus_client collector over the counters the job repository keeps (JobRepository.stats)."""

    def __init__(self, svc: AppServices) -> None:
        self.svc = svc

    def collect(self) -> Iterator[Metric]:
        stats = self.svc.repo.stats()
        depth = GaugeMetricFamily("sitcoms3d_queue_depth", "tasks waiting in a stage queue", labels=["stage"])
        for stage in STAGE_ORDER:
            depth.add_metric([stage.value], float(self.svc.repo.r.llen(stage.value)))
        running = GaugeMetricFamily("sitcoms3d_jobs_running", "stage jobs in state running")
        running.add_metric([], float(len(self.svc.repo.running_job_ids())))
        finished = CounterMetricFamily("sitcoms3d_jobs_finished", "jobs that reached a terminal state",
                                       labels=["stage", "state"])
        failures = CounterMetricFamily("sitcoms3d_job_failures", "failed jobs by error code", labels=["stage", "code"])
        seconds = CounterMetricFamily("sitcoms3d_job_seconds", "wall time from start to end of finished jobs",
                                      labels=["stage"])
        events = CounterMetricFamily("sitcoms3d_delivery_events", "lease takeovers and reaper actions",
                                     labels=["event"])
        for field, value in sorted(stats.items()):
            kind, *labels = field.split("|")
            target = {"finished": finished, "error": failures, "seconds": seconds, "event": events}.get(kind)
            if target is not None:
                target.add_metric(labels, value)
        yield from (depth, running, finished, failures, seconds, events)


@router.get("/metrics", include_in_schema=False)
def metrics(svc: AppServices = Depends(get_services)) -> Response:
    registry = CollectorRegistry(auto_describe=False)
    registry.register(StoredCounters(svc))
    return Response(generate_latest(registry), media_type=CONTENT_TYPE_LATEST)
