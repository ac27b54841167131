"""The sweep: removes what killed processes leave behind, so a crash costs no disk.

- a job's scratch folder (`sitcoms3d-job-<job id>-…` under the scratch root) whose lease owner no longer holds the
  job's lease and that has not been touched for two lease periods (its worker was killed);
- upload staging folders (services/api/uploads.py) untouched for `sweep_grace_s` (an API killed mid-upload);
- store files under `tenants/<t>/episodes/<id>/` of an episode that has no record, untouched for `sweep_grace_s`
  (an API killed after storing an upload, before recording its episode);
- `.part` files of the local store untouched for `sweep_grace_s` (a write that never finished).

Workers run it beside the reaper (`ReaperThread`, every `sweep_interval_s`); `sitcoms3d sweep` runs one pass.
"""

from __future__ import annotations

import logging
import os
import shutil
import time
from pathlib import Path

from pydantic import Field

from services.worker.runner import SCRATCH_OWNER_FILE, SCRATCH_PREFIX
from shared.config import Settings
from shared.jobs.repository import JobRepository
from shared.stage_contract import StrictModel
from shared.store.base import ObjectStore
from shared.store.local import LocalStore

log = logging.getLogger(__name__)


class SweepReport(StrictModel):
    scratch: list[str] = Field(default_factory=list)  # folder names removed
    staging: list[str] = Field(default_factory=list)
    orphan_episodes: list[str] = Field(default_factory=list)  # store prefixes removed
    bytes_freed: int = 0


def _last_touched(path: Path) -> tuple[float, int]:
    """Newest mtime of a folder and everything in it, and its total size."""
    newest, size = path.stat().st_mtime, 0
    for root, _, files in os.walk(path):
        for name in files:
            try:
                stat = (Path(root) / name).stat()
            except FileNotFoundError:
                continue
            newest, size = max(newest, stat.st_mtime), size + stat.st_size
    return newest, size


def _job_of_scratch(folder: Path) -> str | None:
    """`sitcoms3d-job-<job id>-<random>` → the job id (ids are `job_<hex>`)."""
    rest = folder.name[len(SCRATCH_PREFIX):]
    job_id, sep, _ = rest.rpartition("-")
    return job_id if sep and job_id.startswith("job_") else None


def sweep_scratch(settings: Settings, repo: JobRepository, now: float, report: SweepReport) -> None:
    root = settings.scratch_root()
    for folder in sorted(root.glob(f"{SCRATCH_PREFIX}*")) if root.is_dir() else []:
        job_id = _job_of_scratch(folder)
        if job_id is None or not folder.is_dir():
            continue
        owner_file = folder / SCRATCH_OWNER_FILE
        owner = owner_file.read_text() if owner_file.is_file() else None
        if owner is not None and repo.lease_holder(job_id) == owner:
            continue  # its worker is alive
        touched, size = _last_touched(folder)
        if touched < now - 2 * settings.lease_ttl_s:
            shutil.rmtree(folder, ignore_errors=True)
            report.scratch.append(folder.name)
            report.bytes_freed += size


def sweep_staging(settings: Settings, now: float, report: SweepReport) -> None:
    root = settings.upload_staging_root()
    for folder in sorted(root.iterdir()) if root.is_dir() else []:
        touched, size = _last_touched(folder)
        if touched < now - settings.sweep_grace_s:
            shutil.rmtree(folder, ignore_errors=True)
            report.staging.append(folder.name)
            report.bytes_freed += size


def sweep_store(settings: Settings, repo: JobRepository, store: ObjectStore, now: float, report: SweepReport) -> None:
    episodes: dict[tuple[str, str], tuple[float, int]] = {}
    for info in store.list("tenants/"):
        parts = info.key.split("/")
        if len(parts) < 5 or parts[2] != "episodes":
            continue
        newest, size = episodes.get((parts[1], parts[3]), (0.0, 0))
        episodes[(parts[1], parts[3])] = (max(newest, info.modified), size + info.size)
    for (tenant, episode_id), (touched, size) in sorted(episodes.items()):
        if touched >= now - settings.sweep_grace_s:
            continue
        record = repo.find_episode(episode_id)
        if record is None or record.tenant != tenant:
            prefix = f"tenants/{tenant}/episodes/{episode_id}/"
            store.delete_prefix(prefix)
            report.orphan_episodes.append(prefix)
            report.bytes_freed += size
    if isinstance(store, LocalStore):
        report.bytes_freed += store.remove_stale_partials(before=now - settings.sweep_grace_s)


def sweep(settings: Settings, repo: JobRepository, store: ObjectStore, now: float | None = None) -> SweepReport:
    now = time.time() if now is None else now
    report = SweepReport()
    sweep_scratch(settings, repo, now, report)
    sweep_staging(settings, now, report)
    sweep_store(settings, repo, store, now, report)
    if report.scratch or report.staging or report.orphan_episodes or report.bytes_freed:
        log.warning("sweep: removed %d scratch, %d staging, %d orphaned episodes, %d bytes", len(report.scratch),
                    len(report.staging), len(report.orphan_episodes), report.bytes_freed)
    return report
